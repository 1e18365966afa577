"""The job runner: moves runnable jobs from the database to Dask and watches leases.

Liveness comes from Dask, not from the job: every sweep the runner asks the scheduler
which of the tasks it submitted are running on which worker, and renews the lease of
each attempt that runs on the worker it claimed with. A job that holds the GIL for
minutes, or a worker starved of CPU, keeps its lease; a worker that dies drops its
tasks from the scheduler at once (and its futures come back as ``KilledWorker``). The
attempt's own heartbeat thread is a fallback, and the lease timeout covers what nobody
renews: jobs of a runner (service process) that died.

Admission: the runner submits a job only to a worker where it fits. Each job's
:class:`~service.jobs.resources.Resources` (threads, estimated memory) is computed from
metadata before submission; :class:`Admission` adds up what the jobs on each worker hold
(those this runner submitted, and running jobs of any other runner) against the worker's
threads and ``MATACQ_ADMISSION_MEMORY_FRACTION`` of its memory limit, both read from the
scheduler. Runnable jobs are taken in claim order (priority, fair turns between captures,
age) and the first that does not fit stops the pass, so a big job waits for room instead of
being overtaken forever. A job whose estimate exceeds every worker fails at once.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Protocol

from service.executor import DaskExecutor, WorkerSlot
from service.jobs import load_kinds
from service.jobs import resources as jobres
from service.jobs.context import WorkerConfig
from service.jobs.errors import is_worker_lost
from service.jobs.resources import Resources, gib
from service.jobs.worker import execute_job
from service.settings import Settings
from storage import jobs as jobrepo
from storage.db import Database
from storage.models import ErrorKind

log = logging.getLogger("matacq.runner")


class TaskFuture(Protocol):
    """What the runner uses of a ``distributed.Future`` (whose methods are untyped)."""

    @property
    def key(self) -> object: ...  # a str for the tasks the runner submits (key_prefix)
    @property
    def status(self) -> str | None: ...

    def done(self) -> bool: ...
    def cancel(self) -> None: ...
    def exception(self, timeout: float | None = None) -> BaseException | None: ...


@dataclass
class _InFlight:
    expected_attempts: int
    future: TaskFuture
    submitted: float
    worker: str | None = None
    resources: Resources = jobres.DEFAULT


class Admission:
    """Threads and memory held on each worker, and where a job fits next.

    A worker admits jobs while their threads (each takes ``Resources.threads_on`` its
    ``nthreads``) and estimated memory stay within its threads and ``fraction`` of its
    memory limit (a worker without a limit is bounded by threads alone)."""

    def __init__(self, slots: dict[str, WorkerSlot], fraction: float) -> None:
        self.slots = slots
        self.fraction = fraction
        self.threads = dict.fromkeys(slots, 0)
        self.memory = dict.fromkeys(slots, 0)

    def budget(self, slot: WorkerSlot) -> float:
        return float("inf") if slot.memory_limit is None else self.fraction * slot.memory_limit

    def reserve(self, worker: str | None, res: Resources) -> None:
        if worker in self.slots:
            self.threads[worker] += res.threads_on(self.slots[worker].nthreads)
            self.memory[worker] += res.memory

    def place(self, res: Resources) -> str | None:
        """The worker with room for ``res`` and the least memory left over (best fit, so
        large holes stay for large jobs); None if none has room now."""
        fits = [(self.budget(s) - self.memory[a] - res.memory, a) for a, s in self.slots.items()
                if self.threads[a] + res.threads_on(s.nthreads) <= s.nthreads
                and self.memory[a] + res.memory <= self.budget(s)]
        return min(fits)[1] if fits else None

    def never_fits(self, res: Resources) -> str | None:
        """Why ``res`` fits no worker even when it is idle, or None."""
        if not self.slots or any(res.memory <= self.budget(s) for s in self.slots.values()):
            return None
        big = max(self.slots.values(), key=self.budget)
        assert big.memory_limit is not None
        return (f"needs an estimated {gib(res.memory)} of memory ({res.basis}); the largest "
                f"worker, {big.address}, admits {gib(self.budget(big))} "
                f"({self.fraction:.0%} of its {gib(big.memory_limit)} memory limit, "
                "MATACQ_ADMISSION_MEMORY_FRACTION)")

    def free(self) -> str:
        return ", ".join(f"{a}: {gib(max(self.budget(s) - self.memory[a], 0))} and "
                         f"{s.nthreads - self.threads[a]} thread(s) free"
                         for a, s in sorted(self.slots.items()))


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
        load_kinds(settings.extra_job_modules)  # their resource declarations
        self.limits = jobres.Limits(colmap_threads=settings.colmap_threads,
                                    ssf_threads=settings.ssf_threads)
        self._estimates: dict[str, Resources] = {}
        self._captures: dict[str, jobres.CaptureFacts] = {}
        self._waiting: dict[str, str] = {}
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

    @property
    def alive(self) -> bool:
        """Whether the runner's thread is running (started and not ended)."""
        return self._thread is not None and self._thread.is_alive()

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
        workers = set(jobrepo.running_workers(self.db).values())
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
        self.admit()
        now = time.monotonic()
        if now - self._last_sweep >= max(1.0, self.settings.job_heartbeat_s):
            self._last_sweep = now
            self.renew()
            jobrepo.requeue_lost(self.db, lease_timeout_s=self.settings.job_lease_timeout_s,
                                 backoff_s=self.settings.job_retry_backoff_s,
                                 reason="lease expired")
            self.recover()
            self.executor.replace_lost_workers()

    def admit(self) -> list[str]:
        """Submit the runnable jobs that fit, in claim order; returns the ids submitted."""
        ready = [(j, a) for j, a in jobrepo.runnable(
            self.db, limit=500, priorities=jobres.priorities(), default_priority=jobres.PIPELINE)
            if j not in self._inflight]
        if not ready:
            return []
        try:
            slots = self.executor.capacity()
        except Exception as exc:
            log.warning("cannot ask the scheduler for its workers: %s", exc)
            return []
        self._drop_lost_submissions(slots)
        if not slots:  # no worker now (one is starting): nothing to place on, nothing to fail
            return []
        adm = Admission(slots, self.settings.admission_memory_fraction)
        others = {j: w for j, w in jobrepo.running_workers(self.db).items()
                  if j not in self._inflight and w in slots}  # other runners' (or earlier) jobs
        self._estimate([*others, *(j for j, _ in ready)])
        for inf in self._inflight.values():
            adm.reserve(inf.worker, inf.resources)
        for j, w in others.items():
            adm.reserve(w, self._estimates.get(j, jobres.DEFAULT))
        submitted = []
        for job_id, attempts in ready:
            res = self._estimates.get(job_id)
            if res is None:  # deleted meanwhile
                continue
            why = adm.never_fits(res)
            if why is not None:
                if jobrepo.fail_queued(self.db, job_id, f"too big for every worker: {why}",
                                       error_kind=ErrorKind.RESOURCES, message="too big for every worker"):
                    log.warning("job %s is too big for every worker: %s", job_id, why)
                continue
            worker = adm.place(res)
            if worker is None:  # strict order: nothing behind it overtakes it
                self._note_waiting(job_id, res, adm)
                break
            adm.reserve(worker, res)
            fut = self.executor.submit(execute_job, job_id, attempts,
                                       {**self.cfg, "fit_memory_bytes": self._fit_memory(adm)},
                                       key_prefix=f"job-{job_id}-a{attempts}", worker=worker)
            self._inflight[job_id] = _InFlight(attempts, fut, time.monotonic(), worker, res)
            self._waiting.pop(job_id, None)
            submitted.append(job_id)
        keep = {*self._inflight, *others, *(j for j, _ in ready)}
        self._estimates = {j: r for j, r in self._estimates.items() if j in keep}
        self._waiting = {j: m for j, m in self._waiting.items() if j in keep}
        return submitted

    def _fit_memory(self, adm: Admission) -> int:
        """The memory a fit may use (0: no limit), as ``service/fit_budget.py`` reckons it:
        ``MATACQ_FIT_MAX_MEMORY_BYTES``, else what admission allows on the largest worker."""
        if self.settings.fit_max_memory_bytes:
            return int(self.settings.fit_max_memory_bytes)
        budget = max((adm.budget(s) for s in adm.slots.values()), default=float("inf"))
        return 0 if budget == float("inf") else int(budget)

    def _estimate(self, job_ids: list[str]) -> None:
        todo = [j for j in dict.fromkeys(job_ids) if j not in self._estimates]
        if not todo:
            return
        for jid, facts in jobres.facts_of(self.db, todo, self._captures).items():
            try:
                self._estimates[jid] = jobres.estimate(facts, self.limits)
            except Exception:  # an estimator's bug must not stop the queue
                log.exception("cannot estimate job %s (%s)", jid, facts.kind)
                self._estimates[jid] = jobres.DEFAULT

    def _note_waiting(self, job_id: str, res: Resources, adm: Admission) -> None:
        """Say on the queued job what it waits for (written once per change)."""
        msg = (f"queued: waiting for a worker with {gib(res.memory)} and "
               f"{res.threads or 'all its'} thread(s) free")
        if self._waiting.get(job_id) != msg:
            self._waiting[job_id] = msg
            jobrepo.note_queued(self.db, job_id, msg)
            log.info("job %s waits: needs %s (%s); %s", job_id, gib(res.memory), res.basis,
                     adm.free())

    def _drop_lost_submissions(self, slots: dict[str, WorkerSlot]) -> None:
        """Forget tasks pinned to a worker that is gone: Dask would hold them forever. An
        attempt that had claimed its job is requeued by :meth:`recover`; an unclaimed job is
        still queued and is placed again."""
        for job_id, inf in list(self._inflight.items()):
            if inf.worker is not None and inf.worker not in slots and not inf.future.done():
                inf.future.cancel()
                del self._inflight[job_id]

    def renew(self) -> list[str]:
        """Renew the leases of the attempts Dask says are running on a live worker."""
        if not self._inflight:
            return []
        try:
            running = self.executor.running_on()
        except Exception as exc:  # scheduler unreachable: leases fall back to heartbeats
            log.warning("cannot ask the scheduler what runs: %s", exc)
            return []
        held = [(job_id, inf.expected_attempts + 1, running[key])
                for job_id, inf in self._inflight.items()
                if isinstance(key := inf.future.key, str) and key in running]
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
