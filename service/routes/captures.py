from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, HTTPException, Request, Response, status
from pydantic import BaseModel

from acquisition.manifest import capture_schema
from service import captures
from service.auth import ReadToken, UploadToken
from service.deps import Limit, Offset, ServicesDep, run_heavy
from service.errors import ProblemsPublic
from service.inputs import StrictRoute
from service.routes.common import NOT_FOUND, PROBLEMS, read_limited, require_json
from service.schemas import CommitOptions, FitRequest
from service.services import Services
from storage import captures as caprepo
from storage.models import Capture, CaptureFile

__all__ = ["CommitOptions", "FitRequest", "router", "schemas_router"]

router = APIRouter(prefix="/v1/captures", tags=["captures"], route_class=StrictRoute)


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
    cap = await run_heavy(captures.create_capture, services, body)
    response.headers["Location"] = f"/v1/captures/{cap.id}"
    return capture_public(cap, files=True)


@router.get("", response_model=CapturesPublic, summary="List captures, newest first")
def list_captures(services: ServicesDep, _: ReadToken, state: str | None = None,
                  limit: Limit = 50, offset: Offset = 0) -> dict[str, Any]:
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


@router.delete("/{capture_id}", status_code=204, summary="Delete a capture, its jobs' outputs and "
               "the blobs nothing else uses; its queued jobs are cancelled, running ones stopped",
               description="Works on a full disk too (the capture's files are freed first when "
               "the database has no room to record the deletion).", responses=NOT_FOUND)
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
    try:
        cap, jobs = await asyncio.to_thread(captures.commit, services, capture_id, body)
    except caprepo.NotFound:
        raise HTTPException(404, f"no capture {capture_id}") from None
    return capture_public(cap, jobs=jobs)


schemas_router = APIRouter(prefix="/v1/schemas", tags=["captures"], route_class=StrictRoute)


@schemas_router.get("/capture", summary="JSON Schema of the capture manifest (public)")
def schema_capture() -> dict[str, Any]:
    return capture_schema()
