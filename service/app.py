"""The FastAPI application and its lifespan (storage, executor, runner, events)."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from service import __version__, errors
from service.events import JobEvents
from service.routes import captures, health, jobs, rigs, tokens
from service.services import Services, render_job
from service.settings import Settings, load_settings
from storage import tokens as tokrepo

log = logging.getLogger("matacq")

DESCRIPTION = """
matacq turns image sets of light domes and coaxial scanners into materials.

Authenticate with `Authorization: Bearer <token>`. Scopes nest:
`admin` ⊇ `upload` ⊇ `read`. Each endpoint says which one it needs.
"""


def create_app(settings: Settings | None = None, *, executor: bool = True) -> FastAPI:
    """Build the app. ``executor=False`` serves the API without running jobs."""
    settings = settings or load_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        services = Services.open(settings, executor=executor)
        if settings.admin_token:
            with services.db.session() as s:
                tokrepo.ensure_token(s, settings.admin_token, ["admin"], "MATACQ_ADMIN_TOKEN")
        services.events = JobEvents(services.db, render_job)
        services.events.start()
        app.state.services = services
        try:
            yield
        finally:
            await services.events.stop()
            services.close()

    app = FastAPI(
        title="matacq",
        version=__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        openapi_tags=[
            {"name": "health", "description": "Is the service ready?"},
            {"name": "jobs", "description": "The durable job queue: state, progress, events."},
            {"name": "captures", "description": "Manifests, resumable uploads (tus 1.0), archives, commit."},
            {"name": "rigs", "description": "Versioned rig calibrations."},
            {"name": "tokens", "description": "API tokens and their scopes."},
        ],
    )
    app.include_router(health.router)
    app.include_router(jobs.router)
    app.include_router(captures.router)
    app.include_router(captures.schemas_router)
    app.include_router(rigs.router)
    app.include_router(rigs.schema_router)
    app.include_router(tokens.router)
    errors.install(app)
    _document_wire_formats(app)
    return app


def _document_wire_formats(app: FastAPI) -> None:
    """Routes that read raw bodies (size caps, our own problem lists) still document them."""
    from acquisition.manifest import CaptureManifest, RigCalibration

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            from fastapi.openapi.utils import get_openapi

            spec = get_openapi(title=app.title, version=app.version, description=app.description,
                               routes=app.routes, tags=app.openapi_tags)
            comps = spec.setdefault("components", {}).setdefault("schemas", {})
            for model in (CaptureManifest, RigCalibration):
                sch = model.model_json_schema(ref_template="#/components/schemas/{model}")
                comps.update(sch.pop("$defs", {}))
                comps[model.__name__] = sch
            app.openapi_schema = spec
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def ensure_first_admin_token(services: Services) -> str | None:
    """On a fresh embedded install, create one admin token and return its secret (shown once)."""
    with services.db.session() as s:
        if tokrepo.count(s) == 0:
            return tokrepo.create_token(s, ["admin"], "first admin (created at first start)")[1]
    return None


def openapi_schema() -> dict[str, Any]:
    """The OpenAPI document without starting anything."""
    return create_app(Settings(), executor=False).openapi()
