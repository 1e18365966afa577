"""Tables. Every change to them comes with an Alembic migration in ``storage/migrations``."""

from __future__ import annotations

import datetime as dt
import uuid
from enum import StrEnum
from typing import Any, TypeVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def new_id() -> str:
    return uuid.uuid4().hex


class UTCDateTime(TypeDecorator[dt.datetime]):
    """Timezone-aware UTC datetimes on both SQLite (which drops tzinfo) and PostgreSQL."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime")
        return value.astimezone(dt.UTC)

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value.astimezone(dt.UTC)


class JobState(StrEnum):
    """``queued → running → succeeded | failed | cancelled`` (``storage/jobs.py``)."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


JOB_STATES = tuple(JobState)
FINAL_STATES = frozenset({JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED})


class ErrorKind(StrEnum):
    """Why a job ended ``failed`` (or ``cancelled``), as stored in ``jobs.error_kind``."""

    #: bad input: fails at once, a retry would not fix it
    INPUT = "input"
    #: transient or infrastructure: requeued while attempts remain
    RETRYABLE = "retryable"
    #: a bug in the job: fails at once
    ERROR = "error"
    #: too big for every worker (the runner's admission)
    RESOURCES = "resources"
    #: a parent job failed
    PARENT = "parent"
    #: a parent job was cancelled
    CANCELLED_PARENT = "cancelled-parent"
    #: the attempt's worker or lease was lost
    LOST = "lost"


#: error kinds that a retry of the job they name re-queues too (its dependants)
PARENT_ERRORS = frozenset({ErrorKind.PARENT, ErrorKind.CANCELLED_PARENT})


class CaptureState(StrEnum):
    """A capture takes files while ``uploading``; ``committed`` queued its processing."""

    UPLOADING = "uploading"
    COMMITTED = "committed"


class FileState(StrEnum):
    """A declared file: nothing received, part of it, or all of it (checked)."""

    PENDING = "pending"
    PARTIAL = "partial"
    COMPLETE = "complete"


E = TypeVar("E", bound=StrEnum)


class StrEnumType(TypeDecorator[E]):
    """A :class:`StrEnum` stored as its value in a ``VARCHAR`` (no database enum type, so
    adding a member needs no migration); rows read back as members."""

    impl = String
    cache_ok = True

    def __init__(self, enum: type[E], length: int) -> None:
        super().__init__(length)
        self.enum = enum

    def process_bind_param(self, value: E | str | None, dialect: Any) -> str | None:
        return None if value is None else self.enum(value).value

    def process_result_value(self, value: str | None, dialect: Any) -> E | None:
        return None if value is None else self.enum(value)


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON, dt.datetime: UTCDateTime}


class Capture(Base):
    __tablename__ = "captures"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(200), default="")
    rig_kind: Mapped[str] = mapped_column(String(16))
    state: Mapped[CaptureState] = mapped_column(StrEnumType(CaptureState, 16),
                                                default=CaptureState.UPLOADING)
    manifest: Mapped[dict[str, Any]] = mapped_column(default=dict)
    rig_id: Mapped[str | None] = mapped_column(String(128), default=None)
    rig_version: Mapped[int | None] = mapped_column(Integer, default=None)
    total_bytes: Mapped[int] = mapped_column(BigInteger, default=0)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)

    files: Mapped[list[CaptureFile]] = relationship(
        back_populates="capture", cascade="all, delete-orphan", order_by="CaptureFile.path"
    )


class CaptureFile(Base):
    __tablename__ = "capture_files"
    __table_args__ = (UniqueConstraint("capture_id", "path"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    capture_id: Mapped[str] = mapped_column(ForeignKey("captures.id", ondelete="CASCADE"))
    path: Mapped[str] = mapped_column(String(1024))
    role: Mapped[str] = mapped_column(String(32), default="image")
    size: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    received: Mapped[int] = mapped_column(BigInteger, default=0)
    state: Mapped[FileState] = mapped_column(StrEnumType(FileState, 16), default=FileState.PENDING)
    problems: Mapped[list[Any]] = mapped_column(default=list)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    completed_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, default=None)

    capture: Mapped[Capture] = relationship(back_populates="files")


class Rig(Base):
    """A fixed rig; its calibrations are immutable, numbered versions."""

    __tablename__ = "rigs"

    id: Mapped[str] = mapped_column(String(128), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class RigVersion(Base):
    __tablename__ = "rig_versions"

    rig_id: Mapped[str] = mapped_column(ForeignKey("rigs.id", ondelete="CASCADE"), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, primary_key=True)
    calibration: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (
        Index("ix_jobs_state_kind", "state", "kind"),
        Index("ix_jobs_updated_at", "updated_at"),
        Index("ix_jobs_capture_id", "capture_id"),
        Index("uq_jobs_unique_key", "unique_key", unique=True),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    kind: Mapped[str] = mapped_column(String(64))
    capture_id: Mapped[str | None] = mapped_column(
        ForeignKey("captures.id", ondelete="SET NULL"), default=None
    )
    inputs: Mapped[dict[str, Any]] = mapped_column(default=dict)
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    state: Mapped[JobState] = mapped_column(StrEnumType(JobState, 16), default=JobState.QUEUED)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    message: Mapped[str] = mapped_column(Text, default="")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    worker: Mapped[str | None] = mapped_column(String(256), default=None)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    error_kind: Mapped[ErrorKind | None] = mapped_column(StrEnumType(ErrorKind, 32), default=None)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, default=None)
    checkpoint: Mapped[str | None] = mapped_column(String(64), default=None)
    version: Mapped[int] = mapped_column(Integer, default=1)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    not_before: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, default=None)
    started_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, default=None)
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, default=None)
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, default=None)
    #: at most one job holds a key (a unique index; NULL for most jobs): what makes "one
    #: export job per (material, format, version)" hold under concurrent requests
    #: (``storage.jobs.submit_unique``)
    unique_key: Mapped[str | None] = mapped_column(String(200), default=None)


class JobParent(Base):
    __tablename__ = "job_parents"

    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    parent_id: Mapped[str] = mapped_column(
        ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True, index=True
    )


class Artifact(Base):
    """An output of a job attempt, published in the transaction that marks it succeeded."""

    __tablename__ = "artifacts"
    __table_args__ = (UniqueConstraint("job_id", "name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    attempt: Mapped[int] = mapped_column(Integer)
    name: Mapped[str] = mapped_column(String(256))
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    size: Mapped[int] = mapped_column(BigInteger)
    media_type: Mapped[str] = mapped_column(String(128), default="application/octet-stream")
    meta: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


SCOPES = ("read", "upload", "admin")


class Token(Base):
    """An API token; only the sha256 of its secret is stored."""

    __tablename__ = "tokens"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(200), default="")
    secret_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    scopes: Mapped[list[Any]] = mapped_column(default=list)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    last_used_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, default=None)
    revoked: Mapped[bool] = mapped_column(Boolean, default=False)


class Share(Base):
    """An unguessable read-only link to a published material (a fit job's package)."""

    __tablename__ = "shares"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    secret_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    revoked: Mapped[bool] = mapped_column(Boolean, default=False)
