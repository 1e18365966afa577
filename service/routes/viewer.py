"""What the web viewer needs besides a material's package: the registered mesh and texel map
the fit descends from (docs/material-format.md, "Texel ↔ UV"), by material id or share link.

The fit's package holds per-texel arrays only; which atlas pixel a texel is, and its normal,
live in the ``texels.zarr`` of the nearest ``register`` ancestor of the fit job. The texel
endpoint sends those arrays (``ij``, ``normal``, ``tangent``) in the package container, so the
viewer lays the parameters out on the atlas itself (T-sized downloads, not H×W ones).
"""

from __future__ import annotations

import io
from pathlib import Path

from fastapi import APIRouter, FastAPI, HTTPException, Request, Response
from fastapi.responses import FileResponse

from service.auth import ReadToken
from service.deps import ServicesDep
from service.errors import ProblemError
from service.http_cache import CACHED_RESPONSES, derived_etag, immutable_response
from service.inputs import StrictRoute
from service.routes.common import refusal
from service.routes.materials import _get, _shared
from service.services import Services
from storage import jobs as jobrepo
from storage.jobs import ArtifactRef
from storage.package import write_package

router = APIRouter(prefix="/v1/materials", tags=["materials"], route_class=StrictRoute)
shared = APIRouter(prefix="/v1/shared", tags=["materials"], route_class=StrictRoute)

MESH = "mesh.ply"
TEXELS = "texels.zarr"
TEXEL_MAP_MEDIA = "application/vnd.matacq.material"
_RESPONSES = {
    **refusal(404, "no such material (or share link)"),
    **refusal(409, "the material's fit descends from no registration (mesh and texel map)"),
    **CACHED_RESPONSES,
}
#: Bumped when what a derived download holds changes (its ETag is over this and its inputs).
TEXELS_ETAG = "texel-map/1"
GLB_ETAG = "glb/1"


def registration_of(services: Services, job_id: str) -> dict[str, ArtifactRef]:
    """Artifacts (name → sha256, meta) of the nearest ancestor of ``job_id`` that produced
    both a mesh and a texel map; 409 when none."""
    with services.db.session() as s:
        arts = jobrepo.nearest_ancestor_artifacts(s, job_id, (MESH, TEXELS))
    if arts is None:
        raise ProblemError(409, f"material {job_id} descends from no registration with a mesh "
                           "and a texel map: the viewer has no geometry to draw it on")
    return arts


def _mesh(request: Request, services: Services, job_id: str, public: bool) -> Response:
    arts = registration_of(services, job_id)
    sha = arts[MESH]["sha256"]
    return immutable_response(request, services.blobs.path(sha), etag=sha,
                              media_type="application/x-ply", public=public,
                              filename=f"{job_id}.ply")


def texel_map_bytes(tree: Path) -> bytes:
    """The texel map's atlas rows/columns, normals and tangents in the package container."""
    from acquisition.texels import TexelMap

    tm = TexelMap.load(tree)
    buf = io.BytesIO()
    write_package(buf, model="texel-map", arrays={"ij": tm.ij.astype("<i4"),
                                                  "normal": tm.normal.astype("<f4"),
                                                  "tangent": tm.tangent.astype("<f4")},
                  meta={"resolution": [int(tm.resolution[0]), int(tm.resolution[1])],
                        "n_texels": len(tm)})
    return buf.getvalue()


def _texels(request: Request, services: Services, job_id: str, public: bool) -> Response:
    arts = registration_of(services, job_id)
    tree = services.settings.data_dir / arts[TEXELS]["meta"]["path"]

    def body() -> bytes:
        try:
            return texel_map_bytes(tree)
        except (OSError, ValueError, KeyError) as exc:
            raise ProblemError(409, f"the texel map of material {job_id} cannot be read: {exc}") \
                from None

    return immutable_response(request, body, etag=derived_etag(TEXELS_ETAG, arts[TEXELS]["sha256"]),
                              media_type=TEXEL_MAP_MEDIA, public=public)


