"""A capture's processing results: reconstruction, samples, fits; job artifacts."""

from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, status
from fastapi.responses import FileResponse

from service import captures
from service.auth import ReadToken, UploadToken
from service.deps import ServicesDep
from service.errors import ProblemError
from service.inputs import StrictRoute
from service.routes.common import refusal
from service.schemas import FitRequest, JobPublic, JsonObject, ReconstructionPublic, SamplesPublic
from service.services import Services
from storage import captures as caprepo
from storage import jobs as jobrepo
from storage.errors import NotFound
from storage.models import Artifact, Job, JobState

router = APIRouter(prefix="/v1/captures", tags=["pipeline"], route_class=StrictRoute)
artifacts = APIRouter(prefix="/v1/jobs", tags=["jobs"], route_class=StrictRoute)
_NO_CAPTURE = refusal(404, "no such capture, or it has no such job")


def _latest(services: Services, capture_id: str, kind: str, *,
            states: tuple[JobState, ...]) -> Job | None:
    with services.db.session() as s:
        caprepo.get_capture(s, capture_id)
        return jobrepo.latest_job(s, capture_id, kind, states=states)


def _stage(services: Services, capture_id: str, kind: str) -> tuple[Job, dict[str, Artifact]]:
    job = _latest(services, capture_id, kind, states=(JobState.SUCCEEDED,))
    if job is None:
        pending = _latest(services, capture_id, kind,
                          states=(JobState.QUEUED, JobState.RUNNING, JobState.FAILED))
        if pending is None:
            raise NotFound(f"{kind} job", capture_id, f"capture {capture_id} has no {kind} job: "
                           "commit it first")
        raise ProblemError(409, f"the {kind} job {pending.id} is {pending.state}"
                           + (f": {pending.error}" if pending.error else ""))
    with services.db.session() as s:
        arts = {a.name: a for a in jobrepo.artifacts_of(s, job.id)}
    return job, arts


def _report(services: Services, art: Artifact | None) -> JsonObject | None:
    if art is None:
        return None
    with services.blobs.open(art.sha256) as f:
        return dict(json.load(f))


@router.get("/{capture_id}/reconstruction", summary="The registered geometry: views, errors, "
            "mesh and texel-map summary, and the registration report",
            responses={**_NO_CAPTURE,
                       409: {"description": "registration not done (yet), or failed"}})
def reconstruction(capture_id: str, services: ServicesDep, _: ReadToken) -> ReconstructionPublic:
    job, arts = _stage(services, capture_id, "register")
    return ReconstructionPublic.of(job, _report(services, arts.get("report.json")))


@router.get("/{capture_id}/reconstruction/mesh.ply", summary="The registered mesh (PLY with UVs)",
            response_class=FileResponse)
def reconstruction_mesh(capture_id: str, services: ServicesDep, _: ReadToken) -> FileResponse:
    _job, arts = _stage(services, capture_id, "register")
    return FileResponse(services.blobs.local_path(arts["mesh.ply"].sha256), media_type="application/x-ply",
                        filename=f"{capture_id}.ply")


@router.get("/{capture_id}/samples", summary="Statistics of the extracted samples (and the dense "
            "tensor, where the rig has one)", responses={**_NO_CAPTURE, 409: {}})
def samples(capture_id: str, services: ServicesDep, _: ReadToken) -> SamplesPublic:
    job, arts = _stage(services, capture_id, "extract")
    return SamplesPublic.of(job, _report(services, arts.get("report.json")) or {})


@router.post("/{capture_id}/fits", status_code=status.HTTP_202_ACCEPTED,
             summary="Queue a fit (SSF, completion or compression) on the capture's samples",
             response_model=JobPublic,
             responses={**_NO_CAPTURE,
                        **refusal(409, "the capture has no extraction to fit"),
                        **refusal(422, "unknown model or parameters, a dense-tensor model on a "
                                  "rig without fixed directions, or a fit whose estimated "
                                  "memory or package exceeds its limit (the reason states the "
                                  "estimate and the limit)")})
async def create_fit(capture_id: str, body: FitRequest, services: ServicesDep,
                     _: UploadToken) -> JobPublic:
    body.check()
    job, extract_id = await asyncio.to_thread(captures.queue_fit, services, capture_id, body)
    return JobPublic.of(job, [extract_id])


@router.get("/{capture_id}/fits", summary="The fit jobs of a capture, newest first",
            response_model=list[JobPublic])
def list_fits(capture_id: str, services: ServicesDep, _: ReadToken) -> list[JobPublic]:
    with services.db.session() as s:
        items, _total = jobrepo.list_jobs(s, kind="fit", capture_id=capture_id, limit=500)
        return [JobPublic.of(j) for j in items]


@artifacts.get("/{job_id}/artifacts/{name:path}", summary="Download one output of a job",
               response_class=FileResponse,
               responses=refusal(404, "no such output"))
def job_artifact(job_id: str, name: str, services: ServicesDep, _: ReadToken) -> FileResponse:
    with services.db.session() as s:
        art = jobrepo.artifact(s, job_id, name)
    if art is None or art.media_type == "application/x-directory":
        raise NotFound("artifact", name, f"job {job_id} has no downloadable output {name!r}")
    return FileResponse(services.blobs.local_path(art.sha256), media_type=art.media_type,
                        filename=name.rsplit("/", 1)[-1])
