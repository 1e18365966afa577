"""Garbage collection of the data dir: files no row refers to and no running attempt uses.

What lives there, and when it becomes garbage:

* ``jobs/<job id>/a<n>/`` — the folder of attempt *n* (``JobContext.attempt_dir``): COLMAP's
  work dir, registration and extraction outputs. Of a **running** job, only the live
  attempt's folder is kept (older attempts were superseded). Of a **queued** job (waiting
  for a retry) none is kept: the next attempt gets a new number. Of a **finished** job
  nothing is kept but the folders that artifacts published before trees moved into the
  blob store name in their ``meta.path``; work dirs and copies already stored go. An attempt numbered above the
  row's ``attempts`` (one that started after the row was read) is never touched, and a
  folder whose job has no row goes once it is older than the grace period.
* ``blobs/sha256/…`` and ``blobs/trees/…`` — a blob or tree (``put_tree``: the texel
  map, the sample store) no capture file, artifact or checkpoint (of a job that may
  still resume: not succeeded) refers to. Blobs installed less than the grace period
  ago, or since the oldest running attempt started (its outputs are staged as blobs
  before they are published), are kept.
* ``uploads/<capture id>/`` — part files of a capture that no longer exists or is no
  longer uploading. ``tmp/job-<id>-*`` — a job's links to its capture files, once the
  job is not running.

:func:`collect` is safe to run at any time, from any number of processes at once: every
decision is made from rows read before the files are looked at, and only ever removes
what those rows say is dead.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import stat
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TypeVar

from sqlalchemy import func, select

from storage.blobs import BlobStore
from storage.db import Database
from storage.models import Artifact, Capture, CaptureFile, CaptureState, Job, JobState

log = logging.getLogger("matacq.gc")
T = TypeVar("T")

#: media type of a tree artifact (``JobContext.put_tree``): a folder in the blob store
TREE = "application/x-directory"
_ATTEMPT = re.compile(r"^a([1-9][0-9]*)$")
_JOB_TMP = re.compile(r"^job-([0-9a-f]{32})-")
_BATCH = 500


@dataclass
class GcReport:
    """What one collection removed."""

    attempt_paths: int = 0
    job_dirs: int = 0
    upload_dirs: int = 0
    tmp_dirs: int = 0
    blobs: int = 0
    bytes_freed: int = 0

    def __iadd__(self, other: GcReport) -> GcReport:
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))
        return self

    @property
    def removed(self) -> int:
        return self.attempt_paths + self.job_dirs + self.upload_dirs + self.tmp_dirs + self.blobs


def collect(db: Database, data_dir: Path, blobs: BlobStore, *, grace_s: float = 3600.0,
            job_ids: Iterable[str] | None = None) -> GcReport:
    """Remove the garbage of the data dir (see the module's doc).

    ``job_ids`` limits the collection to those jobs' folders (what deleting a capture
    leaves); without it everything is looked at."""
    report = GcReport()
    data_dir = Path(data_dir)
    report += collect_job_dirs(db, data_dir, grace_s=grace_s, job_ids=job_ids)
    if job_ids is None:
        report += collect_uploads(db, data_dir)
        report += collect_job_tmp(db, data_dir)
        report += collect_blobs(db, blobs, grace_s=grace_s)
        blobs.sweep_tmp(max(grace_s, 3600.0))
    if report.removed:
        log.info("gc: removed %d path(s), %d bytes", report.removed, report.bytes_freed)
    return report


# --- job folders -------------------------------------------------------------------------


def collect_job_dirs(db: Database, data_dir: Path, *, grace_s: float,
                     job_ids: Iterable[str] | None = None) -> GcReport:
    report = GcReport()
    root = data_dir / "jobs"
    if not root.is_dir():
        return report
    names = ([e.name for e in os.scandir(root) if e.is_dir(follow_symlinks=False)]
             if job_ids is None else [j for j in dict.fromkeys(job_ids) if (root / j).is_dir()])
    cutoff = time.time() - grace_s
    for chunk in _batches(names):
        with db.session() as s:
            rows = {jid: (state, attempts) for jid, state, attempts in s.execute(
                select(Job.id, Job.state, Job.attempts).where(Job.id.in_(chunk)))}
            keep = _published_trees(s.execute(select(Artifact.meta).where(
                Artifact.job_id.in_(chunk), Artifact.media_type == TREE)).scalars())
        for jid in chunk:
            d = root / jid
            row = rows.get(jid)
            if row is None:
                if _mtime(d) < cutoff:  # no job (the row is written before any attempt runs)
                    report.bytes_freed += _remove(d)
                    report.job_dirs += 1
                continue
            _collect_job(d, *row, keep, data_dir, report)
    return report


def _published_trees(metas: Iterable[object]) -> set[str]:
    out = set()
    for meta in metas:
        path = meta.get("path") if isinstance(meta, dict) else None
        if isinstance(path, str) and path:
            out.add(path.strip("/"))
    return out


def _collect_job(d: Path, state: JobState, attempts: int, keep: set[str], data_dir: Path,
                 report: GcReport) -> None:
    for entry in list(os.scandir(d)):
        m = _ATTEMPT.match(entry.name)
        if m is None:
            continue  # nothing an attempt writes: not ours to judge
        n = int(m.group(1))
        if n > attempts or (state == JobState.RUNNING and n == attempts):
            continue  # the live attempt, or one newer than the row we read
        _prune(Path(entry.path), keep, data_dir, report)
    with contextlib.suppress(OSError):  # only if empty: a new attempt may be starting
        d.rmdir()
        report.job_dirs += 1


def _prune(path: Path, keep: set[str], data_dir: Path, report: GcReport) -> None:
    """Remove ``path`` except the published folders in ``keep`` (paths under ``data_dir``)."""
    rel = path.relative_to(data_dir).as_posix()
    if rel in keep:
        return
    if any(k.startswith(rel + "/") for k in keep) and path.is_dir() and not path.is_symlink():
        for child in list(path.iterdir()):
            _prune(child, keep, data_dir, report)
        return
    report.bytes_freed += _remove(path)
    report.attempt_paths += 1


# --- uploads and job temporaries -----------------------------------------------------------


def collect_uploads(db: Database, data_dir: Path) -> GcReport:
    """Part files of captures that are gone or no longer uploading (commit removes its own;
    a PATCH racing a delete may leave one)."""
    report = GcReport()
    root = data_dir / "uploads"
    if not root.is_dir():
        return report
    names = [e.name for e in os.scandir(root) if e.is_dir(follow_symlinks=False)]
    for chunk in _batches(names):
        with db.session() as s:
            live = set(s.scalars(select(Capture.id).where(Capture.id.in_(chunk),
                                                          Capture.state == CaptureState.UPLOADING)))
        for cid in chunk:
            if cid not in live:
                report.bytes_freed += _remove(root / cid)
                report.upload_dirs += 1
    return report


def collect_job_tmp(db: Database, data_dir: Path) -> GcReport:
    """``tmp/job-<id>-*`` (a job's links to its capture files) of jobs not running."""
    report = GcReport()
    root = data_dir / "tmp"
    if not root.is_dir():
        return report
    found = [(m.group(1), e.path) for e in os.scandir(root) if (m := _JOB_TMP.match(e.name))]
    for chunk in _batches(found):
        with db.session() as s:
            running = set(s.scalars(select(Job.id).where(Job.id.in_([j for j, _ in chunk]),
                                                         Job.state == JobState.RUNNING)))
        for jid, path in chunk:
            if jid not in running:
                report.bytes_freed += _remove(Path(path))
                report.tmp_dirs += 1
    return report


# --- blobs ---------------------------------------------------------------------------------


def blob_cutoff(db: Database, grace_s: float) -> float:
    """Blobs installed at or after this time (epoch seconds) are kept: younger than the
    grace period, or possibly staged by an attempt that is still running."""
    cutoff = time.time() - grace_s
    with db.session() as s:
        oldest = s.scalar(select(func.min(Job.started_at)).where(Job.state == JobState.RUNNING))
    if oldest is not None:
        cutoff = min(cutoff, oldest.timestamp() - max(grace_s, 1.0))
    return cutoff


def referenced(db: Database, digests: Sequence[str]) -> set[str]:
    """The digests among ``digests`` that a row refers to: a capture file, an artifact, or
    the checkpoint of a job that may still resume from it (any state but succeeded)."""
    out: set[str] = set()
    for chunk in _batches(list(digests)):
        with db.session() as s:
            out.update(s.scalars(select(CaptureFile.sha256).where(CaptureFile.sha256.in_(chunk))))
            out.update(s.scalars(select(Artifact.sha256).where(Artifact.sha256.in_(chunk))))
            out.update(c for c in s.scalars(select(Job.checkpoint).where(
                Job.checkpoint.in_(chunk), Job.state != JobState.SUCCEEDED)) if c)
    return out


def collect_blobs(db: Database, blobs: BlobStore, *, grace_s: float) -> GcReport:
    """Blobs and trees no row refers to, installed before :func:`blob_cutoff`."""
    report = GcReport()
    cutoff = blob_cutoff(db, grace_s)
    old = [item.sha256 for item in blobs.stored() if item.mtime < cutoff]
    for chunk in _batches(old):
        used = referenced(db, chunk)
        for digest in chunk:
            if digest in used:
                continue
            freed = blobs.remove_stale(digest, cutoff)
            if freed is not None:
                report.blobs += 1
                report.bytes_freed += freed
    return report


# --- helpers -------------------------------------------------------------------------------


def _batches(items: Sequence[T]) -> Iterator[list[T]]:
    for i in range(0, len(items), _BATCH):
        yield list(items[i:i + _BATCH])


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except FileNotFoundError:
        return time.time()


def _size(path: Path) -> int:
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return 0
    if not stat.S_ISDIR(st.st_mode):
        return st.st_blocks * 512 if st.st_blocks else st.st_size
    total = 0
    for top, _dirs, files in os.walk(path):
        for name in files:
            with contextlib.suppress(FileNotFoundError):
                s = os.lstat(os.path.join(top, name))
                total += s.st_blocks * 512 if s.st_blocks else s.st_size
    return total


def _gone_is_fine(_func: object, _path: str, exc: tuple[type[BaseException], BaseException, object]
                  ) -> None:
    if not isinstance(exc[1], FileNotFoundError):  # another collector removed it first
        raise exc[1]


def _remove(path: Path) -> int:
    """Remove a file or folder (gone already is fine); returns the bytes it held."""
    size = _size(path)
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, onerror=_gone_is_fine)
        else:
            path.unlink()
    except FileNotFoundError:
        return 0
    return size
