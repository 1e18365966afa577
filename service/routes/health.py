from __future__ import annotations

import asyncio

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service import __version__
from service.deps import ServicesDep
from service.inputs import StrictRoute
from service.schemas import HealthPublic

router = APIRouter(tags=["health"], route_class=StrictRoute)


@router.get(
    "/healthz",
    response_model=HealthPublic,
    summary="Liveness and readiness of the database, blob store and executor",
    responses={503: {"model": HealthPublic, "description": "a component is not ok"}},
)
async def healthz(services: ServicesDep) -> JSONResponse:
    checks = await asyncio.to_thread(services.health)
    status = "ok" if all(c["status"] == "ok" for c in checks.values()) else "error"
    body = HealthPublic.model_validate({"status": status, "version": __version__, "checks": checks})
    return JSONResponse(body.model_dump(mode="json"), status_code=200 if status == "ok" else 503)