@router.get("/{job_id}/mesh.ply", summary="The registered mesh the material is mapped on (PLY "
            "with per-face UVs)", response_class=Response, responses=_RESPONSES)
def material_mesh(job_id: str, request: Request, services: ServicesDep, _: ReadToken) -> Response:
    _get(services, job_id)
    return _mesh(request, services, job_id, public=False)


@router.get("/{job_id}/texels", summary="The material's texel map: atlas row/column and normal "
            "per texel (package container, docs/material-format.md)", response_class=Response,
            responses={200: {"content": {TEXEL_MAP_MEDIA: {}}}, **_RESPONSES})
def material_texels(job_id: str, request: Request, services: ServicesDep, _: ReadToken
                    ) -> Response:
    _get(services, job_id)
    return _texels(request, services, job_id, public=False)


@shared.get("/{secret}/mesh.ply", summary="A shared material's mesh", response_class=Response,
            responses=_RESPONSES)
def shared_mesh(secret: str, request: Request, services: ServicesDep) -> Response:
    job, _art = _shared(services, secret)
    return _mesh(request, services, job.id, public=True)


@shared.get("/{secret}/texels", summary="A shared material's texel map", response_class=Response,
            responses={200: {"content": {TEXEL_MAP_MEDIA: {}}}, **_RESPONSES})
def shared_texels(secret: str, request: Request, services: ServicesDep) -> Response:
    job, _art = _shared(services, secret)
    return _texels(request, services, job.id, public=True)


@router.get("/{job_id}/export/glb", summary="The material as glTF 2.0 binary: the registered "
            "mesh with baseColor and metallicRoughness textures (microfacet materials; mapping "
            "in docs/material-format.md)", response_class=Response,
            responses={200: {"content": {"model/gltf-binary": {}}}, **_RESPONSES,
                       **refusal(422, "the material is not a microfacet one")})
def export_glb(job_id: str, request: Request, services: ServicesDep, _: ReadToken) -> Response:
    from acquisition.registration.outputs import read_ply
    from acquisition.texels import TexelMap
    from service.export_glb import glb_bytes
    from storage.package import read_package

    job, art = _get(services, job_id)
    model = job.params.get("model", "")
    if model != "microfacet":
        raise ProblemError(422, f"only microfacet materials export as glTF; {job_id} is {model!r}",
                           [{"file": None, "field": "model", "reason": "not microfacet"}])
    arts = registration_of(services, job_id)

    def body() -> bytes:
        try:
            mesh = read_ply(services.blobs.path(arts[MESH]["sha256"]))
            texels = TexelMap.load(services.settings.data_dir / arts[TEXELS]["meta"]["path"])
            _header, arrays = read_package(services.blobs.path(art.sha256).read_bytes())
            return glb_bytes(mesh, texels, arrays)
        except (OSError, ValueError, KeyError) as exc:
            raise ProblemError(409, f"material {job_id} cannot be exported: {exc}") from None

    etag = derived_etag(GLB_ETAG, art.sha256, arts[MESH]["sha256"], arts[TEXELS]["sha256"])
    return immutable_response(request, body, etag=etag, media_type="model/gltf-binary",
                              public=False, filename=f"{job_id}.glb")


def mount_pages(app: FastAPI, web_root: Path) -> None:
    """``/viewer/{material_id}`` and ``/viewer/shared/{secret}``: the viewer page (it reads
    which from its address); its modules under ``/viewer/static/``."""
    from fastapi.staticfiles import StaticFiles

    page = web_root / "viewer" / "index.html"
    app.mount("/viewer/static", StaticFiles(directory=web_root / "viewer"), name="viewer")

    @app.get("/viewer/shared/{secret}", include_in_schema=False)
    def viewer_shared(secret: str) -> FileResponse:
        return FileResponse(page, media_type="text/html")

    @app.get("/viewer/{material_id}", include_in_schema=False)
    def viewer_page(material_id: str) -> FileResponse:
        if material_id == "static":
            raise HTTPException(404, "not a material")
        return FileResponse(page, media_type="text/html")
