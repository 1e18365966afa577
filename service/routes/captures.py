from __future__ import annotations

import asyncio
import base64
import hashlib
import os
import queue
import threading
import uuid
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from pydantic import BaseModel, ConfigDict, Field
from starlette.requests import ClientDisconnect

from acquisition.manifest import capture_schema
from service import archive, captures
from service.auth import ReadToken, UploadToken
from service.deps import ServicesDep
from service.errors import ProblemError, ProblemsPublic
from service.services import Services
from storage import captures as caprepo
from storage.models import Capture, CaptureFile

router = APIRouter(prefix="/v1/captures", tags=["captures"])
TUS_VERSION = "1.0.0"
CHECKSUMS = {"sha256": hashlib.sha256, "sha1": hashlib.sha1, "md5": hashlib.md5}
WRITE_BUFFER = 4 << 20


class FilePublic(BaseModel):
    id: int
    path: str
    role: str
    size: int
    sha256: str
    received: int
    state: str
    upload_url: str
    problems: list[dict[str, Any]] = []


class CapturePublic(BaseModel):
    id: str
    name: str
    rig_kind: str
    state: str
    rig: dict[str, Any] | None = None
    total_bytes: int
    received_bytes: int
    files_total: int
    files_complete: int
    created_at: str
    updated_at: str
    files: list[FilePublic] | None = None
    jobs: list[str] | None = None


class FitRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"model": "ssf", "params": {"components": 4, "lambda_spatial": 1.0}},
                     {"model": "tucker", "params": {"ranks": [8, 8, 32, 3]}}]})
    model: str = Field(description="ssf, or a dense-tensor model: pca, tucker, cp, cta, kcta, "
                       "std, wcp, wtucker, halrtc, em, em-tucker, em-cp, halfdiff, ssf-complete")
    params: dict[str, Any] = {}


class CommitOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True, json_schema_extra={"examples": [
        {"register": {"atlas_resolution": 512}, "extract": {"holdout_fraction": 0.1},
         "fits": [{"model": "ssf", "params": {"components": 4}}]}]})
    stages: list[str] = Field(["validate", "register", "extract"], description=(
        "Which stages to queue: a prefix of validate, register, extract (e.g. only validate)"))
    register_: dict[str, Any] = Field({}, alias="register", description="Options of the register job")
    extract: dict[str, Any] = Field({}, description="Options of the extract job")
    fits: list[FitRequest] = Field([], description="Fits to queue after extraction")


class CapturesPublic(BaseModel):
    items: list[CapturePublic]
    total: int
    limit: int
    offset: int


def file_public(cap_id: str, f: CaptureFile) -> dict[str, Any]:
    return {"id": f.id, "path": f.path, "role": f.role, "size": f.size, "sha256": f.sha256,
            "received": f.received, "state": f.state, "problems": f.problems or [],
            "upload_url": f"/v1/captures/{cap_id}/files/{f.id}"}


def capture_public(cap: Capture, *, files: bool = False, jobs: list[str] | None = None) -> dict[str, Any]:
    rows = cap.files
    out: dict[str, Any] = {
        "id": cap.id, "name": cap.name, "rig_kind": cap.rig_kind, "state": cap.state,
        "rig": {"id": cap.rig_id, "version": cap.rig_version} if cap.rig_id else None,
        "total_bytes": cap.total_bytes, "received_bytes": sum(f.received for f in rows),
        "files_total": len(rows), "files_complete": sum(f.state == "complete" for f in rows),
        "created_at": cap.created_at.isoformat(), "updated_at": cap.updated_at.isoformat(),
    }
    if files:
        out["files"] = [file_public(cap.id, f) for f in rows]
    if jobs is not None:
        out["jobs"] = jobs
    return out


async def read_limited(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise ProblemError(413, f"body of {declared} bytes is over the limit of {limit}")
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise ProblemError(413, f"body is over the limit of {limit} bytes")
    return bytes(body)


def require_json(request: Request) -> None:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "application/json":
        raise ProblemError(415, f"expected Content-Type application/json, got {ctype or 'none'!r}")


PROBLEMS = {
    413: {"model": ProblemsPublic, "description": "too large"},
    415: {"model": ProblemsPublic, "description": "wrong content type"},
    422: {"model": ProblemsPublic, "description": "the manifest has problems (file, field, reason)"},
}
NOT_FOUND = {404: {"description": "no such capture"}}


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=CapturePublic,
    summary="Declare a capture by its manifest; answers where to upload each file",
    responses=PROBLEMS,
    openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
        "schema": {"$ref": "#/components/schemas/CaptureManifest"}}}}},
)
async def create_capture(request: Request, services: ServicesDep, _: UploadToken,
                         response: Response) -> dict[str, Any]:
    require_json(request)
    body = await read_limited(request, services.settings.max_manifest_bytes)
    cap = await asyncio.to_thread(captures.create_capture, services, body)
    response.headers["Location"] = f"/v1/captures/{cap.id}"
    return capture_public(cap, files=True)


@router.get("", response_model=CapturesPublic, summary="List captures, newest first")
def list_captures(services: ServicesDep, _: ReadToken, state: str | None = None,
                  limit: Annotated[int, Query(ge=1, le=500)] = 50,
                  offset: Annotated[int, Query(ge=0)] = 0) -> dict[str, Any]:
    with services.db.session() as s:
        items, total = caprepo.list_captures(s, limit=limit, offset=offset, state=state)
        return {"items": [capture_public(c) for c in items], "total": total,
                "limit": limit, "offset": offset}


