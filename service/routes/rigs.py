from __future__ import annotations

import asyncio

from fastapi import APIRouter, Request, status

from acquisition.manifest import parse_rig_calibration, rig_schema
from service.auth import ReadToken, UploadToken
from service.deps import DbId, ServicesDep, run_heavy
from service.errors import ProblemError
from service.inputs import StrictRoute
from service.routes.common import PROBLEMS, read_limited, refusal, require_json
from service.schemas import JsonObject, RigPublic, RigVersionPublic
from storage import captures as caprepo
from storage.errors import NotFound

router = APIRouter(prefix="/v1/rigs", tags=["rigs"], route_class=StrictRoute)


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=RigVersionPublic,
    summary="Store a rig calibration as the next immutable version of its rig",
    responses={**PROBLEMS, 409: {"description": "version is not the next one, or kind changed"}},
    openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
        "schema": {"$ref": "#/components/schemas/RigCalibration"}}}}},
)
async def create_rig_version(request: Request, services: ServicesDep,
                             _: UploadToken) -> RigVersionPublic:
    require_json(request)
    body = await read_limited(request, services.settings.max_manifest_bytes)
    rig, problems = await run_heavy(parse_rig_calibration, body)
    if rig is None:
        raise ProblemError(422, "invalid rig calibration", problems)

    def store() -> RigVersionPublic:
        with services.db.session() as s:
            try:
                rv = caprepo.add_rig_version(s, rig.id, rig.kind.value, rig.model_dump(
                    mode="json", exclude_none=True), rig.version)
            except caprepo.Conflict as exc:
                raise ProblemError(409, str(exc)) from None
            return RigVersionPublic.of(rv, rig.kind.value)

    return await asyncio.to_thread(store)


@router.get("", response_model=list[RigPublic], summary="List rigs with their latest version")
def list_rigs(services: ServicesDep, _: ReadToken) -> list[RigPublic]:
    with services.db.session() as s:
        return [RigPublic(id=r.id, kind=r.kind, latest_version=v) for r, v in caprepo.list_rigs(s)]


@router.get("/{rig_id}", response_model=RigPublic, summary="One rig and its versions",
            responses=refusal(404, "no such rig"))
def get_rig(rig_id: str, services: ServicesDep, _: ReadToken) -> RigPublic:
    with services.db.session() as s:
        versions = caprepo.rig_versions(s, rig_id)
        if not versions:
            raise NotFound("rig", rig_id)
        return RigPublic(id=rig_id, kind=str(versions[0].calibration.get("kind", "")),
                         latest_version=versions[-1].version,
                         versions=[v.version for v in versions])


@router.get("/{rig_id}/versions/{version}", response_model=RigVersionPublic,
            summary="One version of a rig calibration",
            responses=refusal(404, "no such rig or version"))
def get_rig_version(rig_id: str, version: DbId, services: ServicesDep,
                    _: ReadToken) -> RigVersionPublic:
    with services.db.session() as s:
        return RigVersionPublic.of(caprepo.get_rig_version(s, rig_id, version))


schema_router = APIRouter(prefix="/v1/schemas", tags=["rigs"], route_class=StrictRoute)


@schema_router.get("/rig", summary="JSON Schema of a rig calibration (public)",
                   response_model=None)
def schema_rig() -> JsonObject:
    return rig_schema()
