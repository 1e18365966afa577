"""Job rows and their state machine.

``queued → running → succeeded | failed | cancelled``. The database is the
source of truth; Dask only executes. An attempt *claims* its job by
compare-and-set on ``(state='queued', attempts=n)`` and from then on holds a
lease identified by ``attempts = n + 1``: every later write of that attempt
(heartbeat, progress, result) is conditional on it, so an attempt whose lease
was taken away (its worker presumed dead, the job requeued) can no longer
change the row, and its outputs never become visible.

The lease is renewed by whoever can see that the attempt is alive: the runner,
from Dask's view of the task and its worker (:func:`renew_leases`), and the
attempt's own heartbeat thread as a fallback. A job whose cancellation was
requested never goes back to ``queued``: whatever ends its attempt ends it.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypedDict

from sqlalchemy import and_, case, delete, func, literal, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, aliased

from storage.db import Database
from storage.errors import NotFound as NotFound  # re-exported: `jobrepo.NotFound` is the same class
from storage.models import (
    FINAL_STATES,
    JOB_STATES,
    PARENT_ERRORS,
    Artifact,
    Capture,
    ErrorKind,
    Job,
    JobParent,
    JobState,
    utcnow,
)


class InvalidTransition(ValueError):
    pass


@dataclass(frozen=True)
class ArtifactSpec:
    name: str
    sha256: str
    size: int
    media_type: str = "application/octet-stream"
    meta: dict[str, Any] = field(default_factory=dict)


def _bump() -> dict[str, Any]:
    return {"version": Job.version + 1, "updated_at": utcnow()}


def create_job(
    session: Session,
    kind: str,
    *,
    params: dict[str, Any] | None = None,
    inputs: dict[str, Any] | None = None,
    capture_id: str | None = None,
    parents: Sequence[str] = (),
    max_attempts: int = 3,
) -> Job:
    if capture_id is not None and session.get(Capture, capture_id) is None:
        raise NotFound("capture", capture_id)
    job = Job(
        kind=kind,
        params=dict(params or {}),
        inputs=dict(inputs or {}),
        capture_id=capture_id,
        max_attempts=max_attempts,
        message="queued",
    )
    session.add(job)
    session.flush()
    for pid in dict.fromkeys(parents):
        if session.get(Job, pid) is None:
            raise NotFound("job", pid)
        session.add(JobParent(job_id=job.id, parent_id=pid))
    session.flush()
    return job


def submit_job(db: Database, kind: str, *, capture_id: str | None = None,
               parents: Sequence[str] = (), **kw: Any) -> Job:
    """:func:`create_job` in a transaction of its own. A capture or parent deleted between
    the check and the commit is :class:`NotFound` (kind ``capture`` or ``job``) too, not
    the database's foreign-key error."""
    try:
        with db.session() as s:
            return create_job(s, kind, capture_id=capture_id, parents=parents, **kw)
    except IntegrityError:
        with db.session() as s:
            if capture_id is not None and s.get(Capture, capture_id) is None:
                raise NotFound("capture", capture_id) from None
            for pid in parents:
                if s.get(Job, pid) is None:
                    raise NotFound("job", pid) from None
        raise


#: attempts of :func:`submit_unique` to either create the key's job or read its holder
_UNIQUE_TRIES = 8


