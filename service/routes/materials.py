from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Response, status
from fastapi.responses import FileResponse
from pydantic import BaseModel

from service.auth import ReadToken, UploadToken
from service.deps import Limit, Offset, ServicesDep
from service.inputs import StrictRoute
from service.services import Services
from storage import materials as matrepo
from storage.package import read_header

router = APIRouter(prefix="/v1/materials", tags=["materials"], route_class=StrictRoute)
shared = APIRouter(prefix="/v1/shared", tags=["materials"], route_class=StrictRoute)
MEDIA = "application/vnd.matacq.material"
NO_MATERIAL: dict[int | str, dict[str, Any]] = {404: {"description": "no such material"}}
NO_SHARE: dict[int | str, dict[str, Any]] = {
    404: {"description": "no such shared material (the link is wrong or was revoked)"}}
#: Models the web viewer draws (docs/material-format.md); the others get no viewer_url.
VIEWER_MODELS = ("microfacet",)


class MaterialPublic(BaseModel):
    id: str
    capture_id: str | None
    model: str
    params: dict[str, Any]
    size: int
    created_at: str | None
    report: dict[str, Any] | None
    header: dict[str, Any] | None = None
    package_url: str
    viewer_url: str | None = None
    """The web viewer's page for this material (null for models it cannot draw)."""
    mesh_url: str
    texels_url: str


class MaterialsPublic(BaseModel):
    items: list[MaterialPublic]
    total: int


class SharePublic(BaseModel):
    id: str
    url: str | None = None
    created_at: str
    revoked: bool


def _public(services: Services, job: Any, art: Any, *, header: bool = False,
            secret: str | None = None) -> dict[str, Any]:
    base = f"/v1/shared/{secret}" if secret else f"/v1/materials/{job.id}"
    model = job.params.get("model", "")
    out = {"id": job.id, "capture_id": job.capture_id, "model": model,
           "params": job.params.get("params", {}), "size": art.size,
           "created_at": job.finished_at.isoformat() if job.finished_at else None,
           "report": job.result, "package_url": f"{base}/package",
           "viewer_url": None if model not in VIEWER_MODELS
           else (f"/viewer/shared/{secret}" if secret else f"/viewer/{job.id}"),
           "mesh_url": f"{base}/mesh.ply", "texels_url": f"{base}/texels"}
    if header:
        with services.blobs.open(art.sha256) as f:
            head = f.read(1 << 20)
        out["header"] = read_header(head)[0]
    return out


def _get(services: Services, job_id: str) -> tuple[Any, Any]:
    with services.db.session() as s:
        try:
            return matrepo.get_material(s, job_id)
        except matrepo.NotFound:
            raise HTTPException(404, f"no material {job_id}") from None


@router.get("", response_model=MaterialsPublic, summary="Materials (results of succeeded fits)")
def list_materials(services: ServicesDep, _: ReadToken, capture_id: str | None = None,
                   limit: Limit = 50, offset: Offset = 0) -> dict[str, Any]:
    with services.db.session() as s:
        rows, total = matrepo.list_materials(s, capture_id, limit, offset)
        return {"items": [_public(services, j, a) for j, a in rows], "total": total}


@router.get("/{job_id}", response_model=MaterialPublic, summary="One material with its header and "
            "fit report", responses=NO_MATERIAL)
def get_material(job_id: str, services: ServicesDep, _: ReadToken) -> dict[str, Any]:
    job, art = _get(services, job_id)
    return _public(services, job, art, header=True)


@router.get("/{job_id}/package", summary="The material package (binary; JSON header + arrays)",
            response_class=FileResponse, responses={200: {"content": {MEDIA: {}}}, 404: {}})
def get_package(job_id: str, services: ServicesDep, _: ReadToken) -> FileResponse:
    _job, art = _get(services, job_id)
    return FileResponse(services.blobs.path(art.sha256), media_type=MEDIA,
                        filename=f"{job_id}.mtqm")


@router.post("/{job_id}/shares", status_code=status.HTTP_201_CREATED, response_model=SharePublic,
             summary="Create an unguessable read-only link to this material",
             responses=NO_MATERIAL)
def create_share(job_id: str, services: ServicesDep, _: UploadToken) -> dict[str, Any]:
    _get(services, job_id)
    with services.db.session() as s:
        share, secret = matrepo.create_share(s, job_id)
        return {"id": share.id, "url": f"/v1/shared/{secret}", "created_at": share.created_at.isoformat(),
                "revoked": False}


@router.get("/{job_id}/shares", response_model=list[SharePublic], summary="This material's links "
            "(their secrets are not shown again)", responses=NO_MATERIAL)
def list_shares(job_id: str, services: ServicesDep, _: UploadToken) -> list[dict[str, Any]]:
    _get(services, job_id)  # 404 unless it is a material
    with services.db.session() as s:
        return [{"id": sh.id, "created_at": sh.created_at.isoformat(), "revoked": sh.revoked}
                for sh in matrepo.list_shares(s, job_id)]


@router.delete("/{job_id}/shares/{share_id}", status_code=204, summary="Revoke a link",
               responses={404: {"description": "no such share of this material"}})
def revoke_share(job_id: str, share_id: str, services: ServicesDep, _: UploadToken) -> Response:
    with services.db.session() as s:
        if not matrepo.revoke_share(s, job_id, share_id):
            raise HTTPException(404, f"no share {share_id} of material {job_id}")
    return Response(status_code=204)


def _shared(services: Services, secret: str) -> tuple[Any, Any]:
    with services.db.session() as s:
        job_id = matrepo.resolve_share(s, secret)
    if job_id is None:
        raise HTTPException(404, "no such shared material (the link is wrong or was revoked)")
    return _get(services, job_id)


@shared.get("/{secret}", response_model=MaterialPublic, summary="A shared material (no token: "
            "the link is the credential)", responses=NO_SHARE)
def get_shared(secret: str, services: ServicesDep) -> dict[str, Any]:
    job, art = _shared(services, secret)
    return _public(services, job, art, header=True, secret=secret)


@shared.get("/{secret}/package", summary="A shared material's package",
            response_class=FileResponse, responses={200: {"content": {MEDIA: {}}}, **NO_SHARE})
def get_shared_package(secret: str, services: ServicesDep) -> FileResponse:
    _job, art = _shared(services, secret)
    return FileResponse(services.blobs.path(art.sha256), media_type=MEDIA)
