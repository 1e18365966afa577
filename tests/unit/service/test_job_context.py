"""What a running job sees of cancellation, on a real database (no Dask)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from service.jobs import JobCancelled
from storage import jobs as jobrepo
from storage.db import Database
from tests.support.jobctx import running_ctx


def test_inner_loop_sees_cancel_without_a_progress_call(db: Database, db_url: str, tmp_path: Path) -> None:
    ctx = running_ctx(db, db_url, tmp_path)
    ctx.start()
    try:
        assert not ctx.cancelled()
        jobrepo.request_cancel(db, ctx.job_id)
        t0 = time.monotonic()
        while not ctx.cancelled() and time.monotonic() - t0 < 5:
            time.sleep(0.01)
        assert ctx.cancelled() and time.monotonic() - t0 < 2  # within a few heartbeats
        with pytest.raises(JobCancelled):
            ctx.check()
    finally:
        ctx.stop()


def test_library_progress_callback_stops_a_cancelled_job(db: Database, db_url: str, tmp_path: Path) -> None:
    from service.jobs.pipeline import _progress

    ctx = running_ctx(db, db_url, tmp_path)
    report = _progress(ctx, 0.0, 0.5)
    report(0.5, "extracted 1/4 images")
    jobrepo.request_cancel(db, ctx.job_id)
    with pytest.raises(JobCancelled):  # extract() stops between batches, not after it returns
        report(0.75, "extracted 2/4 images")
    with db.session() as s:  # the cancelled job's progress no longer overwrites "cancelling"
        assert jobrepo.get_job(s, ctx.job_id).message == "cancelling"


def test_pycolmap_callback_holds_the_cancellation_until_the_native_call_returns() -> None:
    from acquisition.registration.sfm import _MappingProgress

    calls: list[str] = []

    def progress(_f: float, stage: str) -> None:
        calls.append(stage)
        raise JobCancelled("cancelled")

    cb = _MappingProgress(progress, 0.0, 1.0, 3)
    cb()  # what C++ calls: it must not raise into pycolmap
    cb()
    assert calls == ["mapping: 1/3 views"]
    with pytest.raises(JobCancelled):
        cb.reraise()
