from __future__ import annotations

import asyncio

from fastapi import APIRouter, Request, Response, status

from acquisition.manifest import capture_schema
from service import captures
from service.auth import ReadToken, UploadToken
from service.deps import Limit, Offset, ServicesDep, run_heavy
from service.errors import ProblemsPublic
from service.inputs import StrictRoute
from service.routes.common import NOT_FOUND, PROBLEMS, read_limited, require_json
from service.schemas import CapturePublic, CapturesPublic, CommitOptions, JsonObject
from service.services import Services
from storage import captures as caprepo
from storage.models import Capture, CaptureState

router = APIRouter(prefix="/v1/captures", tags=["captures"], route_class=StrictRoute)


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
                         response: Response) -> CapturePublic:
    require_json(request)
    body = await read_limited(request, services.settings.max_manifest_bytes)
    cap = await run_heavy(captures.create_capture, services, body)
    response.headers["Location"] = f"/v1/captures/{cap.id}"
    return CapturePublic.of(cap, files=True)


@router.get("", response_model=CapturesPublic, summary="List captures, newest first")
def list_captures(services: ServicesDep, _: ReadToken, state: CaptureState | None = None,
                  limit: Limit = 50, offset: Offset = 0) -> CapturesPublic:
    with services.db.session() as s:
        items, total = caprepo.list_captures(s, limit=limit, offset=offset, state=state)
        return CapturesPublic(items=[CapturePublic.of(c) for c in items], total=total,
                              limit=limit, offset=offset)


def _get(services: Services, capture_id: str) -> Capture:
    with services.db.session() as s:
        cap = caprepo.get_capture(s, capture_id)
        _ = cap.files
        return cap


@router.get("/{capture_id}", response_model=CapturePublic, summary="One capture with its files",
            responses=NOT_FOUND)
def get_capture(capture_id: str, services: ServicesDep, _: ReadToken) -> CapturePublic:
    return CapturePublic.of(_get(services, capture_id), files=True)


@router.get("/{capture_id}/manifest", summary="The capture's manifest as stored",
            response_model=None, responses={**NOT_FOUND, 200: {"content": {"application/json": {
                "schema": {"$ref": "#/components/schemas/CaptureManifest"}}}}})
def get_manifest(capture_id: str, services: ServicesDep, _: ReadToken) -> JsonObject:
    return dict(_get(services, capture_id).manifest)


@router.delete("/{capture_id}", status_code=204, summary="Delete a capture, its jobs' outputs and "
               "the blobs nothing else uses; its queued jobs are cancelled, running ones stopped",
               description="Works on a full disk too (the capture's files are freed first when "
               "the database has no room to record the deletion).", responses=NOT_FOUND)
def delete_capture(capture_id: str, services: ServicesDep, _: UploadToken) -> Response:
    captures.delete(services, capture_id)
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
                         body: CommitOptions | None = None) -> CapturePublic:
    cap, jobs = await asyncio.to_thread(captures.commit, services, capture_id, body)
    return CapturePublic.of(cap, jobs=jobs)


schemas_router = APIRouter(prefix="/v1/schemas", tags=["captures"], route_class=StrictRoute)


@schemas_router.get("/capture", summary="JSON Schema of the capture manifest (public)",
                    response_model=None)
def schema_capture() -> JsonObject:
    return capture_schema()
