"""A running job's context on a real database: the job created, claimed by a worker
address and handed to :class:`~service.jobs.JobContext` as the worker does, without Dask."""

from __future__ import annotations

from pathlib import Path

from service.jobs import JobContext
from service.jobs.context import WorkerConfig
from storage import jobs as jobrepo
from storage.db import Database


def running_ctx(db: Database, db_url: str, data_dir: Path, heartbeat_s: float = 0.05,
                kind: str = "k") -> JobContext:
    """The context of a freshly claimed job of ``kind`` (attempt 1, one thread)."""
    with db.session() as s:
        job_id = jobrepo.create_job(s, kind).id
    att = jobrepo.claim(db, job_id, 0, "tcp://w:1")
    assert att == 1
    with db.session() as s:
        job = jobrepo.get_job(s, job_id)
    cfg = WorkerConfig(database_url=db_url, data_dir=str(data_dir), heartbeat_s=heartbeat_s,
                       progress_interval_s=0.0, retry_backoff_s=0.0)
    return JobContext(job, att, cfg, db, "tcp://w:1", threads=1)