def submit_unique(db: Database, key: str, kind: str, *,
                  replace: Collection[JobState] = (), capture_id: str | None = None,
                  parents: Sequence[str] = (), **kw: Any) -> tuple[Job, bool]:
    """The job that holds ``key`` (``jobs.unique_key``, a unique index), created as
    :func:`create_job` creates one where no job holds it; ``(job, created)``.

    The database makes it one job however many callers ask at once, in this process or
    others, on SQLite and PostgreSQL: the new row carries the key, so of two concurrent
    inserts one commits and the other fails on the index and then reads the winner. A
    holder in one of the ``replace`` states (say failed, cancelled) gives its key up to a
    new job in the new job's transaction, by compare-and-set on (id, key, state): two
    callers replacing at once also make one job, and a holder retried meanwhile keeps it.
    A capture or parent that is gone is :class:`NotFound`, as in :func:`submit_job`."""
    states = [JobState(st) for st in replace]
    for _ in range(_UNIQUE_TRIES):
        with db.session() as s:
            held = s.scalar(select(Job).where(Job.unique_key == key))
        if held is not None and held.state not in states:
            return held, False
        try:
            with db.session() as s:
                if held is not None:
                    res = s.execute(update(Job).where(Job.id == held.id, Job.unique_key == key,
                                                      Job.state.in_(states))
                                    .values(unique_key=None, **_bump()))
                    if res.rowcount != 1:  # type: ignore[attr-defined]
                        continue  # retried or replaced by someone else: read it again
                job = create_job(s, kind, capture_id=capture_id, parents=parents, **kw)
                job.unique_key = key
                s.flush()
            with db.session() as s:  # as stored
                return get_job(s, job.id), True
        except IntegrityError:
            with db.session() as s:  # the key's holder, or a capture or parent deleted
                if capture_id is not None and s.get(Capture, capture_id) is None:
                    raise NotFound("capture", capture_id) from None
                for pid in parents:
                    if s.get(Job, pid) is None:
                        raise NotFound("job", pid) from None
    raise RuntimeError(f"no job holds key {key!r} and none could be created in "
                       f"{_UNIQUE_TRIES} tries")


def get_job(session: Session, job_id: str) -> Job:
    job = session.get(Job, job_id)
    if job is None:
        raise NotFound("job", job_id)
    return job


def parents_of(session: Session, job_ids: Iterable[str]) -> dict[str, list[str]]:
    ids = list(job_ids)
    out: dict[str, list[str]] = {i: [] for i in ids}
    if not ids:
        return out
    rows = session.execute(
        select(JobParent.job_id, JobParent.parent_id).where(JobParent.job_id.in_(ids))
    )
    for jid, pid in rows:
        out[jid].append(pid)
    return out


def list_jobs(
    session: Session,
    *,
    state: JobState | None = None,
    kind: str | None = None,
    capture_id: str | None = None,
    limit: int = 50,
    offset: int = 0,
) -> tuple[list[Job], int]:
    cond = []
    if state is not None:
        cond.append(Job.state == state)
    if kind is not None:
        cond.append(Job.kind == kind)
    if capture_id is not None:
        cond.append(Job.capture_id == capture_id)
    where = and_(*cond) if cond else None
    q = select(Job).order_by(Job.created_at.desc(), Job.id)
    c = select(func.count()).select_from(Job)
    if where is not None:
        q = q.where(where)
        c = c.where(where)
    total = int(session.scalar(c) or 0)
    return list(session.scalars(q.limit(limit).offset(offset))), total


class ArtifactRef(TypedDict):
    """Where an artifact's bytes are: its blob (``sha256``, ``size``) and its ``meta``."""

    sha256: str
    size: int
    meta: dict[str, Any]


def nearest_ancestor_artifacts(session: Session, job_id: str,
                               names: Sequence[str]) -> dict[str, ArtifactRef] | None:
    """The artifacts (name → ``{sha256, size, meta}``) of the nearest ancestor of ``job_id``
    that produced every one of ``names``: parents first, the newest first among one
    generation; None when no ancestor did."""
    frontier, seen = [job_id], {job_id}
    while frontier:
        parents = parents_of(session, frontier)
        level = [p for jid in frontier for p in parents[jid] if p not in seen]
        seen.update(level)
        level.sort(key=lambda pid: get_job(session, pid).created_at, reverse=True)
        for pid in level:
            arts = {a.name: ArtifactRef(sha256=a.sha256, size=a.size, meta=dict(a.meta or {}))
                    for a in artifacts_of(session, pid)}
            if all(n in arts for n in names):
                return arts
        frontier = level
    return None


