"""Bytes in: resumable uploads (the tus 1.0 core protocol with the checksum extension) and
archives of many declared files. Both stream to disk; nothing holds a whole file in memory."""

from __future__ import annotations

import asyncio
import base64
import hashlib
import os
import shutil
import uuid
from typing import Any

from fastapi import APIRouter, HTTPException, Request, Response
from starlette.requests import ClientDisconnect

from service import archive, captures
from service.auth import UploadToken
from service.deps import DbId, ServicesDep
from service.errors import ProblemError
from service.inputs import StrictRoute
from service.routes.common import NOT_FOUND, PROBLEMS
from service.services import Services
from storage import captures as caprepo
from storage.models import Capture, CaptureFile, CaptureState, FileState

router = APIRouter(prefix="/v1/captures", tags=["uploads"], route_class=StrictRoute)
TUS_VERSION = "1.0.0"
CHECKSUMS = {"sha256": hashlib.sha256, "sha1": hashlib.sha1, "md5": hashlib.md5}
WRITE_BUFFER = 4 << 20


ARCHIVE_TYPES = {
    "application/x-tar": "tar", "application/tar": "tar", "application/gzip": "tar",
    "application/x-gzip": "tar", "application/x-gtar": "tar", "application/x-bzip2": "tar",
    "application/x-xz": "tar", "application/zip": "zip", "application/x-zip-compressed": "zip",
}


@router.post(
    "/{capture_id}/archive",
    summary="Upload many declared files at once as a tar (optionally compressed) or zip archive",
    responses={**NOT_FOUND, **PROBLEMS, 409: {"description": "already committed"}},
    openapi_extra={"requestBody": {"required": True, "content": {
        t: {"schema": {"type": "string", "format": "binary"}} for t in
        ("application/x-tar", "application/gzip", "application/zip")}}},
)
async def upload_archive(capture_id: str, request: Request, services: ServicesDep,
                         _: UploadToken) -> dict[str, Any]:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    kind = ARCHIVE_TYPES.get(ctype)
    if kind is None:
        raise ProblemError(415, f"archive Content-Type must be one of {sorted(ARCHIVE_TYPES)}, "
                           f"got {ctype or 'none'!r}")
    try:
        ex = await asyncio.to_thread(archive.new_extraction, services, capture_id)
    except caprepo.NotFound:
        raise HTTPException(404, f"no capture {capture_id}") from None
    limit = ex.budget * 2 + (1 << 20)
    try:
        if kind == "zip":
            return await _zip(ex, request, services, capture_id, limit)
        return await _tar(ex, request, capture_id, limit)
    except (caprepo.NotFound, OSError):
        if await asyncio.to_thread(_capture_exists, services, capture_id):
            raise
        shutil.rmtree(services.settings.upload_dir / capture_id, ignore_errors=True)
        raise HTTPException(404, f"no capture {capture_id} (deleted during the upload)") from None


def _capture_exists(services: Services, capture_id: str) -> bool:
    with services.db.session() as s:
        try:
            caprepo.get_capture(s, capture_id)
        except caprepo.NotFound:
            return False
    return True


async def _tar(ex: archive.Extraction, request: Request, capture_id: str,
               limit: int) -> dict[str, Any]:
    """Stream the body into a tar extraction thread; the thread ends before the answer.
    Once the extraction has failed, the rest of the body (up to ``limit``) is read and
    dropped, so the client can send it all and read the answer."""
    stream = archive.TarStream(ex, name=f"archive-{capture_id}")
    received = 0
    complete = False
    too_big: ProblemError | None = None
    try:
        async for chunk in request.stream():
            received += len(chunk)
            if received > limit:
                too_big = ProblemError(413, "archive is larger than the capture's declared files")
                break
            await stream.feed(chunk)
        else:
            complete = True
    except ClientDisconnect:
        pass
    except BaseException:
        stream.abort()
        raise
    try:
        return await stream.close(complete=complete)
    except archive.Cancelled:
        raise too_big or ProblemError(400, "archive rejected: the upload ended before the "
                                      "archive did") from None


