"""One classification of what ends a job attempt (service.jobs.errors.classify)."""

from __future__ import annotations

import pytest
from distributed.client import FutureCancelledError
from distributed.comm.core import CommClosedError
from distributed.scheduler import KilledWorker

from service.jobs.errors import JobCancelled, JobInputError, RetryableError, classify


def _raised(inner: BaseException, outer: type[Exception] | None = None,
            implicit: bool = False) -> BaseException:
    """``inner`` raised, optionally wrapped in ``outer`` (``raise … from`` or, with
    ``implicit``, raised while handling it)."""
    try:
        try:
            raise inner
        except BaseException as exc:
            if outer is None:
                raise
            if implicit:
                raise outer("while handling") # noqa: B904 - the implicit chain is the case
            raise outer("wrapped") from exc
    except BaseException as got:
        return got


@pytest.mark.parametrize("exc", [
    KilledWorker("task-1", "tcp://127.0.0.1:1", {}),
    CommClosedError("in <TCP (closed)>: Stream is closed"),
    FutureCancelledError("key", reason="scheduler-restart"),
    ConnectionResetError("reset"),
    TimeoutError("slow"),
    RetryableError("again"),
])
def test_infrastructure_is_retryable_wherever_it_surfaced(exc: BaseException) -> None:
    assert classify(_raised(exc)) == "retryable"
    assert classify(_raised(exc, RuntimeError)) == "retryable"  # raise … from
    assert classify(_raised(exc, ValueError, implicit=True)) == "retryable"
    assert classify(ExceptionGroup("inner tasks", [ValueError("x"), exc])) == "retryable"


def test_jobs_own_errors_and_bugs() -> None:
    assert classify(JobCancelled("cancelled")) == "cancelled"
    assert classify(JobInputError("image 3 has no exposure")) == "input"
    assert classify(_raised(KilledWorker("t", "w", {}), JobInputError)) == "input"
    assert classify(ValueError("boom")) == "error"
    assert classify(FileNotFoundError("x")) == "error"  # an OSError, but not a lost worker
    try:
        try:
            raise KilledWorker("t", "w", {})
        except KilledWorker:
            raise ValueError("replaced") from None  # the cause was suppressed on purpose
    except ValueError as exc:
        assert classify(exc) == "error"
