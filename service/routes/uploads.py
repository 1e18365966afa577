"""Bytes in: resumable uploads (the tus 1.0 core protocol with the checksum extension) and
archives of many declared files. Both stream to disk; nothing holds a whole file in memory."""

from __future__ import annotations

import asyncio
import shutil
import uuid
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, Request, Response
from starlette.requests import ClientDisconnect

from service import archive, captures, uploads
from service.auth import UploadToken
from service.deps import DbId, ServicesDep
from service.errors import ProblemError
from service.inputs import StrictRoute
from service.routes.common import NOT_FOUND, PROBLEMS
from service.services import Services
from storage import captures as caprepo
from storage.errors import NotFound

router = APIRouter(prefix="/v1/captures", tags=["uploads"], route_class=StrictRoute)
TUS_VERSION = "1.0.0"
WRITE_BUFFER = uploads.WRITE_BUFFER


#: the 404 of these routes (``NOT_FOUND``, typed as FastAPI's ``responses`` want it)
_NOT_FOUND: dict[int | str, dict[str, Any]] = {404: NOT_FOUND[404]}

ARCHIVE_TYPES = {
    "application/x-tar": "tar", "application/tar": "tar", "application/gzip": "tar",
    "application/x-gzip": "tar", "application/x-gtar": "tar", "application/x-bzip2": "tar",
    "application/x-xz": "tar", "application/zip": "zip", "application/x-zip-compressed": "zip",
}


@router.post(
    "/{capture_id}/archive",
    summary="Upload many declared files at once as a tar (optionally compressed) or zip archive",
    responses={**_NOT_FOUND, **PROBLEMS, 409: {"description": "already committed"}},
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
    ex = await asyncio.to_thread(archive.new_extraction, services, capture_id)
    limit = ex.budget * 2 + (1 << 20)
    try:
        done = await (_zip(ex, request, services, capture_id, limit) if kind == "zip"
                      else _tar(ex, request, capture_id, limit))
        return dict(done)
    except (NotFound, OSError):
        if await asyncio.to_thread(_capture_exists, services, capture_id):
            raise
        shutil.rmtree(services.settings.upload_dir / capture_id, ignore_errors=True)
        raise NotFound("capture", capture_id,
                       f"no capture {capture_id} (deleted during the upload)") from None


def _capture_exists(services: Services, capture_id: str) -> bool:
    with services.db.session() as s:
        try:
            caprepo.get_capture(s, capture_id)
        except NotFound:
            return False
    return True


async def _tar(ex: archive.Extraction, request: Request, capture_id: str,
               limit: int) -> archive.ArchiveResult:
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
               limit: int) -> archive.ArchiveResult:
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
            await asyncio.to_thread(f.write, bytes(buf))
        return await asyncio.to_thread(archive.extract_zip, ex, spool)
    finally:
        spool.unlink(missing_ok=True)


# --- resumable uploads: the tus 1.0 core protocol with the checksum extension ----------------
# (the protocol itself is service/uploads.py; here only its headers in and answers out)

TUS_HEADERS = {"Tus-Resumable": TUS_VERSION}


def _refused(exc: uploads.Refused) -> ProblemError:
    offset = {} if exc.offset is None else {"Upload-Offset": str(exc.offset)}
    return ProblemError(exc.status, exc.detail, headers={**TUS_HEADERS, **offset})


@router.options("/{capture_id}/files/{file_id}", summary="tus discovery: versions and extensions",
                status_code=204)
def tus_options(capture_id: str, file_id: DbId, services: ServicesDep) -> Response:
    return Response(status_code=204, headers={
        **TUS_HEADERS, "Tus-Version": TUS_VERSION, "Tus-Extension": "checksum",
        "Tus-Checksum-Algorithm": ",".join(uploads.CHECKSUMS),
        "Tus-Max-Size": str(services.settings.max_upload_bytes)})


@router.head("/{capture_id}/files/{file_id}", summary="tus: the offset to resume from",
             status_code=200, responses=_NOT_FOUND)
def tus_head(capture_id: str, file_id: DbId, services: ServicesDep, _: UploadToken) -> Response:
    try:
        offset, length = uploads.resume_offset(services, capture_id, file_id)
    except NotFound as exc:
        raise ProblemError(404, str(exc), headers=TUS_HEADERS) from None
    return Response(status_code=200, headers={
        **TUS_HEADERS, "Upload-Offset": str(offset), "Upload-Length": str(length),
        "Cache-Control": "no-store"})


async def _body(request: Request) -> AsyncIterator[bytes]:
    try:
        async for chunk in request.stream():
            yield chunk
    except ClientDisconnect:
        raise uploads.BodyCut from None


@router.patch(
    "/{capture_id}/files/{file_id}",
    status_code=204,
    summary="tus: append bytes at Upload-Offset (Content-Type application/offset+octet-stream)",
    responses={**_NOT_FOUND, 400: {"description": "Upload-Offset or Upload-Checksum missing or "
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
    length = h.get("content-length")
    try:
        done = await uploads.patch(
            services, capture_id, file_id, offset, _body(request),
            checksum=uploads.Checksum.parse(h.get("upload-checksum")),
            length=int(length) if length is not None and length.isdigit() else None)
    except uploads.Refused as exc:
        raise _refused(exc) from None
    if done.phase is uploads.Phase.DISCARDED:  # cut short with a checksum: the client is gone
        return Response(status_code=204)
    return Response(status_code=204, headers={**TUS_HEADERS, "Upload-Offset": str(done.offset)})