async def _zip(ex: archive.Extraction, request: Request, services: Services, capture_id: str,
               limit: int) -> dict[str, Any]:
    spool = captures.upload_dir(services, capture_id) / f"archive-{uuid.uuid4().hex}.zip"
    try:
        size = 0
        with open(spool, "wb") as f:
            buf = bytearray()
            async for chunk in request.stream():
                size += len(chunk)
                if size > limit:
                    raise ProblemError(413, "archive is larger than the capture's declared files")
                buf += chunk
                if len(buf) >= WRITE_BUFFER:
                    await asyncio.to_thread(f.write, bytes(buf))
                    buf.clear()
            f.write(buf)
        return await asyncio.to_thread(archive.extract_zip, ex, spool)
    finally:
        spool.unlink(missing_ok=True)


# --- resumable uploads: the tus 1.0 core protocol with the checksum extension ----------------

TUS_HEADERS = {"Tus-Resumable": TUS_VERSION}


def _tus_file(services: Services, capture_id: str, file_id: int) -> tuple[Capture, CaptureFile]:
    with services.db.session() as s:
        try:
            row = caprepo.get_file(s, capture_id, file_id)
            cap = caprepo.get_capture(s, capture_id)
        except caprepo.NotFound as exc:
            raise HTTPException(404, str(exc), headers=TUS_HEADERS) from None
        return cap, row


@router.options("/{capture_id}/files/{file_id}", summary="tus discovery: versions and extensions",
                status_code=204)
def tus_options(capture_id: str, file_id: DbId, services: ServicesDep) -> Response:
    return Response(status_code=204, headers={
        **TUS_HEADERS, "Tus-Version": TUS_VERSION, "Tus-Extension": "checksum",
        "Tus-Checksum-Algorithm": ",".join(CHECKSUMS),
        "Tus-Max-Size": str(services.settings.max_upload_bytes)})


@router.head("/{capture_id}/files/{file_id}", summary="tus: the offset to resume from",
             status_code=200, responses=NOT_FOUND)
def tus_head(capture_id: str, file_id: DbId, services: ServicesDep, _: UploadToken) -> Response:
    _cap, row = _tus_file(services, capture_id, file_id)
    offset = row.size if row.state == FileState.COMPLETE else _offset(services, row)
    return Response(status_code=200, headers={
        **TUS_HEADERS, "Upload-Offset": str(offset), "Upload-Length": str(row.size),
        "Cache-Control": "no-store"})


def _record_received(services: Services, capture_id: str, file_id: int, end: int) -> None:
    """Note a PATCH's new offset; 404 if the capture was deleted while it streamed."""
    with services.db.session() as s:
        try:
            caprepo.get_file(s, capture_id, file_id)
        except caprepo.NotFound as exc:
            raise HTTPException(404, f"{exc} (deleted during the upload)",
                                headers=TUS_HEADERS) from None
        caprepo.set_received(s, file_id, end)


def _offset(services: Services, row: CaptureFile) -> int:
    # settled: a PATCH whose client dropped may still be writing what it had received
    return captures.settled_size(captures.part_path(services, row))


def _parse_checksum(value: str | None) -> tuple[str, bytes] | None:
    if not value:
        return None
    try:
        algo, b64 = value.strip().split(" ", 1)
        return algo.lower(), base64.b64decode(b64.strip(), validate=True)
    except ValueError:
        raise ProblemError(400, "Upload-Checksum must be '<algorithm> <base64 digest>'") from None


