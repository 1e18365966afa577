"""The job runner: moves runnable jobs from the database to Dask and watches leases.

Liveness comes from Dask, not from the job: every sweep the runner asks the scheduler
which of the tasks it submitted are running on which worker, and renews the lease of
each attempt that runs on the worker it claimed with. A job that holds the GIL for
minutes, or a worker starved of CPU, keeps its lease; a worker that dies drops its
tasks from the scheduler at once (and its futures come back as ``KilledWorker``). The
attempt's own heartbeat thread is a fallback, and the lease timeout covers what nobody
renews: jobs of a runner (service process) that died.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

from distributed import Future

from service.executor import DaskExecutor
from service.jobs.context import WorkerConfig
from service.jobs.errors import is_worker_lost
from service.jobs.worker import execute_job
from service.settings import Settings
from storage import jobs as jobrepo
from storage.db import Database

log = logging.getLogger("matacq.runner")


@dataclass
class _InFlight:
    expected_attempts: int
    future: Future
    submitted: float


class JobRunner:
    """One per service process. Safe to run beside another: every transition is a CAS."""

    def __init__(self, settings: Settings, db: Database, executor: DaskExecutor) -> None:
        self.settings = settings
        self.db = db
        self.executor = executor
        self.cfg = WorkerConfig(
            database_url=settings.db_url,
            data_dir=str(settings.data_dir.resolve()),
            heartbeat_s=settings.job_heartbeat_s,
            progress_interval_s=settings.progress_interval_s,
            retry_backoff_s=settings.job_retry_backoff_s,
            job_modules=tuple(settings.extra_job_modules),
            colmap_threads=settings.colmap_threads,
            ssf_backend=settings.ssf_backend,
            ssf_threads=settings.ssf_threads,
            fit_warn_rel_rms=settings.fit_warn_rel_rms,
        ).to_dict()
        self._inflight: dict[str, _InFlight] = {}
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_sweep = 0.0
        self.errors = 0

    def start(self) -> None:
        self.recover()
        self._thread = threading.Thread(target=self._loop, name="matacq-runner", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=30)

    def wake(self) -> None:
        """Look for work now (called after a job was created or retried)."""
        self._wake.set()

    def recover(self) -> list[str]:
        """Requeue running jobs whose worker is gone (start-up, and periodically)."""
        try:
            alive = self.executor.workers()
        except Exception as exc:
            log.warning("cannot list workers: %s", exc)
            return []
        with self.db.session() as s:
            from sqlalchemy import select

            from storage.models import Job

            workers = set(s.scalars(select(Job.worker).where(Job.state == "running")))
        dead = {w for w in workers if w and "://" in w and w not in alive}
        if not dead:
            return []
        moved = jobrepo.requeue_lost(self.db, dead_workers=dead, reason="worker gone",
                                     backoff_s=0.0)
        if moved:
            log.info("requeued %d job(s) of dead workers %s", len(moved), sorted(dead))
        return moved

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:
                self.errors += 1
                log.exception("runner tick failed")
            self._wake.wait(self.settings.runner_poll_s)
            self._wake.clear()

    def tick(self) -> None:
        self._collect()
        jobrepo.fail_orphans(self.db)
        for job_id, attempts in jobrepo.runnable(self.db, limit=500):
            if job_id in self._inflight:
                continue
            fut = self.executor.submit(execute_job, job_id, attempts, self.cfg,
                                       key_prefix=f"job-{job_id}-a{attempts}")
            self._inflight[job_id] = _InFlight(attempts, fut, time.monotonic())
        now = time.monotonic()
        if now - self._last_sweep >= max(1.0, self.settings.job_heartbeat_s):
            self._last_sweep = now
            self.renew()
            jobrepo.requeue_lost(self.db, lease_timeout_s=self.settings.job_lease_timeout_s,
                                 backoff_s=self.settings.job_retry_backoff_s,
                                 reason="lease expired")
            self.recover()

    def renew(self) -> list[str]:
        """Renew the leases of the attempts Dask says are running on a live worker."""
        if not self._inflight:
            return []
        try:
            running = self.executor.running_on()
        except Exception as exc:  # scheduler unreachable: leases fall back to heartbeats
            log.warning("cannot ask the scheduler what runs: %s", exc)
            return []
        held = [(job_id, inf.expected_attempts + 1, running[inf.future.key])
                for job_id, inf in self._inflight.items() if inf.future.key in running]
        return jobrepo.renew_leases(self.db, held) if held else []

    def _collect(self) -> None:
        for job_id, inf in list(self._inflight.items()):
            fut = inf.future
            if not fut.done():
                continue
            del self._inflight[job_id]
            if fut.status == "finished":
                continue
            # The task itself broke (worker died, task cancelled): the attempt it may have
            # claimed is expected+1. Requeue it if it is still running under that attempt.
            exc: Any
            try:
                exc = fut.exception(timeout=1)
            except Exception as e:
                exc = e
            if exc is None:
                reason = "task lost"
            elif is_worker_lost(exc):
                reason = f"worker died: {type(exc).__name__}"
            else:  # execute_job itself broke (its database, its import): the attempt is lost
                reason = f"attempt broke: {type(exc).__name__}: {exc}"[:500]
            jobrepo.requeue_lost(self.db, job_id=job_id, attempt=inf.expected_attempts + 1,
                                 backoff_s=self.settings.job_retry_backoff_s, reason=reason)

    @property
    def inflight(self) -> int:
        return len(self._inflight)
