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
from collections.abc import Callable, Mapping

from service.jobs.context import JobContext
from service.jobs.errors import JobCancelled, JobError, JobInputError, RetryableError

#: a job kind: its context in, its result (a JSON object, stored on the job row) out
JobFunction = Callable[[JobContext], Mapping[str, object]]

_REGISTRY: dict[str, JobFunction] = {}
BUILTIN_MODULES = ("service.jobs.builtin", "service.jobs.pipeline", "service.jobs.fits",
                   "service.jobs.exports")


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
