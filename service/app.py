"""The FastAPI application and its lifespan (storage, executor, runner, events)."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse
from fastapi.routing import APIRoute

from service import __version__, errors
from service.routes import (
    captures,
    health,
    jobs,
    materials,
    models,
    pipeline,
    rigs,
    tokens,
    uploads,
    viewer,
)
from service.services import Services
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
        events = services.events
        assert events is not None  # Services.open makes them; they run on this event loop
        events.start()
        app.state.services = services
        try:
            yield
        finally:
            await events.stop()
            services.close()

    app = FastAPI(
        title="matacq",
        version=__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # served by _mount_docs from local assets
        redoc_url=None,
        openapi_tags=[
            {"name": "health", "description": "Is the service ready?"},
            {"name": "jobs", "description": "The durable job queue: state, progress, events."},
            {"name": "captures", "description": "Manifests, commit, listing and deletion."},
            {"name": "uploads", "description": "Resumable uploads (tus 1.0 + checksum) and archives."},
            {"name": "rigs", "description": "Versioned rig calibrations."},
            {"name": "tokens", "description": "API tokens and their scopes."},
            {"name": "pipeline", "description": "Registration, samples and fits of a capture."},
            {"name": "models", "description": "The fit models and their parameters."},
            {"name": "materials", "description": "Fitted materials, their packages and share links."},
        ],
    )
    routers = [health.router, jobs.router, captures.router, uploads.router, captures.schemas_router,
               rigs.router,
               rigs.schema_router, tokens.router, materials.router, materials.shared,
               pipeline.router, pipeline.artifacts, viewer.router, viewer.shared, models.router]
    for r in routers:
        app.include_router(r)
    app.state.routers = routers
    errors.install(app)
    _install_input_guards(app)
    _document_wire_formats(app)
    _mount_web(app)
    _mount_docs(app)
    return app


DOCS_ASSETS = "/docs-assets"
# The documentation pages may load from the service only. ReDoc's sidebar shows a Redocly logo
# from its CDN (hidden when it cannot load); the policy stops even that request.
DOCS_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval' blob:; "
            "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
            "worker-src 'self' blob:; connect-src 'self'")


def _mount_docs(app: FastAPI) -> None:
    """Swagger UI at /docs and ReDoc at /redoc from the assets the ``fastapi-offline`` wheel
    ships (Swagger UI 5, ReDoc 2), not from a CDN: the pages work with no internet."""
    from pathlib import Path

    import fastapi_offline
    from fastapi.openapi.docs import (
        get_redoc_html,
        get_swagger_ui_html,
        get_swagger_ui_oauth2_redirect_html,
    )
    from fastapi.staticfiles import StaticFiles

    assets = Path(fastapi_offline.__file__).parent / "static"
    app.mount(DOCS_ASSETS, StaticFiles(directory=assets), name="docs-assets")
    openapi_url = app.openapi_url or "/openapi.json"
    oauth2_redirect = app.swagger_ui_oauth2_redirect_url or "/docs/oauth2-redirect"

    @app.get("/docs", include_in_schema=False)
    def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        page = get_swagger_ui_html(
            openapi_url=root + openapi_url,
            title=f"{app.title} – API documentation",
            oauth2_redirect_url=root + oauth2_redirect,
            swagger_js_url=f"{root}{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{root}{DOCS_ASSETS}/favicon.png",
            # no badge that asks validator.swagger.io about our schema
            swagger_ui_parameters={"validatorUrl": None, "persistAuthorization": True},
        )
        page.headers["Content-Security-Policy"] = DOCS_CSP
        return page

    @app.get(oauth2_redirect, include_in_schema=False)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        page = get_redoc_html(
            openapi_url=root + openapi_url,
            title=f"{app.title} – API reference",
            redoc_js_url=f"{root}{DOCS_ASSETS}/redoc.standalone.js",
            redoc_favicon_url=f"{root}{DOCS_ASSETS}/favicon.png",
            with_google_fonts=False,
        )
        page.headers["Content-Security-Policy"] = DOCS_CSP
        return page


def _mount_web(app: FastAPI) -> None:
    from fastapi.responses import RedirectResponse
    from fastapi.staticfiles import StaticFiles

    from web import ROOT

    app.mount("/dashboard", StaticFiles(directory=ROOT / "dashboard", html=True), name="dashboard")
    viewer.mount_pages(app, ROOT)

    @app.get("/", include_in_schema=False)
    def index() -> RedirectResponse:
        return RedirectResponse("/dashboard/")


def _document_wire_formats(app: FastAPI) -> None:
    """Routes that read raw bodies (size caps, our own problem lists) still document them."""
    from acquisition.manifest import CaptureManifest, RigCalibration

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            from fastapi.openapi.utils import get_openapi

            spec = get_openapi(title=app.title, version=app.version, description=app.description,
                               routes=app.routes, tags=app.openapi_tags)
            _document_scopes(app, spec)
            _document_errors(spec)
            comps = spec.setdefault("components", {}).setdefault("schemas", {})
            for model in (CaptureManifest, RigCalibration):
                sch = model.model_json_schema(ref_template="#/components/schemas/{model}")
                comps.update(sch.pop("$defs", {}))
                comps[model.__name__] = sch
            app.openapi_schema = spec
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def route_scope(route: APIRoute) -> str:
    """The scope a route needs (``public`` when it takes no token)."""
    from fastapi.dependencies.models import Dependant

    def walk(dep: Dependant) -> str | None:
        name = getattr(dep.call, "__name__", "")
        if name.startswith("require_"):
            return name.removeprefix("require_")
        for sub in dep.dependencies:
            found = walk(sub)
            if found:
                return found
        return None

    return walk(route.dependant) or "public"


def _document_scopes(app: FastAPI, spec: dict[str, Any]) -> None:
    for route in (r for router in app.state.routers for r in router.routes):
        if not isinstance(route, APIRoute):
            continue
        scope = route_scope(route)
        for method in route.methods or ():
            op = spec["paths"].get(route.path_format, {}).get(method.lower())
            if op is not None:
                op["x-matacq-scope"] = scope
                note = ("No token needed." if scope == "public"
                        else f"Needs a token with the `{scope}` scope.")
                op["description"] = (op.get("description", "") + "\n\n" + note).strip()


def _install_input_guards(app: FastAPI) -> None:
    """NUL in a path or query is refused before routing (bodies: see service.inputs)."""
    from service.inputs import InputGuard

    app.add_middleware(InputGuard)


ERROR_DOCS = {
    "401": "no token, or an invalid or revoked one (`WWW-Authenticate: Bearer`)",
    "403": "the token lacks the scope this operation needs",
    "422": "invalid request: a parameter or the body is wrong (each problem names its field)",
    "503": "the data dir or the database is read-only (reads keep working)",
    "507": "no space left on the data dir or in the database (reads keep working)",
}


def _document_errors(spec: dict[str, Any]) -> None:
    """Every error answer is ``ProblemsPublic``: say so on every operation, with 401/403 on
    every one that needs a token, instead of FastAPI's own ``HTTPValidationError``."""
    from service.errors import ProblemsPublic

    comps = spec.setdefault("components", {}).setdefault("schemas", {})
    sch = ProblemsPublic.model_json_schema(ref_template="#/components/schemas/{model}")
    comps.update(sch.pop("$defs", {}))
    comps["ProblemsPublic"] = sch
    for name in ("HTTPValidationError", "ValidationError"):
        comps.pop(name, None)
    body = {"application/json": {"schema": {"$ref": "#/components/schemas/ProblemsPublic"}}}
    for path_item in spec.get("paths", {}).values():
        for method, op in path_item.items():
            if not isinstance(op, dict) or "responses" not in op:
                continue
            responses = op["responses"]
            codes = set()
            if op.get("x-matacq-scope", "public") != "public":
                codes |= {"401", "403"}
            if op.get("parameters") or op.get("requestBody"):
                codes.add("422")
            if method in ("post", "put", "patch", "delete"):  # writes: see service/errors.py
                codes |= {"503", "507"}
            for code in sorted(codes):
                responses.setdefault(code, {"description": ERROR_DOCS[code]})
            op["responses"] = responses = dict(sorted(responses.items()))
            for code, resp in responses.items():
                if code[0] in "45":
                    own = resp.get("content", {}).get("application/json", {}).get("schema", {})
                    if not own or own.get("$ref", "").endswith("/HTTPValidationError"):
                        resp["content"] = body if method != "head" else {}
                    resp.setdefault("description", ERROR_DOCS.get(code, "error"))
                    if not resp["description"] or resp["description"] == "Validation Error":
                        resp["description"] = ERROR_DOCS.get(code, "error")


def ensure_first_admin_token(services: Services) -> str | None:
    """On a fresh embedded install, create one admin token and return its secret (shown once)."""
    with services.db.session() as s:
        if tokrepo.count(s) == 0:
            return tokrepo.create_token(s, ["admin"], "first admin (created at first start)")[1]
    return None


def openapi_schema() -> dict[str, Any]:
    """The OpenAPI document without starting anything."""
    return create_app(Settings(), executor=False).openapi()
