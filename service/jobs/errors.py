"""The errors a job function may raise, and what the worker does with each.

Their own module so that the job context, the file helpers and the job kinds can import
them without importing the package that registers the kinds (``service.jobs`` re-exports
them). :func:`classify` is the one place that decides what an exception out of a job
means; the worker (``execute_job``) and the runner both go through it.
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import cache
from typing import Literal

#: What ended an attempt (the failure's stored ``storage.models.ErrorKind`` follows from it):
#: ``cancelled`` (asked to stop, or its lease was lost), ``input``
#: (bad input: fails at once), ``retryable`` (transient or infrastructure: runs again while
#: attempts remain), ``error`` (a bug: fails at once, a retry would not fix it).
Outcome = Literal["cancelled", "input", "retryable", "error"]


class JobError(Exception):
    """Base class of errors raised by job functions."""


class JobInputError(JobError):
    """Bad input: the job fails at once with this message, no retry."""


class RetryableError(JobError):
    """A transient problem: the job runs again (with backoff) while attempts remain."""


class JobCancelled(JobError):
    """Raised inside a job when it was cancelled (or its lease was lost)."""


@cache
def worker_lost_types() -> tuple[type[BaseException], ...]:
    """Dask's exceptions for a lost worker or connection: ``KilledWorker`` (a task's worker
    died; with ``allowed-failures = 0`` at once), ``CommClosedError`` (a connection to the
    scheduler or a worker closed), ``FutureCancelledError`` (the scheduler dropped the
    task: a worker or cluster restart)."""
    try:
        from distributed.client import FutureCancelledError
        from distributed.comm.core import CommClosedError
        from distributed.scheduler import KilledWorker
    except ImportError:  # a process without distributed (the API's): nothing is Dask's
        return ()
    return (KilledWorker, CommClosedError, FutureCancelledError)


def _chain(exc: BaseException) -> Iterator[BaseException]:
    """``exc``, what caused it (``raise … from``, or the exception being handled when it was
    raised) and the members of exception groups, each once."""
    seen: set[int] = set()
    todo = [exc]
    while todo:
        e = todo.pop()
        if id(e) in seen:
            continue
        seen.add(id(e))
        yield e
        if isinstance(e, BaseExceptionGroup):
            todo.extend(e.exceptions)
        if e.__cause__ is not None:
            todo.append(e.__cause__)
        elif e.__context__ is not None and not e.__suppress_context__:
            todo.append(e.__context__)


def is_worker_lost(exc: BaseException) -> bool:
    """True when ``exc`` is, or was caused by, a lost Dask worker or connection (anywhere:
    the job's own task, or an inner task the job submitted through its client)."""
    lost = worker_lost_types()
    return bool(lost) and any(isinstance(e, lost) for e in _chain(exc))


def classify(exc: BaseException) -> Outcome:
    """What an exception out of a job function means (see :data:`Outcome`).

    The job's own errors decide first (``JobCancelled``, ``JobInputError``,
    ``RetryableError``); otherwise infrastructure is retryable wherever it surfaced — a
    lost worker or connection (:func:`is_worker_lost`), ``ConnectionError``,
    ``TimeoutError`` — even when wrapped in another exception; anything else is a bug."""
    if isinstance(exc, JobCancelled):
        return "cancelled"
    if isinstance(exc, JobInputError):
        return "input"
    for e in _chain(exc):
        if isinstance(e, (RetryableError, ConnectionError, TimeoutError)):
            return "retryable"
    if is_worker_lost(exc):
        return "retryable"
    return "error"


__all__ = ["Outcome", "JobCancelled", "JobError", "JobInputError", "RetryableError",
           "classify", "is_worker_lost", "worker_lost_types"]
