"""A retried extraction resumes from its last batch checkpoint and equals an uninterrupted
run (acquisition.extract_resume)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from acquisition.extract import ExtractOptions, ExtractReport, extract
from acquisition.extract_resume import ExtractedBatch
from acquisition.samples_store import SampleStore

from .conftest import Run


class Crash(Exception):
    pass


class MemoryBatches:
    """Batches kept in memory, JSON round trip of the state included (as a job stores it);
    ``crash_after`` saves, the next save raises (the attempt dies after its checkpoint)."""

    def __init__(self, crash_after: int | None = None) -> None:
        self.saved: dict[str, list[ExtractedBatch]] = {}
        self.crash_after = crash_after

    def load(self, fingerprint: str) -> list[dict[str, Any]]:
        self.loaded = list(self.saved.get(fingerprint, []))
        return [b.state for b in self.loaded]

    def columns(self, index: int) -> dict[str, np.ndarray]:
        return self.loaded[index].columns

    def save(self, fingerprint: str, batch: ExtractedBatch) -> None:
        done = self.saved.setdefault(fingerprint, [])
        state = json.loads(json.dumps(batch.state))
        done.append(ExtractedBatch(batch.index, {k: v.copy() for k, v in batch.columns.items()},
                                   state))
        if self.crash_after is not None and len(done) >= self.crash_after:
            self.crash_after = None
            raise Crash(f"killed after checkpoint {len(done)}")


def _run(run: Run, out: Path, checkpoint: Any, messages: list[str], **opts: Any
         ) -> ExtractReport:
    return extract(run.capture, run.texels, run.gt.vertices, run.gt.triangles, run.files(), out,
                   ExtractOptions.from_params({"batch_images": 2, "chunk_texels": 4096, **opts}),
                   lambda _f, m: messages.append(m), checkpoint)


def _comparable(report: ExtractReport) -> dict[str, Any]:
    d = report.to_dict()
    d.pop("timings_s"), d.pop("store")
    return d


@pytest.mark.parametrize("hdr", ["auto", "debevec"])
def test_resumed_extraction_equals_an_uninterrupted_one(planar: Run, tmp_path: Path,
                                                        hdr: str) -> None:
    ref_msgs: list[str] = []
    ref = _run(planar, tmp_path / "ref.zarr", None, ref_msgs, hdr=hdr)
    n_batches = sum(m.startswith("extracted ") for m in ref_msgs)
    assert n_batches >= 4

    batches = MemoryBatches(crash_after=2)
    first: list[str] = []
    with pytest.raises(Crash):
        _run(planar, tmp_path / "a1.zarr", batches, first, hdr=hdr)
    second: list[str] = []
    got = _run(planar, tmp_path / "a2.zarr", batches, second, hdr=hdr)

    # the two checkpointed batches were not extracted again
    assert [m for m in second if m.startswith("resumed")] == [
        f"resumed after 4/{ref.n_shots} images"]
    assert sum(m.startswith("extracted ") for m in second) == n_batches - 2
    assert _comparable(got) == _comparable(ref)
    a, ia = SampleStore.open(tmp_path / "ref.zarr").read_all()
    b, ib = SampleStore.open(tmp_path / "a2.zarr").read_all()
    np.testing.assert_array_equal(ia, ib)
    for k in ("texel", "wi", "wo", "value", "weight"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)


def test_batches_of_other_options_are_not_reused(planar: Run, tmp_path: Path) -> None:
    batches = MemoryBatches()
    _run(planar, tmp_path / "a.zarr", batches, [])
    msgs: list[str] = []
    _run(planar, tmp_path / "b.zarr", batches, msgs, holdout_fraction=0.5)
    assert not any(m.startswith("resumed") for m in msgs)


def test_extract_job_checkpoints_resume_on_the_next_attempt(planar: Run, tmp_path: Path) -> None:
    # The extract job's checkpoint (batch blobs named by the job's row) survives a failed
    # attempt; the next attempt of the same job, on a fresh context, resumes from it.
    from service.jobs.context import JobContext, WorkerConfig
    from service.jobs.pipeline import JobBatches
    from storage import jobs as jobrepo
    from storage import migrate
    from storage.db import Database

    url = f"sqlite:///{tmp_path / 'matacq.db'}"
    migrate.upgrade(url)
    db = Database(url)
    with db.session() as s:
        job_id = jobrepo.create_job(s, "extract", max_attempts=2).id
    cfg = WorkerConfig(database_url=url, data_dir=str(tmp_path / "data"), heartbeat_s=60,
                       progress_interval_s=0.0, retry_backoff_s=0.0)

    def context(expected: int) -> JobContext:
        att = jobrepo.claim(db, job_id, expected, "w")
        assert att == expected + 1
        with db.session() as s:
            return JobContext(jobrepo.get_job(s, job_id), att, cfg, db, "w", threads=1)

    class CrashingBatches(JobBatches):
        def save(self, fingerprint: str, batch: ExtractedBatch) -> None:
            super().save(fingerprint, batch)
            if batch.index == 1:
                raise Crash("killed after checkpoint 2")

    ctx = context(0)
    with pytest.raises(Crash):
        _run(planar, ctx.attempt_dir("extract") / "s.zarr", CrashingBatches(ctx), [])
    assert jobrepo.finish_failed(db, job_id, 1, "Crash", error_kind="retryable",
                                 retryable=True, backoff_s=0) == "queued"
    ctx = context(1)
    msgs: list[str] = []
    batches = JobBatches(ctx)
    got = _run(planar, ctx.attempt_dir("extract") / "s.zarr", batches, msgs)
    ref = _run(planar, tmp_path / "ref.zarr", None, [])
    assert f"resumed after 4/{ref.n_shots} images" in msgs
    assert _comparable(got) == _comparable(ref)
    batches.discard()
    assert batches.load(batches_fp(ctx)) == []


def batches_fp(ctx: Any) -> str:
    saved = ctx.load_checkpoint()
    return str(saved["fingerprint"]) if saved is not None else ""
