from __future__ import annotations

from enum import StrEnum
from typing import TYPE_CHECKING, Literal, overload

from fastapi import APIRouter, Request, Response, status
from fastapi.responses import JSONResponse

from service.auth import ReadToken, UploadToken
from service.deps import Limit, Offset, ServicesDep
from service.errors import ProblemError
from service.http_cache import CACHED_RESPONSES, immutable_response
from service.inputs import StrictRoute
from service.routes.common import Responses, refusal
from service.schemas import JobPublic, JsonObject, MaterialPublic, MaterialsPublic, SharePublic
from service.services import Services
from storage import materials as matrepo
from storage.blobs import artifact_tree
from storage.errors import NotFound
from storage.jobs import ArtifactRef
from storage.models import Artifact, Job, JobState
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


# --------------------------------------------------------------- registration, texel map
# (what the viewer routes and the export checks share)

MESH = "mesh.ply"
TEXELS = "texels.zarr"


@overload
def registration_of(services: Services, job_id: str) -> dict[str, ArtifactRef]: ...
@overload
def registration_of(services: Services, job_id: str, *, required: Literal[False]
                    ) -> dict[str, ArtifactRef] | None: ...


def registration_of(services: Services, job_id: str, *, required: bool = True
                    ) -> dict[str, ArtifactRef] | None:
    """Artifacts (name → sha256, meta) of the nearest ancestor of ``job_id`` that produced
    both a mesh and a texel map; where none did, 409 (``required``) or None."""
    from storage import jobs as jobrepo

    with services.db.session() as s:
        arts = jobrepo.nearest_ancestor_artifacts(s, job_id, (MESH, TEXELS))
    if arts is None and required:
        raise ProblemError(409, f"material {job_id} descends from no registration with a mesh "
                           "and a texel map: there is no geometry to draw it on")
    return arts


def texel_map_of(services: Services, arts: dict[str, ArtifactRef]) -> TexelMap:
    """The texel map among a registration's artifacts (:func:`registration_of`)."""
    from acquisition.texels import TexelMap

    return TexelMap.load(artifact_tree(services.blobs, services.settings.data_dir,
                                       arts[TEXELS]["sha256"], arts[TEXELS]["meta"]))


# ----------------------------------------------------------------------------- exports
# (docs/material-format.md, "Exports"): a job per (material, format, export version), its
# output an artifact served as the package is

class ExportFormat(StrEnum):
    glb = "glb"
    exr = "exr"
    npz = "npz"


EXPORT_MEDIA = {"glb": "model/gltf-binary", "exr": "application/zip", "npz": "application/x-npz"}
EXPORT_SUFFIX = {"glb": "glb", "exr": "exr.zip", "npz": "npz"}
_EXPORT_COMMON: Responses = {
    **NO_MATERIAL,
    202: {"model": JobPublic, "description": "The export is being made: the body is its "
          "job (``Location``: /v1/jobs/{id}); ask again once it has succeeded"},
    **refusal(409, "the material descends from no registration (glb, exr: no atlas to bake "
              "on), or its export job failed (the detail gives its error; POST queues it "
              "again)"),
    **refusal(422, "the material cannot be relit (a dense model, indexed by the capture's "
              "views and lights): no glb or exr")}
EXPORT_RESPONSES: Responses = {
    200: {"content": {m: {} for m in EXPORT_MEDIA.values()},
          "description": "The export: glb (model/gltf-binary), exr (application/zip: one "
          "OpenEXR per factor texture and material.json), npz; strong ETag = its sha256"},
    **_EXPORT_COMMON, **CACHED_RESPONSES}


def _export_job(services: Services, job: Job, fmt: str, *, again: bool) -> Job:
    """The export job of (material, format, version): the one job that holds its key,
    queued when none does (or, with ``again``, when it failed or was cancelled). One job
    however many requests ask at once: the database's unique key decides
    (``storage.jobs.submit_unique``), not a lock of this process."""
    from service.jobs.exports import VERSION, export_key, relightable
    from storage import jobs as jobrepo

    if fmt != "npz":
        model = str(job.params.get("model", ""))
        if not relightable(model):
            raise ProblemError(422, f"a {model!r} material cannot be relit (it is indexed by the "
                               f"capture's views and lights): no {fmt} export; npz has its "
                               "arrays", [{"file": None, "field": "format",
                                           "reason": "not relightable"}])
        registration_of(services, job.id)
    exp, created = jobrepo.submit_unique(
        services.db, export_key(job.id, fmt), "export",
        replace=(JobState.FAILED, JobState.CANCELLED) if again else (),
        capture_id=job.capture_id, parents=[job.id],
        params={"material": job.id, "format": fmt, "version": VERSION},
        max_attempts=services.settings.job_max_attempts)
    if created and services.runner is not None:
        services.runner.wake()
    return exp