def _get(services: Services, capture_id: str) -> Capture:
    with services.db.session() as s:
        try:
            cap = caprepo.get_capture(s, capture_id)
        except caprepo.NotFound:
            raise HTTPException(404, f"no capture {capture_id}") from None
        _ = cap.files
        return cap


@router.get("/{capture_id}", response_model=CapturePublic, summary="One capture with its files",
            responses=NOT_FOUND)
def get_capture(capture_id: str, services: ServicesDep, _: ReadToken) -> dict[str, Any]:
    return capture_public(_get(services, capture_id), files=True)


@router.get("/{capture_id}/manifest", summary="The capture's manifest as stored", responses=NOT_FOUND)
def get_manifest(capture_id: str, services: ServicesDep, _: ReadToken) -> dict[str, Any]:
    return dict(_get(services, capture_id).manifest)


@router.delete("/{capture_id}", status_code=204, summary="Delete a capture and the blobs no other "
               "capture uses; its queued jobs are cancelled", responses=NOT_FOUND)
def delete_capture(capture_id: str, services: ServicesDep, _: UploadToken) -> Response:
    try:
        captures.delete(services, capture_id)
    except caprepo.NotFound:
        raise HTTPException(404, f"no capture {capture_id}") from None
    return Response(status_code=204)


@router.post(
    "/{capture_id}/commit",
    status_code=202,
    response_model=CapturePublic,
    summary="Check every file and queue the processing chain",
    responses={**NOT_FOUND, 409: {"description": "already committed"},
               422: {"model": ProblemsPublic, "description": "what must be fixed first"}},
)
async def commit_capture(capture_id: str, services: ServicesDep, _: UploadToken,
                         body: CommitOptions | None = None) -> dict[str, Any]:
    opts = body.model_dump(by_alias=True) if body is not None else {}
    try:
        cap, jobs = await asyncio.to_thread(captures.commit, services, capture_id, opts)
    except caprepo.NotFound:
        raise HTTPException(404, f"no capture {capture_id}") from None
    return capture_public(cap, jobs=jobs)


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
    if kind == "zip":
        return await _zip(ex, request, services, capture_id, limit)
    q: queue.Queue[bytes | None] = queue.Queue(maxsize=8)
    reader = archive.QueueReader(q)
    result: dict[str, Any] = {}

    def work() -> None:
        try:
            result["ok"] = archive.extract_tar(ex, reader)
        except BaseException as exc:
            result["err"] = exc
        finally:
            while not reader.eof:  # let the producer finish without blocking
                try:
                    if q.get(timeout=5) is None:
                        break
                except queue.Empty:
                    break

    t = threading.Thread(target=work, name=f"archive-{capture_id}", daemon=True)
    t.start()
    received = 0
    try:
        async for chunk in request.stream():
            received += len(chunk)
            if received > limit:
                raise ProblemError(413, "archive is larger than the capture's declared files")
            while t.is_alive():
                try:
                    q.put(chunk, timeout=0.05)
                    break
                except queue.Full:
                    await asyncio.sleep(0)
            if not t.is_alive():
                break
    except ClientDisconnect:
        pass
    finally:
        if t.is_alive():
            try:
                q.put(None, timeout=30)
            except queue.Full:
                pass
        await asyncio.to_thread(t.join, 600)
    if "err" in result:
        raise result["err"]
    return dict(result["ok"])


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
def tus_options(capture_id: str, file_id: int, services: ServicesDep) -> Response:
    return Response(status_code=204, headers={
        **TUS_HEADERS, "Tus-Version": TUS_VERSION, "Tus-Extension": "checksum",
        "Tus-Checksum-Algorithm": ",".join(CHECKSUMS),
        "Tus-Max-Size": str(services.settings.max_upload_bytes)})


@router.head("/{capture_id}/files/{file_id}", summary="tus: the offset to resume from",
             status_code=200, responses=NOT_FOUND)
def tus_head(capture_id: str, file_id: int, services: ServicesDep, _: UploadToken) -> Response:
    _cap, row = _tus_file(services, capture_id, file_id)
    offset = row.size if row.state == "complete" else _offset(services, row)
    return Response(status_code=200, headers={
        **TUS_HEADERS, "Upload-Offset": str(offset), "Upload-Length": str(row.size),
        "Cache-Control": "no-store"})


def _offset(services: Services, row: CaptureFile) -> int:
    p = captures.part_path(services, row)
    return p.stat().st_size if p.exists() else 0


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
    responses={**NOT_FOUND, 409: {"description": "wrong offset, busy, or capture committed"},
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
async def tus_patch(capture_id: str, file_id: int, request: Request, services: ServicesDep,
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
    if cap.state != "uploading":
        raise ProblemError(409, f"capture is already {cap.state}", headers=TUS_HEADERS)
    if row.state == "complete":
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
    with services.db.session() as s:
        caprepo.set_received(s, row.id, end)
    if end == row.size:
        await asyncio.to_thread(captures.finish_file, services, capture_id, row.id, path,
                                hasher.hexdigest())
    return Response(status_code=204, headers={**TUS_HEADERS, "Upload-Offset": str(end)})


schemas_router = APIRouter(prefix="/v1/schemas", tags=["captures"])


@schemas_router.get("/capture", summary="JSON Schema of the capture manifest (public)")
def schema_capture() -> dict[str, Any]:
    return capture_schema()
