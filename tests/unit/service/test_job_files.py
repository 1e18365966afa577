"""A job's capture as stored: a manifest stored before a rule tightened (here: a lens
model now refused) fails the job as bad input naming the field, not with a crash."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.jobs import JobContext, JobInputError
from service.jobs.context import WorkerConfig
from service.jobs.files import load_capture
from storage import captures as caprepo
from storage import jobs as jobrepo
from storage.db import Database
from tests.support.captures import tiny_capture


def _context(db: Database, tmp_path: Path, manifest: dict) -> JobContext:  # type: ignore[type-arg]
    with db.session() as s:
        cap = caprepo.create_capture(s, name="stored", rig_kind="dome", manifest=manifest,
                                     files=[])
        job = jobrepo.create_job(s, "validate", capture_id=cap.id)
    cfg = WorkerConfig(database_url=db.url, data_dir=str(tmp_path), heartbeat_s=1.0,
                       progress_interval_s=1.0, retry_backoff_s=1.0)
    return JobContext(job, 1, cfg, db, "test")


def test_a_stored_manifest_with_a_lens_now_refused_is_bad_input(db: Database,
                                                                tmp_path: Path) -> None:
    manifest = tiny_capture(tmp_path / "cap", seed=0)
    _, parsed, _ = load_capture(_context(db, tmp_path, manifest))
    assert parsed.sensors[0].model == "PINHOLE"
    manifest["sensors"][0].update(model="OPENCV_FISHEYE", params=[40, 40, 16, 12, 0, 0, 0, 0])
    with pytest.raises(JobInputError, match=(
            r"^the stored manifest or rig calibration is no longer valid: sensors\[0\]\.model: "
            "sensor 'cam': camera model OPENCV_FISHEYE is not supported")):
        load_capture(_context(db, tmp_path, manifest))