def children_of_kind(session: Session, parent_id: str, kind: str) -> list[Job]:
    """The jobs of ``kind`` that have ``parent_id`` among their parents, newest first."""
    return list(session.scalars(
        select(Job).join(JobParent, JobParent.job_id == Job.id)
        .where(JobParent.parent_id == parent_id, Job.kind == kind)
        .order_by(Job.created_at.desc(), Job.id)))


def artifacts_of(session: Session, job_id: str) -> list[Artifact]:
    return list(session.scalars(select(Artifact).where(Artifact.job_id == job_id).order_by(Artifact.name)))


def artifact(session: Session, job_id: str, name: str) -> Artifact | None:
    """Job ``job_id``'s output called ``name``, if it has one."""
    return session.scalar(select(Artifact).where(Artifact.job_id == job_id, Artifact.name == name))


def latest_job(session: Session, capture_id: str, kind: str, *,
               states: Sequence[str]) -> Job | None:
    """The newest job of ``kind`` on capture ``capture_id`` in one of ``states``."""
    return session.scalar(select(Job).where(Job.capture_id == capture_id, Job.kind == kind,
                                            Job.state.in_(list(states)))
                          .order_by(Job.created_at.desc()).limit(1))


# --- the attempt's side (runs on a worker) -------------------------------------------


def claim(db: Database, job_id: str, expected_attempts: int, worker: str) -> int | None:
    """Claim a queued job for one attempt; returns the attempt number, or None if lost."""
    now = utcnow()
    with db.session() as s:
        res = s.execute(
            update(Job)
            .where(Job.id == job_id, Job.state == JobState.QUEUED,
                   Job.attempts == expected_attempts)
            .values(
                state=JobState.RUNNING,
                attempts=expected_attempts + 1,
                worker=worker,
                started_at=now,
                heartbeat_at=now,
                message="running",
                error=None,
                error_kind=None,
                **_bump(),
            )
        )
        return expected_attempts + 1 if res.rowcount == 1 else None  # type: ignore[attr-defined]


def _held(job_id: str, attempt: int) -> Any:
    return and_(Job.id == job_id, Job.attempts == attempt, Job.state == JobState.RUNNING)


def heartbeat(db: Database, job_id: str, attempt: int) -> tuple[bool, bool]:
    """Renew the lease. Returns (still held, cancel requested)."""
    with db.session() as s:
        res = s.execute(update(Job).where(_held(job_id, attempt)).values(heartbeat_at=utcnow()))
        if res.rowcount != 1:  # type: ignore[attr-defined]
            return False, False
        cancel = s.scalar(select(Job.cancel_requested).where(Job.id == job_id))
        return True, bool(cancel)


def renew_leases(db: Database, held: Iterable[tuple[str, int, str]]) -> list[str]:
    """Renew the leases of attempts seen alive from outside: ``(job id, attempt, worker)``.

    The runner calls this for tasks that Dask reports running on a live worker, so
    that an attempt whose own threads cannot run (native code holding the GIL, a
    starved CPU) keeps its lease. Each renewal is a compare-and-set on the attempt
    *and* its worker; returns the ids renewed."""
    renewed = []
    now = utcnow()
    with db.session() as s:
        for job_id, attempt, worker in held:
            res = s.execute(update(Job).where(_held(job_id, attempt), Job.worker == worker)
                            .values(heartbeat_at=now))
            if res.rowcount == 1:  # type: ignore[attr-defined]
                renewed.append(job_id)
    return renewed