@router.patch(
    "/{capture_id}/files/{file_id}",
    status_code=204,
    summary="tus: append bytes at Upload-Offset (Content-Type application/offset+octet-stream)",
    responses={**NOT_FOUND, 400: {"description": "Upload-Offset or Upload-Checksum missing or "
                                              "malformed, or an unsupported checksum algorithm"},
               409: {"description": "wrong offset, busy, or capture committed"},
               412: {"description": "unsupported Tus-Resumable version"},
               413: {"description": "more bytes than declared"},
               415: {"description": "wrong content type"},
               460: {"description": "checksum mismatch (chunk or whole file)"}},
    openapi_extra={"parameters": [
        {"name": "Upload-Offset", "in": "header", "required": True, "schema": {"type": "integer"}},
        {"name": "Upload-Checksum", "in": "header", "required": False,
         "schema": {"type": "string"}, "description": "e.g. `sha256 <base64>` for this request's bytes"},
        {"name": "Tus-Resumable", "in": "header", "required": False, "schema": {"type": "string"}}],
        "requestBody": {"content": {"application/offset+octet-stream": {
            "schema": {"type": "string", "format": "binary"}}}}},
)
async def tus_patch(capture_id: str, file_id: DbId, request: Request, services: ServicesDep,
                    _: UploadToken) -> Response:
    h = request.headers
    if h.get("tus-resumable", TUS_VERSION) != TUS_VERSION:
        raise ProblemError(412, f"unsupported Tus-Resumable {h.get('tus-resumable')!r}",
                           headers={"Tus-Version": TUS_VERSION})
    if h.get("content-type", "").split(";")[0].strip().lower() != "application/offset+octet-stream":
        raise ProblemError(415, "Content-Type must be application/offset+octet-stream",
                           headers=TUS_HEADERS)
    try:
        offset = int(h["upload-offset"])
    except (KeyError, ValueError):
        raise ProblemError(400, "Upload-Offset header (an integer) is required",
                           headers=TUS_HEADERS) from None
    checksum = _parse_checksum(h.get("upload-checksum"))
    if checksum and checksum[0] not in CHECKSUMS:
        raise ProblemError(400, f"unsupported checksum algorithm {checksum[0]!r}; use one of "
                           f"{list(CHECKSUMS)}", headers=TUS_HEADERS)
    cap, row = await asyncio.to_thread(_tus_file, services, capture_id, file_id)
    if cap.state != CaptureState.UPLOADING:
        raise ProblemError(409, f"capture is already {cap.state}", headers=TUS_HEADERS)
    if row.state == FileState.COMPLETE:
        raise ProblemError(409, "file is already complete", headers={
            **TUS_HEADERS, "Upload-Offset": str(row.size)})
    length = h.get("content-length")
    if length is not None and length.isdigit() and offset + int(length) > row.size:
        raise ProblemError(413, f"{offset} + {length} bytes is more than the declared "
                           f"{row.size}", headers=TUS_HEADERS)
    path = captures.part_path(services, row)
    with captures.locked_part(path) as f:
        current = os.fstat(f.fileno()).st_size
        if offset != current:
            raise ProblemError(409, f"Upload-Offset {offset} does not match the server's "
                               f"offset {current}", headers={**TUS_HEADERS, "Upload-Offset": str(current)})
        hasher = await asyncio.to_thread(captures.hasher_at, row.id, path, offset)
        chunk_hash = CHECKSUMS[checksum[0]]() if checksum else None
        f.seek(offset)
        written = 0
        pending: list[bytes] = []
        pending_bytes = 0

        def flush(chunks: list[bytes]) -> None:
            for data in chunks:
                f.write(data)
                hasher.update(data)
                if chunk_hash is not None:
                    chunk_hash.update(data)

        # double buffering: the next batch is received while the last one is written/hashed
        inflight: asyncio.Task[None] | None = None
        disconnected = False
        try:
            async for chunk in request.stream():
                if offset + written + pending_bytes + len(chunk) > row.size:
                    if inflight is not None:
                        await inflight
                    f.truncate(offset)
                    raise ProblemError(413, f"more bytes than the declared {row.size}",
                                       headers=TUS_HEADERS)
                pending.append(chunk)
                pending_bytes += len(chunk)
                if pending_bytes >= WRITE_BUFFER:
                    if inflight is not None:
                        await inflight
                    batch, pending = pending, []
                    inflight = asyncio.create_task(asyncio.to_thread(flush, batch))
                    written += pending_bytes
                    pending_bytes = 0
        except ClientDisconnect:
            disconnected = True
        if inflight is not None:
            await inflight
        if pending:
            await asyncio.to_thread(flush, pending)
            written += pending_bytes
        end = offset + written
        if checksum and (disconnected or chunk_hash is None or chunk_hash.digest() != checksum[1]):
            f.truncate(offset)  # a chunk that cannot be verified is discarded whole
            if not disconnected:
                raise ProblemError(460, f"{checksum[0]} of this request's bytes does not match "
                                   "Upload-Checksum; they were discarded",
                                   headers={**TUS_HEADERS, "Upload-Offset": str(offset)})
            return Response(status_code=204)
        await asyncio.to_thread(os.fsync, f.fileno())
        captures.keep_hasher(row.id, end, hasher)
    await asyncio.to_thread(_record_received, services, capture_id, row.id, end)
    if end == row.size:
        await asyncio.to_thread(captures.finish_file, services, capture_id, row.id, path,
                                hasher.hexdigest())
    return Response(status_code=204, headers={**TUS_HEADERS, "Upload-Offset": str(end)})
