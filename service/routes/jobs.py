from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, HTTPException, Request, status
from sse_starlette import EventSourceResponse, ServerSentEvent

from service.auth import AdminToken, ReadToken, UploadToken
from service.deps import Limit, Offset, ServicesDep, SessionDep
from service.inputs import StrictRoute
from service.jobs import get_kind
from service.schemas import JobCreate, JobPublic, JobsPublic, JobState
from service.services import render_job
from storage import jobs as jobrepo
from storage.models import FINAL_STATES

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], route_class=StrictRoute)

NOT_FOUND = {404: {"description": "no such job"}}


def _public(session: Any, job: Any) -> dict[str, Any]:
    parents = jobrepo.parents_of(session, [job.id])[job.id]
    return render_job(job, parents, jobrepo.artifacts_of(session, job.id))


def _load(services: Any, job_id: str) -> dict[str, Any]:
    with services.db.session() as s:
        try:
            return _public(s, jobrepo.get_job(s, job_id))
        except jobrepo.JobNotFound:
            raise HTTPException(404, f"no job {job_id}") from None


@router.get("", response_model=JobsPublic, summary="List jobs, newest first")
def list_jobs(
    session: SessionDep,
    _: ReadToken,
    state: JobState | None = None,
    kind: str | None = None,
    capture_id: str | None = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> dict[str, Any]:
    items, total = jobrepo.list_jobs(
        session, state=state, kind=kind, capture_id=capture_id, limit=limit, offset=offset
    )
    parents = jobrepo.parents_of(session, [j.id for j in items])
    nxt = offset + len(items)
    return {
        "items": [render_job(j, parents[j.id]) for j in items],
        "total": total,
        "limit": limit,
        "offset": offset,
        "next_offset": nxt if nxt < total else None,
    }


@router.post(
    "",
    response_model=JobPublic,
    status_code=status.HTTP_201_CREATED,
    summary="Queue a job of a registered kind (operators; the pipeline queues its own)",
    responses={422: {"description": "unknown kind, parent or capture"}},
)
def create_job(body: JobCreate, services: ServicesDep, _: AdminToken) -> dict[str, Any]:
    if get_kind(body.kind) is None:
        raise HTTPException(422, f"unknown job kind {body.kind!r}")
    try:
        job = services.submit(
            body.kind,
            params=body.params,
            inputs=body.inputs,
            capture_id=body.capture_id,
            parents=body.parents,
            **({"max_attempts": body.max_attempts} if body.max_attempts else {}),
        )
    except jobrepo.JobNotFound as exc:
        raise HTTPException(422, f"unknown parent job {exc.args[0]}") from None
    except jobrepo.CaptureNotFound as exc:
        raise HTTPException(422, f"unknown capture {exc.args[0]}") from None
    return _load(services, job.id)


SSE_DOC = {
    200: {
        "description": "text/event-stream: a `snapshot` event, then a `job` event per change",
        "content": {"text/event-stream": {"example": 'event: job\ndata: {"id": "…", "state": "running"}\n\n'}},
    }
}


@router.get("/events", summary="Server-sent events of every job change", responses=SSE_DOC)
async def all_events(
    request: Request,
    services: ServicesDep,
    _: ReadToken,
    capture_id: str | None = None,
    kind: str | None = None,
) -> EventSourceResponse:
    assert services.events is not None
    queue = services.events.subscribe()

    def snapshot() -> list[dict[str, Any]]:
        with services.db.session() as s:
            items, _total = jobrepo.list_jobs(s, capture_id=capture_id, kind=kind, limit=200)
            parents = jobrepo.parents_of(s, [j.id for j in items])
            return [render_job(j, parents[j.id]) for j in items]

    def wanted(ev: dict[str, Any]) -> bool:
        return (capture_id is None or ev["capture_id"] == capture_id) and (
            kind is None or ev["kind"] == kind
        )

    async def stream() -> AsyncIterator[ServerSentEvent]:
        try:
            snap = await asyncio.to_thread(snapshot)
            sent = {j["id"]: j["version"] for j in snap}
            yield ServerSentEvent(json.dumps(snap), event="snapshot")
            while True:
                ev = await queue.get()
                if wanted(ev) and sent.get(ev["id"], 0) < ev["version"]:
                    sent[ev["id"]] = ev["version"]
                    yield ServerSentEvent(json.dumps(ev), event="job", id=f"{ev['id']}:{ev['version']}")
        finally:
            services.events.unsubscribe(queue)  # type: ignore[union-attr]

    return EventSourceResponse(stream(), ping=15)


@router.get("/{job_id}", response_model=JobPublic, summary="One job", responses=NOT_FOUND)
def get_job(job_id: str, services: ServicesDep, _: ReadToken) -> dict[str, Any]:
    return _load(services, job_id)


@router.get(
    "/{job_id}/events",
    summary="Server-sent events of one job; the stream ends after its final state",
    responses={**SSE_DOC, **NOT_FOUND},
)
async def job_events(job_id: str, services: ServicesDep, _: ReadToken) -> EventSourceResponse:
    assert services.events is not None
    snap = await asyncio.to_thread(_load, services, job_id)
    queue = services.events.subscribe()

    async def stream() -> AsyncIterator[ServerSentEvent]:
        try:
            version = snap["version"]
            yield ServerSentEvent(json.dumps(snap), event="snapshot")
            state = snap["state"]
            while state not in FINAL_STATES:
                ev = await queue.get()
                if ev["id"] != job_id or ev["version"] <= version:
                    continue
                version, state = ev["version"], ev["state"]
                yield ServerSentEvent(json.dumps(ev), event="job", id=f"{job_id}:{version}")
            yield ServerSentEvent(json.dumps({"id": job_id, "state": state}), event="end")
        finally:
            services.events.unsubscribe(queue)  # type: ignore[union-attr]

    return EventSourceResponse(stream(), ping=15)


@router.post(
    "/{job_id}/cancel",
    response_model=JobPublic,
    summary="Cancel a queued job, or ask a running one to stop at its next check",
    responses={**NOT_FOUND, 409: {"description": "the job has already ended"}},
)
def cancel_job(job_id: str, services: ServicesDep, _: UploadToken) -> dict[str, Any]:
    try:
        jobrepo.request_cancel(services.db, job_id)
    except jobrepo.JobNotFound:
        raise HTTPException(404, f"no job {job_id}") from None
    except jobrepo.InvalidTransition as exc:
        raise HTTPException(409, str(exc)) from None
    return _load(services, job_id)


@router.post(
    "/{job_id}/retry",
    response_model=JobPublic,
    summary="Requeue a failed or cancelled job (and the dependants it stopped)",
    responses={**NOT_FOUND, 409: {"description": "the job is not failed or cancelled"}},
)
def retry_job(job_id: str, services: ServicesDep, _: UploadToken) -> dict[str, Any]:
    try:
        jobrepo.retry(services.db, job_id, services.settings.job_max_attempts)
    except jobrepo.JobNotFound:
        raise HTTPException(404, f"no job {job_id}") from None
    except jobrepo.InvalidTransition as exc:
        raise HTTPException(409, str(exc)) from None
    if services.runner is not None:
        services.runner.wake()
    return _load(services, job_id)
