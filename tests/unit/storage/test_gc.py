"""The garbage collector's rules, on SQLite and PostgreSQL, with job rows moved through
their real state machine (tests/integration/test_disk.py runs it with real jobs)."""

from __future__ import annotations

import datetime as dt
import hashlib
import os
import time
from pathlib import Path

from sqlalchemy import update

from storage import captures as caprepo
from storage import gc
from storage import jobs as jobrepo
from storage.blobs import FileBlobStore
from storage.db import Database
from storage.models import Job, utcnow


def _job(db: Database, *, fails: int = 0, then: str = "running", checkpoint: str | None = None,
         artifacts: tuple[jobrepo.ArtifactSpec, ...] = ()) -> str:
    """A job whose first ``fails`` attempts failed retryably, then: running, succeeded,
    failed or queued (a retry pending)."""
    with db.session() as s:
        jid = jobrepo.create_job(s, "k", max_attempts=10).id
    for n in range(fails):
        assert jobrepo.claim(db, jid, n, "w") == n + 1
        assert jobrepo.finish_failed(db, jid, n + 1, "boom", error_kind="retryable", retryable=True,
                                     backoff_s=0) == "queued"
    if then == "queued":
        return jid
    attempt = jobrepo.claim(db, jid, fails, "w")
    assert attempt == fails + 1
    if checkpoint:
        assert jobrepo.set_checkpoint(db, jid, attempt, checkpoint)
    if then == "succeeded":
        assert jobrepo.finish_succeeded(db, jid, attempt, {}, artifacts)
    elif then == "failed":
        assert jobrepo.finish_failed(db, jid, attempt, "bad", error_kind="input", retryable=False,
                                     backoff_s=0) == "failed"
    return jid


def _dirs(root: Path, jid: str, *names: str) -> None:
    for name in names:
        d = root / "jobs" / jid / name
        d.mkdir(parents=True, exist_ok=True)
        (d / "f.bin").write_bytes(b"x" * 1000)


def _old(path: Path, age_s: float) -> None:
    t = time.time() - age_s
    os.utime(path, (t, t))


def test_job_folders(db: Database, tmp_path: Path) -> None:
    root = tmp_path
    blobs = FileBlobStore(root / "blobs")
    done = _job(db, fails=1, then="running")  # attempt 2 publishes a folder, as register does
    tree = jobrepo.ArtifactSpec("texels", "0" * 64, 1, gc.TREE,
                                {"path": f"jobs/{done}/a2/registration/texels"})
    assert jobrepo.finish_succeeded(db, done, 2, {}, [tree])
    _dirs(root, done, "a1", "a2/colmap", "a2/registration/texels", "a2/registration")
    (root / "jobs" / done / "a2" / "registration" / "mesh.ply").write_bytes(b"ply")
    failed = _job(db, fails=1, then="failed")
    _dirs(root, failed, "a1", "a2")
    retrying = _job(db, fails=2, then="queued")
    _dirs(root, retrying, "a1", "a2", "a3")  # a3: an attempt that started after the read
    running = _job(db, fails=1, then="running")
    _dirs(root, running, "a1", "a2")
    orphan_old, orphan_new = "a" * 32, "b" * 32
    _dirs(root, orphan_old, "a1")
    _dirs(root, orphan_new, "a1")
    _old(root / "jobs" / orphan_old, 7200)

    report = gc.collect(db, root, blobs, grace_s=3600)
    jobs = root / "jobs"
    assert not (jobs / done / "a1").exists() and not (jobs / done / "a2" / "colmap").exists()
    assert not (jobs / done / "a2" / "registration" / "mesh.ply").exists()
    assert (jobs / done / "a2" / "registration" / "texels" / "f.bin").is_file()
    assert not (jobs / failed).exists()
    assert sorted(p.name for p in (jobs / retrying).iterdir()) == ["a3"]
    assert sorted(p.name for p in (jobs / running).iterdir()) == ["a2"]
    assert not (jobs / orphan_old).exists() and (jobs / orphan_new / "a1").is_dir()
    assert report.bytes_freed >= 7 * 1000
    assert gc.collect(db, root, blobs, grace_s=3600).removed == 0  # nothing left to do


def _blob(blobs: FileBlobStore, data: bytes, age_s: float) -> str:
    ref = blobs.put_bytes(data)
    _old(blobs.path(ref.sha256), age_s)
    return ref.sha256