def report_progress(
    db: Database, job_id: str, attempt: int, progress: float, message: str
) -> tuple[bool, bool]:
    """Write progress (and renew the lease). Returns (still held, cancel requested).

    Once a cancel was requested the message stays "cancelling": the stage a job reports
    on its way out must not hide that it is stopping."""
    p = min(max(float(progress), 0.0), 1.0)
    msg = case((Job.cancel_requested.is_(True), Job.message), else_=message[:2000])
    with db.session() as s:
        res = s.execute(
            update(Job)
            .where(_held(job_id, attempt))
            .values(progress=p, message=msg, heartbeat_at=utcnow(), **_bump())
        )
        if res.rowcount != 1:  # type: ignore[attr-defined]
            return False, False
        cancel = s.scalar(select(Job.cancel_requested).where(Job.id == job_id))
        return True, bool(cancel)


def set_checkpoint(db: Database, job_id: str, attempt: int, sha256: str) -> bool:
    with db.session() as s:
        res = s.execute(update(Job).where(_held(job_id, attempt)).values(checkpoint=sha256))
        return res.rowcount == 1  # type: ignore[attr-defined]


def finish_succeeded(
    db: Database,
    job_id: str,
    attempt: int,
    result: dict[str, Any],
    artifacts: Sequence[ArtifactSpec] = (),
) -> bool:
    """Publish the attempt's result and artifacts atomically, only if it still holds the lease."""
    now = utcnow()
    with db.session() as s:
        res = s.execute(
            update(Job)
            .where(_held(job_id, attempt))
            .values(
                state=JobState.SUCCEEDED,
                progress=1.0,
                message="done",
                result=result,
                finished_at=now,
                heartbeat_at=None,
                **_bump(),
            )
        )
        if res.rowcount != 1:  # type: ignore[attr-defined]
            s.rollback()
            return False
        for a in artifacts:
            s.add(
                Artifact(
                    job_id=job_id,
                    attempt=attempt,
                    name=a.name,
                    sha256=a.sha256,
                    size=a.size,
                    media_type=a.media_type,
                    meta=a.meta,
                )
            )
        return True


def finish_failed(
    db: Database,
    job_id: str,
    attempt: int,
    error: str,
    *,
    error_kind: ErrorKind,
    retryable: bool,
    backoff_s: float,
) -> JobState | None:
    """Record a failure of an attempt. Retryable failures requeue while attempts remain.

    A job whose cancellation was requested ends ``cancelled`` (keeping the error), also
    when the cancel lands between this function's read and its write: the write is
    compare-and-set on the flag it read (:func:`_end_attempt`). Returns the new state, or
    None if the attempt no longer held the lease.
    """
    now = utcnow()

    def values(job: Job) -> dict[str, Any]:
        again = retryable and attempt < job.max_attempts
        out: dict[str, Any] = {"error": error[:20000], "error_kind": error_kind,
                               "heartbeat_at": None}
        if job.cancel_requested:  # asked to stop: never requeued, whatever ended the attempt
            out.update(state=JobState.CANCELLED, message="cancelled", finished_at=now)
        elif again:
            out.update(state=JobState.QUEUED, message=f"attempt {attempt} failed; retrying",
                       not_before=now + dt.timedelta(seconds=backoff_s * attempt), worker=None)
        else:
            out.update(state=JobState.FAILED, message="failed", finished_at=now)
        return out

    return _end_attempt(db, job_id, attempt, values)


def _end_attempt(db: Database, job_id: str, attempt: int,
                 values: Callable[[Job], dict[str, Any]]) -> JobState | None:
    """End running attempt ``attempt`` with ``values(job)``; returns the new state, or None
    when the attempt no longer holds the lease.

    The write is compare-and-set on the lease *and* on the ``cancel_requested`` flag the
    values were computed from: a cancel asked meanwhile (the only change a held row can see)
    makes it read the row again and end the job ``cancelled`` instead of requeuing it."""
    while True:
        with db.session() as s:
            job = s.get(Job, job_id)
            if job is None or job.state != JobState.RUNNING or job.attempts != attempt:
                return None
            cancel = bool(job.cancel_requested)
            vals = values(job)
            res = s.execute(update(Job)
                            .where(_held(job_id, attempt), Job.cancel_requested.is_(cancel))
                            .values(**vals, **_bump()))
            if res.rowcount == 1:  # type: ignore[attr-defined]
                return JobState(vals["state"])


