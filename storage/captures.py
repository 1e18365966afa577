"""Captures, their declared files, and versioned rig calibrations."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import delete, func, insert, select, update
from sqlalchemy.orm import Session

from storage import jobs as jobrepo
from storage.errors import NotFound as NotFound  # re-exported: `caprepo.NotFound` is the same class
from storage.models import (
    Artifact,
    Capture,
    CaptureFile,
    CaptureState,
    FileState,
    Job,
    Rig,
    RigVersion,
    utcnow,
)

#: media type of a tree artifact: a folder, not a blob (its sha256 hashes a listing)
TREE = "application/x-directory"


class Conflict(ValueError):
    pass


def get_capture(session: Session, capture_id: str) -> Capture:
    cap = session.get(Capture, capture_id)
    if cap is None:
        raise NotFound("capture", capture_id)
    return cap


def list_captures(session: Session, *, limit: int = 50, offset: int = 0,
                  state: CaptureState | None = None) -> tuple[list[Capture], int]:
    q = select(Capture).order_by(Capture.created_at.desc(), Capture.id)
    c = select(func.count()).select_from(Capture)
    if state is not None:
        q, c = q.where(Capture.state == state), c.where(Capture.state == state)
    return list(session.scalars(q.limit(limit).offset(offset))), int(session.scalar(c) or 0)


def create_capture(session: Session, *, name: str, rig_kind: str, manifest: dict[str, Any],
                   files: Iterable[dict[str, Any]], rig_id: str | None = None,
                   rig_version: int | None = None) -> Capture:
    rows = [dict(f) for f in files]
    cap = Capture(name=name, rig_kind=rig_kind, manifest=manifest, rig_id=rig_id,
                  rig_version=rig_version, total_bytes=sum(int(f["size"]) for f in rows))
    session.add(cap)
    session.flush()
    if rows:  # one executemany, not a unit-of-work object per file (captures declare 100 000)
        session.execute(insert(CaptureFile), [{**f, "capture_id": cap.id} for f in rows])
        session.expire(cap, ["files"])
    return cap


def get_file(session: Session, capture_id: str, file_id: int) -> CaptureFile:
    row = session.get(CaptureFile, file_id)
    if row is None or row.capture_id != capture_id:
        raise NotFound("file", file_id, f"capture {capture_id} has no file {file_id}")
    return row


def file_by_path(session: Session, capture_id: str, path: str) -> CaptureFile | None:
    return session.scalar(
        select(CaptureFile).where(CaptureFile.capture_id == capture_id, CaptureFile.path == path)
    )


def set_received(session: Session, file_id: int, received: int) -> None:
    state = FileState.PARTIAL if received else FileState.PENDING
    session.execute(update(CaptureFile).where(CaptureFile.id == file_id,
                                              CaptureFile.state != FileState.COMPLETE)
                    .values(received=received, state=state))


def complete_file(session: Session, file_id: int,
                  problems: Sequence[Mapping[str, object]]) -> None:
    row = session.get(CaptureFile, file_id)
    assert row is not None
    row.received = row.size
    row.state = FileState.COMPLETE
    row.problems = [dict(p) for p in problems]
    row.completed_at = utcnow()


def set_state(session: Session, capture_id: str, state: CaptureState, *,
              expect: CaptureState | None = None) -> None:
    q = update(Capture).where(Capture.id == capture_id)
    if expect is not None:
        q = q.where(Capture.state == expect)
    res = session.execute(q.values(state=state, updated_at=utcnow()))
    if res.rowcount != 1:  # type: ignore[attr-defined]
        raise Conflict(f"capture {capture_id} is not {expect}")


def blobs_used_elsewhere(session: Session, capture_id: str, digests: Iterable[str]) -> set[str]:
    """The digests among ``digests`` that something besides the capture and its jobs
    refers to: another capture's file, another job's artifact or checkpoint."""
    ds = list(set(digests))
    if not ds:
        return set()
    mine = select(Job.id).where(Job.capture_id == capture_id)
    in_files = session.scalars(select(CaptureFile.sha256).where(
        CaptureFile.sha256.in_(ds), CaptureFile.capture_id != capture_id,
        CaptureFile.state == FileState.COMPLETE))
    in_artifacts = session.scalars(select(Artifact.sha256).where(
        Artifact.sha256.in_(ds), Artifact.job_id.not_in(mine)))
    in_checkpoints = session.scalars(select(Job.checkpoint).where(
        Job.checkpoint.in_(ds), Job.id.not_in(mine)))
    return set(in_files) | set(in_artifacts) | {c for c in in_checkpoints if c}


@dataclass
class Deleted:
    """What deleting a capture released: blobs that may now be unreferenced, and its jobs
    (whose folders the garbage collector looks at)."""

    digests: set[str] = field(default_factory=set)
    job_ids: list[str] = field(default_factory=list)


def capture_digests(session: Session, capture_id: str) -> set[str]:
    """The blobs a capture's rows refer to: its completed files, its jobs' artifacts and
    checkpoints (reads only)."""
    files = session.scalars(select(CaptureFile.sha256).where(
        CaptureFile.capture_id == capture_id, CaptureFile.state == FileState.COMPLETE))
    jobs = select(Job.id).where(Job.capture_id == capture_id)
    arts = session.scalars(select(Artifact.sha256).where(Artifact.job_id.in_(jobs),
                                                         Artifact.media_type != TREE))
    cps = session.scalars(select(Job.checkpoint).where(Job.capture_id == capture_id))
    return set(files) | set(arts) | {c for c in cps if c}


def delete_capture(session: Session, capture_id: str) -> Deleted:
    """Delete a capture's rows and its jobs' outputs (artifacts, checkpoints); its queued
    jobs are cancelled and its running ones asked to stop. The job rows stay (history)."""
    get_capture(session, capture_id)
    digests = capture_digests(session, capture_id)  # before the outputs' rows go
    out = Deleted(digests, jobrepo.end_capture_jobs(session, capture_id, "capture deleted"))
    # the files' rows go in one statement (the ORM cascade loads each of them first)
    session.execute(delete(CaptureFile).where(CaptureFile.capture_id == capture_id))
    session.execute(delete(Capture).where(Capture.id == capture_id))
    return out


# --- rigs --------------------------------------------------------------------------------


def add_rig_version(session: Session, rig_id: str, kind: str, calibration: dict[str, Any],
                    version: int | None = None) -> RigVersion:
    rig = session.get(Rig, rig_id)
    if rig is None:
        rig = Rig(id=rig_id, kind=kind)
        session.add(rig)
        session.flush()
    elif rig.kind != kind:
        raise Conflict(f"rig {rig_id} is a {rig.kind} rig, not {kind}")
    latest = session.scalar(select(func.max(RigVersion.version)).where(RigVersion.rig_id == rig_id))
    nxt = (latest or 0) + 1
    if version is not None and version != nxt:
        raise Conflict(f"rig {rig_id} is at version {latest or 0}: the next version is {nxt}, "
                       f"not {version} (calibrations are immutable)")
    rv = RigVersion(rig_id=rig_id, version=nxt, calibration={**calibration, "version": nxt})
    session.add(rv)
    session.flush()
    return rv


def get_rig_version(session: Session, rig_id: str, version: int | None = None) -> RigVersion:
    q = select(RigVersion).where(RigVersion.rig_id == rig_id)
    q = q.where(RigVersion.version == version) if version is not None else q.order_by(
        RigVersion.version.desc()).limit(1)
    rv = session.scalar(q)
    if rv is None:
        raise NotFound("rig", rig_id, f"no rig {rig_id}" + (f" version {version}" if version else ""))
    return rv


def list_rigs(session: Session) -> list[tuple[Rig, int]]:
    rows = session.execute(
        select(Rig, func.max(RigVersion.version)).join(RigVersion, RigVersion.rig_id == Rig.id)
        .group_by(Rig.id).order_by(Rig.id))
    return [(r, int(v)) for r, v in rows]


def rig_versions(session: Session, rig_id: str) -> list[RigVersion]:
    return list(session.scalars(select(RigVersion).where(RigVersion.rig_id == rig_id)
                                .order_by(RigVersion.version)))
