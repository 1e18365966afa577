"""Job kinds, their execution context, and the errors a job function may raise.

A job function takes a :class:`JobContext` and returns a JSON-able dict (its
result). It reports progress with ``ctx.progress(fraction, message)``, which
also raises :class:`JobCancelled` when the job was cancelled or its lease lost,
so calling it between iterations is the cancellation check. Outputs go through
``ctx.put_artifact``; they are published with the result in one transaction,
only if the attempt still holds its lease.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

JobFunction = Callable[["JobContext"], dict[str, Any]]

_REGISTRY: dict[str, JobFunction] = {}
BUILTIN_MODULES = ("service.jobs.builtin", "service.jobs.pipeline", "service.jobs.fits")


class JobError(Exception):
    """Base class of errors raised by job functions."""


class JobInputError(JobError):
    """Bad input: the job fails at once with this message, no retry."""


class RetryableError(JobError):
    """A transient problem: the job runs again (with backoff) while attempts remain."""


class JobCancelled(JobError):
    """Raised inside a job when it was cancelled (or its lease was lost)."""


def job_kind(name: str) -> Callable[[JobFunction], JobFunction]:
    """Register a job function under ``name``."""

    def deco(fn: JobFunction) -> JobFunction:
        existing = _REGISTRY.get(name)
        if existing is not None and existing is not fn and existing.__qualname__ != fn.__qualname__:
            raise ValueError(f"job kind {name!r} registered twice")
        _REGISTRY[name] = fn
        return fn

    return deco


def load_kinds(extra_modules: list[str] | tuple[str, ...] = ()) -> dict[str, JobFunction]:
    for mod in (*BUILTIN_MODULES, *extra_modules):
        importlib.import_module(mod)
    return dict(_REGISTRY)


def get_kind(name: str) -> JobFunction | None:
    return _REGISTRY.get(name)


from service.jobs.context import JobContext  # noqa: E402

__all__ = [
    "JobCancelled",
    "JobContext",
    "JobError",
    "JobInputError",
    "RetryableError",
    "get_kind",
    "job_kind",
    "load_kinds",
]