def finish_cancelled(db: Database, job_id: str, attempt: int) -> bool:
    with db.session() as s:
        res = s.execute(
            update(Job)
            .where(_held(job_id, attempt))
            .values(state=JobState.CANCELLED, message="cancelled", finished_at=utcnow(),
                    heartbeat_at=None, **_bump())
        )
        return res.rowcount == 1  # type: ignore[attr-defined]


# --- the operator's side (API, CLI) ---------------------------------------------------


def request_cancel(db: Database, job_id: str) -> Job:
    """Cancel a queued job at once; ask a running one to stop (see ``JobContext.cancelled``).

    Both are compare-and-set on the state, so a job requeued or finished meanwhile is
    never left queued with a pending cancellation."""
    with db.session() as s:
        job = get_job(s, job_id)
        if job.state in FINAL_STATES:
            raise InvalidTransition(f"job {job_id} is already {job.state}")
        res = s.execute(
            update(Job)
            .where(Job.id == job_id, Job.state == JobState.QUEUED)
            .values(state=JobState.CANCELLED, cancel_requested=True, message="cancelled",
                    finished_at=utcnow(), **_bump())
        )
        if res.rowcount != 1:  # type: ignore[attr-defined]
            res = s.execute(
                update(Job)
                .where(Job.id == job_id, Job.state == JobState.RUNNING)
                .values(cancel_requested=True, message="cancelling", **_bump())
            )
        if res.rowcount != 1:  # type: ignore[attr-defined]
            state = s.scalar(select(Job.state).where(Job.id == job_id))
            raise InvalidTransition(f"job {job_id} is already {state}")
    with db.session() as s:
        return get_job(s, job_id)


def end_capture_jobs(session: Session, capture_id: str, message: str) -> list[str]:
    """The capture is going: cancel its queued jobs, ask its running ones to stop, and drop
    every output of its jobs (artifacts, checkpoints; the job rows stay as history).
    Returns the ids of all its jobs. In ``session``: one transaction with the deletion."""
    job_ids = list(session.scalars(select(Job.id).where(Job.capture_id == capture_id)))
    if not job_ids:
        return job_ids
    session.execute(update(Job).where(Job.capture_id == capture_id,
                                      Job.state.in_(("queued", "running")))
                    .values(cancel_requested=True))
    session.execute(update(Job).where(Job.capture_id == capture_id, Job.state == "queued")
                    .values(state="cancelled", message=message, finished_at=utcnow(),
                            **_bump()))
    session.execute(delete(Artifact).where(Artifact.job_id.in_(job_ids)))
    session.execute(update(Job).where(Job.id.in_(job_ids)).values(checkpoint=None))
    return job_ids


def retry(db: Database, job_id: str, extra_attempts: int) -> Job:
    """Requeue a failed or cancelled job, and the descendants that ended because of it."""
    with db.session() as s:
        job = get_job(s, job_id)
        if job.state not in (JobState.FAILED, JobState.CANCELLED):
            raise InvalidTransition(f"only failed or cancelled jobs can be retried (job is {job.state})")
        todo = [job_id]
        seen: set[str] = set()
        while todo:
            jid = todo.pop()
            if jid in seen:
                continue
            seen.add(jid)
            j = get_job(s, jid)
            if jid != job_id and j.error_kind not in PARENT_ERRORS:
                continue
            if j.state not in (JobState.FAILED, JobState.CANCELLED):
                continue
            s.execute(
                update(Job)
                .where(Job.id == jid)
                .values(state=JobState.QUEUED, cancel_requested=False, error=None, error_kind=None,
                        message="queued (retry)", finished_at=None, not_before=None, worker=None,
                        max_attempts=j.attempts + extra_attempts, **_bump())
            )
            todo.extend(s.scalars(select(JobParent.job_id).where(JobParent.parent_id == jid)))
    with db.session() as s:
        return get_job(s, job_id)


