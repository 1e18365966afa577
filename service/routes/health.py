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
    summary="Liveness and readiness of the database, blob store, data dir's free space and executor",
    description="`ok` and `degraded` (it serves, but the data dir is nearly full: free space) "
    "answer 200; `error` (a component does not work) answers 503.",
    responses={503: {"model": HealthPublic, "description": "a component is in error"}},
)
async def healthz(services: ServicesDep) -> JSONResponse:
    checks = await asyncio.to_thread(services.health)
    states = {c["status"] for c in checks.values()}
    status = "error" if "error" in states else "degraded" if "degraded" in states else "ok"
    body = HealthPublic.model_validate({"status": status, "version": __version__, "checks": checks})
    return JSONResponse(body.model_dump(mode="json", exclude_none=True),
                        status_code=503 if status == "error" else 200)