def _export_answer(request: Request, services: Services, exp: Job, material: str, fmt: str,
                   *, secret: str | None = None) -> Response:
    """200/206/304 with the export, 409 where its job ended without one, else 202 with the
    job. ``secret``: the answer of a share link (cached publicly; the holder polls the link,
    it cannot read /v1/jobs nor queue a failed export again)."""
    from service.jobs.exports import FORMATS
    from storage import jobs as jobrepo

    if exp.state == JobState.SUCCEEDED:
        with services.db.session() as s:
            art = jobrepo.artifact(s, exp.id, FORMATS[fmt][0])
        if art is not None:
            return immutable_response(request, services.blobs.local_path(art.sha256),
                                      etag=art.sha256, media_type=EXPORT_MEDIA[fmt],
                                      public=secret is not None,
                                      filename=f"{material}.{EXPORT_SUFFIX[fmt]}")
    if exp.state in (JobState.FAILED, JobState.CANCELLED, JobState.SUCCEEDED):
        again = ("the material's owner can queue it again" if secret is not None
                 else "POST to queue it again")
        raise ProblemError(409, f"the {fmt} export of material {material} (job {exp.id}) "
                           f"{exp.state}: {exp.error or 'no output'}; {again}")
    with services.db.session() as s:
        parents = jobrepo.parents_of(s, [exp.id])[exp.id]
    body = JobPublic.of(exp, parents).model_dump(mode="json")
    location = f"/v1/jobs/{exp.id}"
    if secret is not None:  # no worker address through a public link
        body["worker"] = None
        location = f"/v1/shared/{secret}/export/{fmt}"
    return JSONResponse(body, status_code=202, headers={"Location": location,
                                                        "Retry-After": "1"})


@router.get("/{job_id}/export/{format}", summary="The material exported: glb (glTF 2.0 with "
            "a GGX lobe per texel fitted to it), exr (an OpenEXR per factor texture, zipped "
            "with a JSON sidecar) or npz (its arrays); 202 while the export job runs",
            response_class=Response, responses=EXPORT_RESPONSES,
            description="The first request queues an export job (one per material, format "
            "and export version) and answers 202 with it; later ones answer 202 until it has "
            "succeeded, then serve its output with the package's caching (strong ETag, 304, "
            "Range). The job's `export.json` artifact (and its result) gives the GGX "
            "approximation's error against the held-out images (docs/material-format.md).")
def export_material(job_id: str, format: ExportFormat, request: Request,
                    services: ServicesDep, _: ReadToken) -> Response:
    job, _art = _get(services, job_id)
    exp = _export_job(services, job, format.value, again=False)
    return _export_answer(request, services, exp, job_id, format.value)


@router.post("/{job_id}/export/{format}", status_code=status.HTTP_202_ACCEPTED,
             response_model=JobPublic, summary="Queue the material's export (again, where the "
             "last one failed); the job that makes it",
             responses={k: v for k, v in _EXPORT_COMMON.items() if k != 202})
def queue_export(job_id: str, format: ExportFormat, services: ServicesDep, _: UploadToken
                 ) -> JobPublic:
    job, _art = _get(services, job_id)
    exp = _export_job(services, job, format.value, again=True)
    with services.db.session() as s:
        from storage import jobs as jobrepo

        parents = jobrepo.parents_of(s, [exp.id])[exp.id]
    return JobPublic.of(exp, parents)


@shared.get("/{secret}/export/{format}", summary="A shared material exported (glb, exr or "
            "npz; cached publicly: the link is the credential); 202 while the export job runs",
            response_class=Response, responses={
                **{k: v for k, v in EXPORT_RESPONSES.items() if k not in (404, 202, 409)},
                **NO_SHARE,
                202: {"model": JobPublic, "description": "The export is being made: the body "
                      "is its job (no worker address); ask again (``Location``: this URL) "
                      "once it has succeeded"},
                **refusal(409, "the material descends from no registration (glb, exr: no "
                          "atlas to bake on), or its export job failed (the detail gives its "
                          "error; only the material's owner can queue it again)")},
            description="What `GET /v1/materials/{id}/export/{format}` answers, through the "
            "link: the first request queues the material's export job (the same one job per "
            "material, format and export version) and answers 202 with it; later ones answer "
            "202 until it has succeeded, then serve its output with the shared package's "
            "caching (strong ETag, `public, immutable`, 304, Range). A share holder triggers "
            "only that export of the material it can see: a failed one answers 409 until the "
            "owner POSTs `/v1/materials/{id}/export/{format}`.")
def export_shared(secret: str, format: ExportFormat, request: Request,
                  services: ServicesDep) -> Response:
    job, _art = _shared(services, secret)
    exp = _export_job(services, job, format.value, again=False)
    return _export_answer(request, services, exp, job.id, format.value, secret=secret)
