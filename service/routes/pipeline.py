"""A capture's processing results: reconstruction, samples, fits; job artifacts."""

from __future__ import annotations

import asyncio
import json
from typing import Any

from fastapi import APIRouter, HTTPException, status
from fastapi.responses import FileResponse

from service import captures
from service.auth import ReadToken, UploadToken
from service.deps import ServicesDep
from service.errors import ProblemError
from service.inputs import StrictRoute
from service.routes.captures import FitRequest
from service.services import Services, render_job
from storage import captures as caprepo
from storage import jobs as jobrepo
from storage.models import Artifact, Job

router = APIRouter(prefix="/v1/captures", tags=["pipeline"], route_class=StrictRoute)
artifacts = APIRouter(prefix="/v1/jobs", tags=["jobs"], route_class=StrictRoute)


def _latest(services: Services, capture_id: str, kind: str, *, states: tuple[str, ...]) -> Job | None:
    with services.db.session() as s:
        try:
            caprepo.get_capture(s, capture_id)
        except caprepo.NotFound:
            raise HTTPException(404, f"no capture {capture_id}") from None
        return jobrepo.latest_job(s, capture_id, kind, states=states)


def _stage(services: Services, capture_id: str, kind: str) -> tuple[Job, dict[str, Artifact]]:
    job = _latest(services, capture_id, kind, states=("succeeded",))
    if job is None:
        pending = _latest(services, capture_id, kind, states=("queued", "running", "failed"))
        if pending is None:
            raise HTTPException(404, f"capture {capture_id} has no {kind} job: commit it first")
        raise ProblemError(409, f"the {kind} job {pending.id} is {pending.state}"
                           + (f": {pending.error}" if pending.error else ""))
    with services.db.session() as s:
        arts = {a.name: a for a in jobrepo.artifacts_of(s, job.id)}
    return job, arts


def _report(services: Services, art: Artifact | None) -> dict[str, Any] | None:
    if art is None:
        return None
    with services.blobs.open(art.sha256) as f:
        return dict(json.load(f))


@router.get("/{capture_id}/reconstruction", summary="The registered geometry: views, errors, "
            "mesh and texel-map summary, and the registration report",
            responses={404: {}, 409: {"description": "registration not done (yet), or failed"}})
def reconstruction(capture_id: str, services: ServicesDep, _: ReadToken) -> dict[str, Any]:
    job, arts = _stage(services, capture_id, "register")
    base = f"/v1/jobs/{job.id}/artifacts"
    return {"job": job.id, "summary": job.result, "report": _report(services, arts.get("report.json")),
            "mesh_url": f"{base}/mesh.ply", "cameras_url": f"{base}/cameras.json",
            "points_url": f"{base}/points.ply", "report_url": f"{base}/report.json"}


@router.get("/{capture_id}/reconstruction/mesh.ply", summary="The registered mesh (PLY with UVs)",
            response_class=FileResponse)
def reconstruction_mesh(capture_id: str, services: ServicesDep, _: ReadToken) -> FileResponse:
    _job, arts = _stage(services, capture_id, "register")
    return FileResponse(services.blobs.path(arts["mesh.ply"].sha256), media_type="application/x-ply",
                        filename=f"{capture_id}.ply")


@router.get("/{capture_id}/samples", summary="Statistics of the extracted samples (and the dense "
            "tensor, where the rig has one)", responses={404: {}, 409: {}})
def samples(capture_id: str, services: ServicesDep, _: ReadToken) -> dict[str, Any]:
    job, arts = _stage(services, capture_id, "extract")
    report = _report(services, arts.get("report.json")) or {}
    return {"job": job.id, "summary": job.result, "stats": report.get("stats"),
            "dense": report.get("dense"), "masked": report.get("masked"),
            "holdout_images": report.get("holdout_images"), "warnings": report.get("warnings"),
            "timings_s": report.get("timings_s"), "report_url": f"/v1/jobs/{job.id}/artifacts/report.json"}


@router.post("/{capture_id}/fits", status_code=status.HTTP_202_ACCEPTED,
             summary="Queue a fit (SSF, completion or compression) on the capture's samples",
             responses={404: {}, 409: {"description": "the capture has no extraction to fit"},
                        422: {"description": "unknown model or parameters, or a dense-tensor "
                              "model on a rig without fixed directions"}})
async def create_fit(capture_id: str, body: FitRequest, services: ServicesDep,
                     _: UploadToken) -> dict[str, Any]:
    body.check()
    try:
        job, extract_id = await asyncio.to_thread(captures.queue_fit, services, capture_id, body)
    except caprepo.NotFound:
        raise HTTPException(404, f"no capture {capture_id}") from None
    return render_job(job, [extract_id])


@router.get("/{capture_id}/fits", summary="The fit jobs of a capture, newest first")
def list_fits(capture_id: str, services: ServicesDep, _: ReadToken) -> list[dict[str, Any]]:
    with services.db.session() as s:
        items, _total = jobrepo.list_jobs(s, kind="fit", capture_id=capture_id, limit=500)
        return [render_job(j) for j in items]


@artifacts.get("/{job_id}/artifacts/{name:path}", summary="Download one output of a job",
               response_class=FileResponse, responses={404: {}})
def job_artifact(job_id: str, name: str, services: ServicesDep, _: ReadToken) -> FileResponse:
    with services.db.session() as s:
        art = jobrepo.artifact(s, job_id, name)
    if art is None or art.media_type == "application/x-directory":
        raise HTTPException(404, f"job {job_id} has no downloadable output {name!r}")
    return FileResponse(services.blobs.path(art.sha256), media_type=art.media_type,
                        filename=name.rsplit("/", 1)[-1])