# --- the runner's side ----------------------------------------------------------------


def runnable(db: Database, limit: int = 100, *,
             priorities: Mapping[str, int] | None = None,
             default_priority: int = 0) -> list[tuple[str, int]]:
    """Queued jobs whose parents all succeeded and whose backoff has passed: (id, attempts),
    in the order the runner should start them.

    Order: the kind's priority (``priorities[kind]``, else ``default_priority``; lower
    first), then fair sharing between captures within a priority (a capture's n-th waiting
    job, counting its jobs of that priority already running, goes after every other
    capture's (n−1)-th: round robin), then age (first in, first out); ties by id. Jobs
    without a capture share one turn. One query, plain window functions: SQLite ≥ 3.25
    and PostgreSQL."""
    now = utcnow()
    parent = aliased(Job)
    blocked = (
        select(JobParent.job_id)
        .join(parent, parent.id == JobParent.parent_id)
        .where(parent.state != JobState.SUCCEEDED)
    )
    prio = (case(dict(priorities), value=Job.kind, else_=default_priority) if priorities
            else literal(default_priority))
    capture = func.coalesce(Job.capture_id, "")
    ready = (
        select(Job.id.label("id"), Job.attempts.label("attempts"), prio.label("prio"),
               capture.label("capture"), Job.created_at.label("created_at"),
               func.row_number().over(partition_by=(capture, prio),
                                      order_by=(Job.created_at, Job.id)).label("turn"))
        .where(Job.state == JobState.QUEUED, or_(Job.not_before.is_(None), Job.not_before <= now))
        .where(Job.id.not_in(blocked))
        .subquery()
    )
    busy = (
        select(capture.label("capture"), prio.label("prio"), func.count().label("n"))
        .where(Job.state == JobState.RUNNING)
        .group_by(capture, prio)
        .subquery()
    )
    running = func.coalesce(busy.c.n, 0)
    q = (
        select(ready.c.id, ready.c.attempts)
        .outerjoin(busy, and_(busy.c.capture == ready.c.capture, busy.c.prio == ready.c.prio))
        .order_by(ready.c.prio, ready.c.turn + running, ready.c.created_at, ready.c.id)
        .limit(limit)
    )
    with db.session() as s:
        return [(i, a) for i, a in s.execute(q)]


def fail_queued(db: Database, job_id: str, error: str, *, error_kind: ErrorKind,
                message: str) -> bool:
    """Fail a queued job before any attempt (the runner's admission: it can never fit).
    Compare-and-set on ``queued``; never retried."""
    with db.session() as s:
        res = s.execute(
            update(Job).where(Job.id == job_id, Job.state == JobState.QUEUED)
            .values(state=JobState.FAILED, error=error[:20000], error_kind=error_kind,
                    message=message[:2000], finished_at=utcnow(), **_bump())
        )
        return res.rowcount == 1  # type: ignore[attr-defined]


def note_queued(db: Database, job_id: str, message: str) -> bool:
    """Set the message of a job that is still queued (what it waits for)."""
    with db.session() as s:
        res = s.execute(update(Job).where(Job.id == job_id, Job.state == JobState.QUEUED)
                        .values(message=message[:2000], **_bump()))
        return res.rowcount == 1  # type: ignore[attr-defined]


def running_workers(db: Database) -> dict[str, str]:
    """``{job id: worker}`` of the running jobs (whoever's runner started them)."""
    with db.session() as s:
        rows = s.execute(select(Job.id, Job.worker).where(Job.state == JobState.RUNNING)).all()
    return {i: w for i, w in rows if w}


