from __future__ import annotations

from fastapi import APIRouter, Response, status
from fastapi.responses import FileResponse

from service.auth import ReadToken, UploadToken
from service.deps import Limit, Offset, ServicesDep
from service.inputs import StrictRoute
from service.routes.common import refusal
from service.schemas import JsonObject, MaterialPublic, MaterialsPublic, SharePublic
from service.services import Services
from storage import materials as matrepo
from storage.errors import NotFound
from storage.models import Artifact, Job
from storage.package import read_header

router = APIRouter(prefix="/v1/materials", tags=["materials"], route_class=StrictRoute)
shared = APIRouter(prefix="/v1/shared", tags=["materials"], route_class=StrictRoute)
MEDIA = "application/vnd.matacq.material"
NO_MATERIAL = refusal(404, "no such material")
NO_SHARE = refusal(404, "no such shared material (the link is wrong or was revoked)")


def _public(services: Services, job: Job, art: Artifact, *, header: bool = False,
            secret: str | None = None) -> MaterialPublic:
    head: JsonObject | None = None
    if header:
        with services.blobs.open(art.sha256) as f:
            head = read_header(f.read(1 << 20))[0]
    return MaterialPublic.of(job, art, header=head, secret=secret)


def _get(services: Services, job_id: str) -> tuple[Job, Artifact]:
    with services.db.session() as s:
        return matrepo.get_material(s, job_id)


@router.get("", response_model=MaterialsPublic, summary="Materials (results of succeeded fits)")
def list_materials(services: ServicesDep, _: ReadToken, capture_id: str | None = None,
                   limit: Limit = 50, offset: Offset = 0) -> MaterialsPublic:
    with services.db.session() as s:
        rows, total = matrepo.list_materials(s, capture_id, limit, offset)
        return MaterialsPublic(items=[_public(services, j, a) for j, a in rows], total=total)


@router.get("/{job_id}", response_model=MaterialPublic, summary="One material with its header and "
            "fit report", responses=NO_MATERIAL)
def get_material(job_id: str, services: ServicesDep, _: ReadToken) -> MaterialPublic:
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
def create_share(job_id: str, services: ServicesDep, _: UploadToken) -> SharePublic:
    _get(services, job_id)
    with services.db.session() as s:
        share, secret = matrepo.create_share(s, job_id)
        return SharePublic.of(share, secret)


@router.get("/{job_id}/shares", response_model=list[SharePublic], summary="This material's links "
            "(their secrets are not shown again)", responses=NO_MATERIAL)
def list_shares(job_id: str, services: ServicesDep, _: UploadToken) -> list[SharePublic]:
    _get(services, job_id)  # 404 unless it is a material
    with services.db.session() as s:
        return [SharePublic.of(sh) for sh in matrepo.list_shares(s, job_id)]


@router.delete("/{job_id}/shares/{share_id}", status_code=204, summary="Revoke a link",
               responses=refusal(404, "no such share of this material"))
def revoke_share(job_id: str, share_id: str, services: ServicesDep, _: UploadToken) -> Response:
    with services.db.session() as s:
        if not matrepo.revoke_share(s, job_id, share_id):
            raise NotFound("share", share_id, f"no share {share_id} of material {job_id}")
    return Response(status_code=204)


def _shared(services: Services, secret: str) -> tuple[Job, Artifact]:
    with services.db.session() as s:
        job_id = matrepo.resolve_share(s, secret)
    if job_id is None:
        raise NotFound("share", "", "no such shared material (the link is wrong or was revoked)")
    return _get(services, job_id)


@shared.get("/{secret}", response_model=MaterialPublic, summary="A shared material (no token: "
            "the link is the credential)", responses=NO_SHARE)
def get_shared(secret: str, services: ServicesDep) -> MaterialPublic:
    job, art = _shared(services, secret)
    return _public(services, job, art, header=True, secret=secret)


@shared.get("/{secret}/package", summary="A shared material's package",
            response_class=FileResponse, responses={200: {"content": {MEDIA: {}}}, **NO_SHARE})
def get_shared_package(secret: str, services: ServicesDep) -> FileResponse:
    _job, art = _shared(services, secret)
    return FileResponse(services.blobs.path(art.sha256), media_type=MEDIA)
