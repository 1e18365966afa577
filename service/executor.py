"""The seam between the runner and Dask: a LocalCluster or a remote scheduler."""

from __future__ import annotations

import logging
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import dask
from distributed import Client, Future, LocalCluster
from distributed.core import Status

log = logging.getLogger("matacq.executor")
LOCAL_WORKER_TTL = "1 hour"
#: Nanny states after which it will never start its worker again.
_NANNY_GONE = frozenset({Status.closing, Status.closed, Status.closing_gracefully, Status.failed})


@dataclass(frozen=True)
class WorkerSlot:
    """What one Dask worker offers: its threads and its memory limit (None = no limit)."""

    address: str
    nthreads: int
    memory_limit: int | None


def gib(n: float) -> str:
    return f"{n / (1 << 30):.1f} GiB"


class DaskExecutor:
    """Submits job attempts to Dask distributed.

    ``allowed-failures`` is 0 so that a task whose worker died comes back at
    once as ``KilledWorker`` and the runner requeues the job itself, through the
    database, instead of Dask silently running it again.

    The LocalCluster's scheduler waits ``LOCAL_WORKER_TTL`` (Dask: 5 minutes) for a
    silent worker before it drops it: a worker whose job holds the GIL cannot send
    heartbeats, and on one machine a worker that really died is seen at once anyway
    (its connection closes). An external scheduler keeps its own ``worker-ttl``.

    A LocalCluster's worker that dies is restarted by its nanny; a nanny that gave up
    (its restart failed, or took longer than ``distributed.deploy.lost-worker-timeout``,
    15 s, after which the LocalCluster closes it and never starts another) is replaced by
    :meth:`replace_lost_workers`, which the runner calls every sweep. ``expected_workers``
    is what :meth:`health` compares the scheduler's workers with.
    """

    def __init__(
        self,
        scheduler: str = "",
        *,
        n_workers: int = 2,
        threads_per_worker: int = 1,
        memory_limit: str | int = "auto",
        local_directory: str | None = None,
        expected_workers: int = 0,
    ) -> None:
        self.cluster: LocalCluster | None = None
        #: workers /healthz expects: the LocalCluster's, else ``expected_workers`` (≥ 1)
        self.expected_workers = n_workers if not scheduler else max(1, expected_workers)
        dask.config.set({"distributed.scheduler.allowed-failures": 0})
        if scheduler:
            self.client = Client(scheduler, timeout="20s", set_as_default=False)
            self.address = scheduler
        else:
            dask.config.set({"distributed.scheduler.worker-ttl": LOCAL_WORKER_TTL})
            self.cluster = LocalCluster(
                n_workers=n_workers,
                threads_per_worker=threads_per_worker,
                memory_limit=memory_limit,
                processes=True,
                dashboard_address=":0",  # never a fixed port: several services may share a host
                local_directory=local_directory,
                silence_logs=logging.WARNING,
            )
            self.client = Client(self.cluster, set_as_default=False)
            self.address = self.cluster.scheduler_address

    @property
    def kind(self) -> str:
        return "local" if self.cluster is not None else "remote"

    def submit(self, fn: Callable[..., Any], *args: Any, key_prefix: str,
               worker: str | None = None) -> Future[Any]:
        """Submit a task; with ``worker``, only that worker may run it (the runner admitted
        the job against that worker's memory and threads)."""
        key = f"{key_prefix}-{uuid.uuid4().hex[:8]}"
        if worker is None:
            return self.client.submit(fn, *args, key=key, pure=False)
        return self.client.submit(fn, *args, key=key, pure=False, workers=[worker],
                                  allow_other_workers=False)

    def workers(self) -> set[str]:
        info = self.client.scheduler_info(n_workers=-1)
        return set(info.get("workers", {}))

    def capacity(self) -> dict[str, WorkerSlot]:
        """Each live worker's threads and memory limit, as the scheduler knows them."""
        info = self.client.scheduler_info(n_workers=-1).get("workers", {})
        return {str(a): WorkerSlot(str(a), int(w.get("nthreads") or 1),
                                   int(w["memory_limit"]) if w.get("memory_limit") else None)
                for a, w in info.items()}

    def replace_lost_workers(self) -> list[str]:
        """Start a new LocalCluster worker for each one that is gone for good; returns their
        names. Does not wait for them to start (the runner's sweep must not block)."""
        cluster = self.cluster
        if cluster is None or cluster.status != Status.running:
            return []
        gone = [name for name, w in list(cluster.workers.items()) if w.status in _NANNY_GONE]
        for name in gone:
            del cluster.workers[name]
        missing = [str(n) for n in cluster.worker_spec if n not in cluster.workers]
        loop = cluster.loop
        if missing and loop is not None:
            log.warning("replacing lost LocalCluster worker(s) %s", missing)
            loop.add_callback(cluster._correct_state)
        return missing

    def running_on(self) -> dict[str, str]:
        """``{task key: worker address}`` of every task the scheduler has on a live worker.

        Asked of the scheduler, never of the workers: a worker whose job holds the GIL
        cannot answer, but the scheduler still lists the task on it until the worker's
        process is gone (its connection closes) or misses heartbeats for
        ``distributed.scheduler.worker-ttl``."""
        processing = self.client.processing()
        return {str(key): str(w) for w, keys in processing.items() for key in keys}

    def health(self) -> dict[str, Any]:
        """``ok`` when the scheduler has every worker expected; ``error`` (degraded) with
        fewer, naming how many it has and what each offers."""
        try:
            slots = self.capacity()
        except Exception as exc:
            return {"status": "error", "detail": f"scheduler unreachable: {exc}", "kind": self.kind,
                    "workers": 0, "expected": self.expected_workers}
        n, expected = len(slots), self.expected_workers
        offers = sorted({(s.nthreads, s.memory_limit) for s in slots.values()},
                        key=lambda o: (o[0], o[1] or 0))
        each = ", ".join(f"{t} thread(s) and {gib(m) if m else 'no memory limit'}"
                         for t, m in offers)
        detail = f"{n} worker(s) of {expected} expected at {self.address}"
        if each:
            detail += f" ({each})"
        if n < expected:
            detail = "degraded: " + detail
            if self.cluster is not None:
                detail += "; replacing the missing worker(s)"
        status = "ok" if n >= expected and n > 0 else "error"
        return {"status": status, "detail": detail, "kind": self.kind, "workers": n,
                "expected": expected}

    def close(self) -> None:
        try:
            self.client.close(timeout=10)
        finally:
            if self.cluster is not None:
                self.cluster.close(timeout=10)
