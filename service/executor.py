"""The seam between the runner and Dask: a LocalCluster or a remote scheduler."""

from __future__ import annotations

import logging
import uuid
from collections.abc import Callable
from typing import Any

import dask
from distributed import Client, Future, LocalCluster

log = logging.getLogger("matacq.executor")
LOCAL_WORKER_TTL = "1 hour"


class DaskExecutor:
    """Submits job attempts to Dask distributed.

    ``allowed-failures`` is 0 so that a task whose worker died comes back at
    once as ``KilledWorker`` and the runner requeues the job itself, through the
    database, instead of Dask silently running it again.

    The LocalCluster's scheduler waits ``LOCAL_WORKER_TTL`` (Dask: 5 minutes) for a
    silent worker before it drops it: a worker whose job holds the GIL cannot send
    heartbeats, and on one machine a worker that really died is seen at once anyway
    (its connection closes). An external scheduler keeps its own ``worker-ttl``.
    """

    def __init__(
        self,
        scheduler: str = "",
        *,
        n_workers: int = 2,
        threads_per_worker: int = 1,
        local_directory: str | None = None,
    ) -> None:
        self.cluster: LocalCluster | None = None
        dask.config.set({"distributed.scheduler.allowed-failures": 0})
        if scheduler:
            self.client = Client(scheduler, timeout="20s", set_as_default=False)
            self.address = scheduler
        else:
            dask.config.set({"distributed.scheduler.worker-ttl": LOCAL_WORKER_TTL})
            self.cluster = LocalCluster(
                n_workers=n_workers,
                threads_per_worker=threads_per_worker,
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

    def submit(self, fn: Callable[..., Any], *args: Any, key_prefix: str) -> Future:
        return self.client.submit(fn, *args, key=f"{key_prefix}-{uuid.uuid4().hex[:8]}", pure=False)

    def workers(self) -> set[str]:
        info = self.client.scheduler_info(n_workers=-1)
        return set(info.get("workers", {}))

    def running_on(self) -> dict[str, str]:
        """``{task key: worker address}`` of every task the scheduler has on a live worker.

        Asked of the scheduler, never of the workers: a worker whose job holds the GIL
        cannot answer, but the scheduler still lists the task on it until the worker's
        process is gone (its connection closes) or misses heartbeats for
        ``distributed.scheduler.worker-ttl``."""
        processing = self.client.processing()
        return {str(key): str(w) for w, keys in processing.items() for key in keys}

    def health(self) -> dict[str, Any]:
        try:
            workers = self.workers()
        except Exception as exc:
            return {"status": "error", "detail": f"scheduler unreachable: {exc}", "kind": self.kind}
        status = "ok" if workers else "error"
        detail = f"{len(workers)} worker(s) at {self.address}"
        return {"status": status, "detail": detail, "kind": self.kind, "workers": len(workers)}

    def close(self) -> None:
        try:
            self.client.close(timeout=10)
        finally:
            if self.cluster is not None:
                self.cluster.close(timeout=10)
