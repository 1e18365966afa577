"""The service's long-lived parts, built once at start-up and shared by the routes."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NotRequired, TypedDict

from service.events import JobEvents
from service.executor import DaskExecutor
from service.gc import GarbageCollector
from service.gc import collect as collect_garbage
from service.jobs import load_kinds
from service.runner import JobRunner
from service.settings import Settings
from storage import jobs as jobrepo
from storage import migrate
from storage.blobs import BlobStore, FileBlobStore
from storage.db import Database
from storage.gc import GcReport
from storage.models import Job

log = logging.getLogger("matacq")


def render_job(job: Job, parents: list[str] | None = None,
               artifacts: list[Any] | None = None) -> dict[str, Any]:
    """``JobPublic.of`` as JSON (the events stream and the CLI send dicts)."""
    from service.schemas import JobPublic

    return JobPublic.of(job, parents or (), artifacts or ()).model_dump(mode="json")


def _gib(n: int) -> str:
    return f"{n / (1 << 30):.1f} GiB" if n >= 1 << 28 else f"{n / (1 << 20):.1f} MiB"


class Check(TypedDict):
    """One component's health."""

    status: Literal["ok", "degraded", "error"]
    detail: str
    free_bytes: NotRequired[int]


def disk_check(data_dir: Path, min_free: int) -> Check:
    """Free space of the data dir's file system: ``degraded`` below ``min_free`` bytes
    (writes will soon answer 507), ``error`` when it cannot be looked at."""
    try:
        st = os.statvfs(data_dir)
    except OSError as exc:
        return {"status": "error", "detail": f"cannot stat {data_dir}: {exc.strerror}"}
    free, total = st.f_bavail * st.f_frsize, st.f_blocks * st.f_frsize
    low = free < min_free
    detail = (f"{_gib(free)} free of {_gib(total)} at {data_dir}" +
              (f": below the {_gib(min_free)} of MATACQ_HEALTH_MIN_FREE_BYTES; free space "
               "(delete captures) before writes fail" if low else f" (degraded below {_gib(min_free)})"))
    return {"status": "degraded" if low else "ok", "detail": detail, "free_bytes": free}


@dataclass
class Services:
    settings: Settings
    db: Database
    blobs: BlobStore
    executor: DaskExecutor | None = None
    runner: JobRunner | None = None
    events: JobEvents | None = None
    gc: GarbageCollector | None = None

    @classmethod
    def open(cls, settings: Settings, *, executor: bool = True) -> Services:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        migrate.upgrade(settings.db_url)
        load_kinds(settings.extra_job_modules)
        db = Database(settings.db_url)
        blobs = FileBlobStore(settings.blob_dir)
        blobs.sweep_tmp()
        svc = cls(settings=settings, db=db, blobs=blobs, events=JobEvents(db, render_job))
        if executor:
            svc.executor = DaskExecutor(
                settings.dask_scheduler,
                n_workers=settings.dask_workers,
                threads_per_worker=settings.dask_threads_per_worker,
                memory_limit=settings.dask_memory_limit,
                expected_workers=settings.dask_expected_workers,
                local_directory=str((settings.data_dir / "dask").resolve()),
            )
            svc.runner = JobRunner(settings, db, svc.executor)
            svc.runner.start()
            svc.gc = GarbageCollector(settings, db, blobs)
            svc.gc.start()
        return svc

    def collect_garbage(self, job_ids: Iterable[str] | None = None) -> GcReport:
        """Remove what no row refers to and no running job uses (``storage/gc.py``)."""
        return collect_garbage(self.settings, self.db, self.blobs, job_ids)

    def close(self) -> None:
        if self.gc is not None:
            self.gc.stop()
        if self.runner is not None:
            self.runner.stop()
        if self.executor is not None:
            self.executor.close()

    def submit(self, kind: str, **kw: Any) -> Job:
        """Create a job row (the row exists before anything runs) and wake the runner.
        ``jobrepo.CaptureNotFound`` / ``JobNotFound`` where its capture or a parent is gone."""
        kw.setdefault("max_attempts", self.settings.job_max_attempts)
        job = jobrepo.submit_job(self.db, kind, **kw)
        if self.runner is not None:
            self.runner.wake()
        return job

    def health(self) -> dict[str, Check]:
        checks: dict[str, Check] = {}
        try:  # reading the schema revision is the database's round trip
            rev = migrate.current_revision(engine=self.db.engine)
            head = migrate.head_revision()
            ok = rev == head
            checks["database"] = {
                "status": "ok" if ok else "error",
                "detail": f"{self.db.dialect}, schema {rev}" + ("" if ok else f" (head is {head})"),
            }
        except Exception as exc:
            checks["database"] = {"status": "error", "detail": str(exc)[:300]}
        try:
            self.blobs.check()
            checks["storage"] = {"status": "ok", "detail": self.blobs.describe()}
        except Exception as exc:
            checks["storage"] = {"status": "error", "detail": str(exc)[:300]}
        checks["disk"] = disk_check(self.settings.data_dir, self.settings.health_min_free_bytes)
        if self.executor is None:
            checks["executor"] = {"status": "error", "detail": "no executor in this process"}
        elif self.runner is not None and not self.runner.alive:
            checks["executor"] = {"status": "error", "detail": "job runner thread is not running"}
        else:
            h = self.executor.health()
            checks["executor"] = {"status": h["status"], "detail": h["detail"]}
        return checks
