"""The task Dask runs: claim a job's row, run its function, publish or record failure."""

from __future__ import annotations

import os
import socket
import traceback
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from storage import jobs as jobrepo
from storage.db import Database
from storage.models import ErrorKind

if TYPE_CHECKING:
    from service.jobs.context import JobContext


def worker_identity() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


#: variables read by OpenMP/BLAS runtimes when they load (libraries a job loads later)
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
              "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


#: the threads of the last :func:`pin_threads` in this process
_pinned: int | None = None


def pin_threads(n: int) -> None:
    """Pin BLAS and OpenMP of this worker process to ``n`` threads.

    A worker given ``n`` threads must not let OpenBLAS or OpenMP start one thread per core:
    on a loaded machine a 2-thread ``eigh`` ran 16× slower than a 1-thread one
    (``bench/blas.py``). The libraries already loaded are limited through threadpoolctl;
    the environment variables cover those a job loads later (Open3D's OpenMP, scipy's own
    OpenBLAS). Process-wide and idempotent: every job attempt and every chunk task a worker
    runs (``service.jobs.dask_map``) pins the same number, so concurrent jobs cannot race on
    it. A repeat of the same number returns at once (threadpoolctl takes ~5–8 ms to walk
    the loaded libraries; a library loaded since reads the environment set here)."""
    global _pinned
    if _pinned == n:
        return
    from threadpoolctl import threadpool_limits

    for var in THREAD_ENV:
        os.environ[var] = str(n)
    threadpool_limits(limits=n)
    _pinned = n


def error_summary(exc: BaseException, limit: int = 8) -> str:
    """``Type: message`` and the innermost frames of the traceback."""
    tb = traceback.extract_tb(exc.__traceback__)[-limit:]
    frames = "".join(traceback.format_list(tb))
    return f"{type(exc).__name__}: {exc}\nTraceback (innermost last):\n{frames}".rstrip()


def execute_job(job_id: str, expected_attempts: int, cfg_dict: Mapping[str, Any]
                ) -> dict[str, str]:
    """Run one attempt of a job. Safe to run twice: only one attempt can claim the row."""
    from service.jobs import JobContext, get_kind, load_kinds
    from service.jobs.context import WorkerConfig, worker_threads

    cfg = WorkerConfig.from_dict(cfg_dict)
    load_kinds(cfg.job_modules)
    threads = worker_threads()
    pin_threads(threads)
    db = Database(cfg.database_url)
    me = worker_identity()
    attempt = jobrepo.claim(db, job_id, expected_attempts, me)
    if attempt is None:
        return {"status": "not-claimed"}
    with db.session() as s:
        job = jobrepo.get_job(s, job_id)
    ctx = JobContext(job, attempt, cfg, db, me, threads)
    fn = get_kind(job.kind)
    if fn is None:
        jobrepo.finish_failed(db, job_id, attempt, f"unknown job kind {job.kind!r}",
                              error_kind=ErrorKind.INPUT, retryable=False, backoff_s=0)
        return {"status": "failed"}
    ctx.start()
    try:
        result = fn(ctx)
        ctx.check()
    except Exception as exc:
        ctx.stop()
        return _record_failure(db, ctx, exc, cfg.retry_backoff_s)
    ctx.stop()
    # a kind outside the registry's typing (a plugin) may still return a bare value
    out = dict(result) if isinstance(result, Mapping) else {"value": result}
    ok = jobrepo.finish_succeeded(db, job_id, attempt, out, ctx.artifacts)
    return {"status": "succeeded" if ok else "lease-lost"}


def _record_failure(db: Database, ctx: JobContext, exc: Exception, backoff_s: float
                    ) -> dict[str, str]:
    """End attempt ``ctx.attempt`` as :func:`~service.jobs.errors.classify` says: cancelled,
    failed at once (bad input, a bug) or requeued (transient, a lost worker anywhere)."""
    from service.jobs.errors import classify

    job_id, attempt = ctx.job_id, ctx.attempt
    kind = classify(exc)
    if kind == "cancelled":
        if ctx.lease_lost:
            return {"status": "lease-lost"}
        jobrepo.finish_cancelled(db, job_id, attempt)
        return {"status": "cancelled", "reason": str(exc)}
    if kind == "input":
        jobrepo.finish_failed(db, job_id, attempt, f"bad input: {exc}", error_kind=ErrorKind.INPUT,
                              retryable=False, backoff_s=0)
        return {"status": "failed"}
    retryable = kind == "retryable"
    state = jobrepo.finish_failed(db, job_id, attempt, error_summary(exc), error_kind=ErrorKind(kind),
                                  retryable=retryable,
                                  backoff_s=backoff_s if retryable else 0)
    return {"status": state or "lease-lost"}
