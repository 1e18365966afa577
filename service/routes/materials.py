from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import APIRouter, Request, Response, status

from service.auth import ReadToken, UploadToken
from service.deps import Limit, Offset, ServicesDep
from service.errors import ProblemError
from service.http_cache import CACHED_RESPONSES, derived_etag, immutable_response
from service.inputs import StrictRoute
from service.routes.common import Responses, refusal
from service.schemas import JsonObject, MaterialPublic, MaterialsPublic, SharePublic
from service.services import Services
from storage import materials as matrepo
from storage.blobs import artifact_tree
from storage.errors import NotFound
from storage.jobs import ArtifactRef
from storage.models import Artifact, Job
from storage.package import read_header

if TYPE_CHECKING:
    from acquisition.texels import TexelMap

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


#: The package download's documented answers (docs/material-format.md, "Downloads over HTTP").
PACKAGE_RESPONSES: Responses = {
    200: {"content": {MEDIA: {}}, "description": "The package (gzip-coded when the client "
          "accepts it and it saves ≥ 10 %); strong ETag = the package's sha256"},
    **CACHED_RESPONSES}


def _package(request: Request, services: Services, art: Artifact, name: str, *, public: bool
             ) -> Response:
    return immutable_response(request, services.blobs.local_path(art.sha256), etag=art.sha256,
                              media_type=MEDIA, public=public, filename=name)


@router.get("/{job_id}/package", summary="The material package (binary; JSON header + arrays)",
            response_class=Response, responses={**PACKAGE_RESPONSES, **NO_MATERIAL})
def get_package(job_id: str, request: Request, services: ServicesDep, _: ReadToken) -> Response:
    _job, art = _get(services, job_id)
    return _package(request, services, art, f"{job_id}.mtqm", public=False)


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


@shared.get("/{secret}/package", summary="A shared material's package (cached publicly: "
            "the link is the credential)", response_class=Response,
            responses={**PACKAGE_RESPONSES, **NO_SHARE})
def get_shared_package(secret: str, request: Request, services: ServicesDep) -> Response:
    job, art = _shared(services, secret)
    return _package(request, services, art, f"{job.id}.mtqm", public=True)


# ----------------------------------------------------------------------------- exports
# (docs/material-format.md, "npz export" and "EXR export"; cached as the package is)

NPZ_ETAG = "npz/1"
EXR_ETAG = "exr/1"
EXPORT_RESPONSES: Responses = {
    **NO_MATERIAL, **CACHED_RESPONSES,
    **refusal(409, "the material's stored data cannot be read (or, for EXR, it descends from "
              "no registration: no atlas to bake on)")}


def _registration(services: Services, job_id: str) -> dict[str, ArtifactRef] | None:
    from service.routes.viewer import MESH, TEXELS
    from storage import jobs as jobrepo

    with services.db.session() as s:
        return jobrepo.nearest_ancestor_artifacts(s, job_id, (MESH, TEXELS))


def _texel_map(services: Services, reg: dict[str, ArtifactRef]) -> TexelMap:
    from acquisition.texels import TexelMap
    from service.routes.viewer import TEXELS

    return TexelMap.load(artifact_tree(services.blobs, services.settings.data_dir,
                                       reg[TEXELS]["sha256"], reg[TEXELS]["meta"]))


@router.get("/{job_id}/export/npz", summary="The material as numpy .npz: its arrays, the texel "
            "map and a JSON `metadata` entry (docs/material-format.md)", response_class=Response,
            responses={200: {"content": {"application/x-npz": {}}}, **EXPORT_RESPONSES})
def export_npz(job_id: str, request: Request, services: ServicesDep, _: ReadToken) -> Response:
    from service.export_npz import npz_bytes
    from service.routes.viewer import TEXELS
    from storage.package import read_package

    _job, art = _get(services, job_id)
    reg = _registration(services, job_id)

    def body() -> bytes:
        try:
            header, arrays = read_package(services.blobs.local_path(art.sha256).read_bytes())
            return npz_bytes(header, arrays, None if reg is None else _texel_map(services, reg))
        except (OSError, ValueError, KeyError) as exc:
            raise ProblemError(409, f"material {job_id} cannot be exported: {exc}") from None

    etag = derived_etag(NPZ_ETAG, art.sha256, *([reg[TEXELS]["sha256"]] if reg else []))
    return immutable_response(request, body, etag=etag, media_type="application/x-npz",
                              public=False, filename=f"{job_id}.npz")


@router.get("/{job_id}/export/exr", summary="A microfacet material's parameter maps baked into "
            "its UV atlas as one multi-channel OpenEXR (docs/material-format.md)",
            response_class=Response,
            responses={200: {"content": {"image/x-exr": {}}}, **EXPORT_RESPONSES,
                       **refusal(422, "the material is not a microfacet one")})
def export_exr(job_id: str, request: Request, services: ServicesDep, _: ReadToken) -> Response:
    from service.export_exr import exr_bytes
    from service.routes.viewer import TEXELS
    from storage.package import read_package

    job, art = _get(services, job_id)
    model = job.params.get("model", "")
    if model != "microfacet":
        raise ProblemError(422, f"only microfacet materials export as EXR maps; {job_id} is "
                           f"{model!r}", [{"file": None, "field": "model",
                                           "reason": "not microfacet"}])
    reg = _registration(services, job_id)
    if reg is None:
        raise ProblemError(409, f"material {job_id} descends from no registration: there is "
                           "no UV atlas to bake its maps on")

    def body() -> bytes:
        try:
            header, arrays = read_package(services.blobs.local_path(art.sha256).read_bytes())
            return exr_bytes(header, _texel_map(services, reg), arrays)
        except (OSError, ValueError, KeyError) as exc:
            raise ProblemError(409, f"material {job_id} cannot be exported: {exc}") from None

    etag = derived_etag(EXR_ETAG, art.sha256, reg[TEXELS]["sha256"])
    return immutable_response(request, body, etag=etag, media_type="image/x-exr",
                              public=False, filename=f"{job_id}.exr")