def fail_orphans(db: Database) -> list[str]:
    """Queued jobs with a failed or cancelled parent end too, saying which parent."""
    parent = aliased(Job)
    q = (
        select(Job.id, parent.id, parent.state)
        .join(JobParent, JobParent.job_id == Job.id)
        .join(parent, parent.id == JobParent.parent_id)
        .where(Job.state == JobState.QUEUED, parent.state.in_((JobState.FAILED, JobState.CANCELLED)))
    )
    ended = []
    with db.session() as s:
        for jid, pid, pstate in s.execute(q).all():
            cancelled = pstate == JobState.CANCELLED
            res = s.execute(
                update(Job)
                .where(Job.id == jid, Job.state == JobState.QUEUED)
                .values(
                    state=JobState.CANCELLED if cancelled else JobState.FAILED,
                    error=f"parent job {pid} {pstate}",
                    error_kind=ErrorKind.CANCELLED_PARENT if cancelled else ErrorKind.PARENT,
                    message=f"parent {pstate}",
                    finished_at=utcnow(),
                    **_bump(),
                )
            )
            if res.rowcount == 1:  # type: ignore[attr-defined]
                ended.append(jid)
    return ended


def requeue_lost(
    db: Database,
    *,
    job_id: str | None = None,
    attempt: int | None = None,
    lease_timeout_s: float | None = None,
    dead_workers: Iterable[str] | None = None,
    backoff_s: float = 0.0,
    reason: str = "worker lost",
) -> list[str]:
    """Requeue running jobs presumed lost (stale lease, dead worker, or one given attempt).

    Each is a compare-and-set on its attempt, so a job that finished meanwhile is left alone.
    Jobs out of attempts fail with ``reason``; jobs whose cancellation was requested end
    ``cancelled`` (a cancelled job is never requeued).
    """
    now = utcnow()
    cond: list[Any] = [Job.state == JobState.RUNNING]
    if job_id is not None:
        cond.append(Job.id == job_id)
    if attempt is not None:
        cond.append(Job.attempts == attempt)
    alts: list[Any] = []
    if lease_timeout_s is not None:
        alts.append(Job.heartbeat_at < now - dt.timedelta(seconds=lease_timeout_s))
    if dead_workers is not None:
        alts.append(Job.worker.in_(list(dead_workers)))
    if alts:
        cond.append(or_(*alts))
    elif job_id is None:
        return []
    with db.session() as s:
        rows = s.execute(select(Job.id, Job.attempts).where(*cond)).all()
    moved = []
    for jid, att in rows:
        def values(job: Job, att: int = att) -> dict[str, Any]:
            out: dict[str, Any] = {"error": f"attempt {att}: {reason} ({job.worker})",
                                   "error_kind": ErrorKind.LOST, "heartbeat_at": None,
                                   "worker": None}
            if job.cancel_requested:
                out.update(state=JobState.CANCELLED, message=f"cancelled ({reason})", finished_at=now)
            elif att < job.max_attempts:
                out.update(state=JobState.QUEUED, message=f"{reason}; requeued",
                           not_before=now + dt.timedelta(seconds=backoff_s * att))
            else:
                out.update(state=JobState.FAILED, message=f"{reason}; out of attempts",
                           finished_at=now)
            return out

        if _end_attempt(db, jid, att, values) is not None:
            moved.append(jid)
    return moved


def changed_since(db: Database, since: dt.datetime, limit: int = 500) -> list[Job]:
    with db.session() as s:
        q = select(Job).where(Job.updated_at >= since).order_by(Job.updated_at).limit(limit)
        return list(s.scalars(q))


def counts_by_state(db: Database) -> dict[JobState, int]:
    with db.session() as s:
        rows = s.execute(select(Job.state, func.count()).group_by(Job.state)).all()
    out = dict.fromkeys(JOB_STATES, 0)
    out.update({JobState(st): int(n) for st, n in rows})
    return out
