from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, Request, status
from sqlalchemy.orm import Session
from sse_starlette import EventSourceResponse, ServerSentEvent

from service.auth import AdminToken, ReadToken, UploadToken
from service.deps import Limit, Offset, ServicesDep, SessionDep
from service.errors import ProblemError
from service.events import JobEvent
from service.inputs import StrictRoute
from service.jobs import get_kind
from service.routes.common import refusal
from service.schemas import JobCreate, JobPublic, JobsPublic
from service.services import Services
from storage import jobs as jobrepo
from storage.errors import NotFound
from storage.models import FINAL_STATES, Job, JobState

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], route_class=StrictRoute)

NOT_FOUND = refusal(404, "no such job")


def _public(session: Session, job: Job) -> JobPublic:
    parents = jobrepo.parents_of(session, [job.id])[job.id]
    return JobPublic.of(job, parents, jobrepo.artifacts_of(session, job.id))


def _load(services: Services, job_id: str) -> JobPublic:
    with services.db.session() as s:
        return _public(s, jobrepo.get_job(s, job_id))


@router.get("", response_model=JobsPublic, summary="List jobs, newest first")
def list_jobs(
    session: SessionDep,
    _: ReadToken,
    state: JobState | None = None,
    kind: str | None = None,
    capture_id: str | None = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> JobsPublic:
    items, total = jobrepo.list_jobs(
        session, state=state, kind=kind, capture_id=capture_id, limit=limit, offset=offset
    )
    parents = jobrepo.parents_of(session, [j.id for j in items])
    nxt = offset + len(items)
    return JobsPublic(items=[JobPublic.of(j, parents[j.id]) for j in items], total=total,
                      limit=limit, offset=offset, next_offset=nxt if nxt < total else None)


@router.post(
    "",
    response_model=JobPublic,
    status_code=status.HTTP_201_CREATED,
    summary="Queue a job of a registered kind (operators; the pipeline queues its own)",
    responses={422: {"description": "unknown kind, parent or capture"}},
)
def create_job(body: JobCreate, services: ServicesDep, _: AdminToken) -> JobPublic:
    if get_kind(body.kind) is None:
        raise ProblemError(422, f"unknown job kind {body.kind!r}")
    try:
        job = services.submit(
            body.kind,
            params=body.params,
            inputs=body.inputs,
            capture_id=body.capture_id,
            parents=body.parents,
            **({"max_attempts": body.max_attempts} if body.max_attempts else {}),
        )
    except NotFound as exc:  # named by the body, not the path: a 422, not a 404
        what = "parent job" if exc.kind == "job" else exc.kind
        raise ProblemError(422, f"unknown {what} {exc.key}") from None
    return _load(services, job.id)


SSE_DOC: dict[int | str, dict[str, Any]] = {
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

    def snapshot() -> list[JobPublic]:
        with services.db.session() as s:
            items, _total = jobrepo.list_jobs(s, capture_id=capture_id, kind=kind, limit=200)
            parents = jobrepo.parents_of(s, [j.id for j in items])
            return [JobPublic.of(j, parents[j.id]) for j in items]

    def wanted(ev: JobEvent) -> bool:
        return (capture_id is None or ev["capture_id"] == capture_id) and (
            kind is None or ev["kind"] == kind
        )

    async def stream() -> AsyncIterator[ServerSentEvent]:
        try:
            snap = await asyncio.to_thread(snapshot)
            sent = {j.id: j.version for j in snap}
            yield ServerSentEvent(json.dumps([j.model_dump(mode="json") for j in snap]),
                                  event="snapshot")
            while True:
                ev = await queue.get()
                if wanted(ev) and sent.get(ev["id"], 0) < ev["version"]:
                    sent[ev["id"]] = ev["version"]
                    yield ServerSentEvent(json.dumps(ev), event="job", id=f"{ev['id']}:{ev['version']}")
        finally:
            services.events.unsubscribe(queue)  # type: ignore[union-attr]

    return EventSourceResponse(stream(), ping=15)


@router.get("/{job_id}", response_model=JobPublic, summary="One job", responses=NOT_FOUND)
def get_job(job_id: str, services: ServicesDep, _: ReadToken) -> JobPublic:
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
            version = snap.version
            yield ServerSentEvent(json.dumps(snap.model_dump(mode="json")), event="snapshot")
            state: str = snap.state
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
def cancel_job(job_id: str, services: ServicesDep, _: UploadToken) -> JobPublic:
    try:
        jobrepo.request_cancel(services.db, job_id)
    except jobrepo.InvalidTransition as exc:
        raise ProblemError(409, str(exc)) from None
    return _load(services, job_id)


@router.post(
    "/{job_id}/retry",
    response_model=JobPublic,
    summary="Requeue a failed or cancelled job (and the dependants it stopped)",
    responses={**NOT_FOUND, 409: {"description": "the job is not failed or cancelled"}},
)
def retry_job(job_id: str, services: ServicesDep, _: UploadToken) -> JobPublic:
    try:
        jobrepo.retry(services.db, job_id, services.settings.job_max_attempts)
    except jobrepo.InvalidTransition as exc:
        raise ProblemError(409, str(exc)) from None
    if services.runner is not None:
        services.runner.wake()
    return _load(services, job_id)