def test_blobs_uploads_and_temporaries(db: Database, tmp_path: Path) -> None:
    root = tmp_path
    blobs = FileBlobStore(root / "blobs")
    day = 86400.0
    in_capture = _blob(blobs, b"capture file", day)
    in_artifact = _blob(blobs, b"artifact", day)
    resumable = _blob(blobs, b"checkpoint of a failed job", day)
    spent = _blob(blobs, b"checkpoint of a succeeded job", day)
    garbage = _blob(blobs, b"nobody's", day)
    young = _blob(blobs, b"nobody's, but young", 60)
    with db.session() as s:
        cap = caprepo.create_capture(s, name="c", rig_kind="dome", manifest={}, files=[
            {"path": "a.exr", "size": 12, "sha256": in_capture, "role": "image"}])
        cap_id = cap.id
    _job(db, then="succeeded", checkpoint=spent,
         artifacts=(jobrepo.ArtifactSpec("out.bin", in_artifact, 8),))
    _job(db, then="failed", checkpoint=resumable)
    running = _job(db, then="running")
    # the oldest running attempt started 2 h ago: what was installed since may be its output
    with db.session() as s:
        s.execute(update(Job).where(Job.id == running).values(
            started_at=utcnow() - dt.timedelta(hours=2)))
    staged = _blob(blobs, b"staged by the running attempt", 3600)
    for cid in (cap_id, "c" * 32):
        (root / "uploads" / cid).mkdir(parents=True)
        (root / "uploads" / cid / "1.exr").write_bytes(b"part")
    (root / "tmp" / f"job-{running}-abc").mkdir(parents=True)
    (root / "tmp" / f"job-{'d' * 32}-abc").mkdir(parents=True)

    report = gc.collect(db, root, blobs, grace_s=600)
    kept = {d for d in (in_capture, in_artifact, resumable, spent, garbage, young, staged)
            if blobs.exists(d)}
    assert kept == {in_capture, in_artifact, resumable, young, staged}
    assert report.blobs == 2
    assert sorted(p.name for p in (root / "uploads").iterdir()) == [cap_id]
    assert sorted(p.name for p in (root / "tmp").iterdir()) == [f"job-{running}-abc"]
    # a blob installed again (the same bytes stored anew) is young again
    assert blobs.put_bytes(b"nobody's").sha256 == hashlib.sha256(b"nobody's").hexdigest()
    assert gc.collect(db, root, blobs, grace_s=600).blobs == 0


def _stored_tree(blobs: FileBlobStore, root: Path, content: bytes, age_s: float) -> str:
    (root / "c").mkdir(parents=True)
    (root / "c" / "0").write_bytes(content)
    ref = blobs.put_tree(root)
    _old(blobs.tree_path(ref.sha256), age_s)
    return ref.sha256


def test_trees_in_the_blob_store(db: Database, tmp_path: Path) -> None:
    """A stored tree (``put_tree``) is garbage as a blob is: once no artifact names it."""
    blobs = FileBlobStore(tmp_path / "blobs")
    published = _stored_tree(blobs, tmp_path / "w1", b"texels", 86400)
    dropped = _stored_tree(blobs, tmp_path / "w2", b"samples of a deleted job", 86400)
    young = _stored_tree(blobs, tmp_path / "w3", b"staged a minute ago", 60)
    _job(db, then="succeeded", artifacts=(jobrepo.ArtifactSpec("t", published, 6, gc.TREE),))
    report = gc.collect(db, tmp_path, blobs, grace_s=600)
    assert report.blobs == 1 and report.bytes_freed == len(b"samples of a deleted job")
    assert {i.sha256 for i in blobs.stored()} == {published, young}
    assert not blobs.delete(dropped)  # removed already
    assert (blobs.tree_path(published) / "c" / "0").read_bytes() == b"texels"


def test_the_service_collects_periodically(db: Database, tmp_path: Path) -> None:
    from service.gc import GarbageCollector
    from service.settings import Settings

    settings = Settings(data_dir=tmp_path, database_url=db.url, gc_interval_s=0.05, gc_grace_s=0)
    stale = tmp_path / "uploads" / ("e" * 32)  # part files of a capture that is gone
    stale.mkdir(parents=True)
    collector = GarbageCollector(settings, db, FileBlobStore(tmp_path / "blobs"))
    collector.start()
    try:
        deadline = time.monotonic() + 10
        while stale.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        collector.stop()
    assert not stale.exists() and collector.last is not None
