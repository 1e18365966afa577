"""Settings: environment variables with the ``MATACQ_`` prefix, checked at start-up."""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from storage.db import sqlite_url

GiB = 1 << 30


class SettingsError(SystemExit):
    """Raised for bad settings: the message names each offending variable."""


class Settings(BaseSettings):
    """Every setting of matacq. The README's table is generated from these docs."""

    model_config = SettingsConfigDict(env_prefix="MATACQ_", extra="ignore", frozen=True)

    data_dir: Path = Field(Path("data"), description="Folder for the SQLite database, blobs and uploads.")
    database_url: str = Field(
        "",
        description="SQLAlchemy URL; empty = SQLite at $MATACQ_DATA_DIR/matacq.db. "
        "PostgreSQL: postgresql+psycopg://user@host/db.",
    )
    dask_scheduler: str = Field(
        "", description="Dask scheduler address (tcp://host:8786); empty = start a LocalCluster."
    )
    dask_workers: int = Field(2, ge=1, le=256, description="Worker processes of the LocalCluster.")
    dask_threads_per_worker: int = Field(1, ge=1, le=64, description="Threads per LocalCluster worker.")
    dask_memory_limit: str = Field(
        "auto", description="Memory limit of each LocalCluster worker: bytes, a size such as "
        "8GiB, or auto (system memory / workers). Admission and Dask's own spilling, pausing "
        "and restarting of a worker use it.")
    dask_expected_workers: int = Field(
        0, ge=0, le=4096, description="Workers an external scheduler should have: /healthz "
        "reports an error with fewer. 0 = at least one. The LocalCluster expects "
        "MATACQ_DASK_WORKERS.")
    admission_memory_fraction: float = Field(
        0.8, gt=0, le=1, description="The runner admits jobs on a worker while their estimated "
        "memory stays within this fraction of the worker's memory limit (Dask pauses a worker "
        "at 0.8). A job whose estimate exceeds it on every worker fails at once.")
    fit_max_memory_bytes: int = Field(
        0, ge=0, description="A fit whose estimated peak memory exceeds this is refused (422) "
        "before it is queued; 0 = what admission allows on the largest worker "
        "(MATACQ_ADMISSION_MEMORY_FRACTION of its memory limit).")
    fit_max_package_bytes: int = Field(
        1 * GiB, ge=1, description="A fit whose estimated package (the material's arrays) "
        "exceeds this is refused (422) before it is queued.")
    host: str = Field("127.0.0.1", description="Address the HTTP server binds.")
    port: int = Field(8000, ge=1, le=65535, description="Port the HTTP server binds.")
    max_upload_bytes: int = Field(
        64 * GiB, ge=1, description="Largest single file a capture may declare or upload."
    )
    max_capture_bytes: int = Field(512 * GiB, ge=1, description="Largest total size of one capture.")
    max_manifest_bytes: int = Field(16 << 20, ge=1024, description="Largest manifest or rig calibration body.")
    max_archive_entries: int = Field(100_000, ge=1, description="Most entries one archive upload may hold.")
    max_archive_ratio: float = Field(
        200.0, gt=1, description="Largest uncompressed/compressed ratio (bomb guard): of each zip entry, and of a compressed tar stream so far, headers and skipped entries included."
    )
    job_max_attempts: int = Field(3, ge=1, le=100, description="Default attempts of a job before it fails.")
    job_retry_backoff_s: float = Field(2.0, ge=0, description="Backoff before retry n is n × this.")
    job_heartbeat_s: float = Field(2.0, gt=0, description="How often a running job renews its lease.")
    job_lease_timeout_s: float = Field(
        20.0, gt=0, description="A running job whose lease is older than this is presumed lost."
    )
    runner_poll_s: float = Field(0.5, gt=0, description="How often the runner looks for runnable jobs.")
    progress_interval_s: float = Field(
        0.5, ge=0, description="Least time between two progress writes of one job."
    )
    job_modules: str = Field(
        "",
        description="Comma-separated extra Python modules that register job kinds "
        "(imported by the runner and by every worker).",
    )
    colmap_threads: int = Field(1, ge=1, le=256, description=(
        "Threads of pycolmap and Open3D per register job; 1 is reproducible (more threads "
        "change the SfM points, hence the mesh, run to run)."))
    ssf_backend: Literal["numba", "numpy"] = Field(
        "numba", description="Kernels of SSF fits: numba (fast) or numpy (the reference).")
    ssf_threads: int = Field(0, ge=0, le=256, description="Threads of one SSF pass; 0 = the worker's threads.")
    fit_warn_rel_rms: float = Field(
        0.25, gt=0, description="A fit whose held-out relative RMS (median over held-out images) "
        "exceeds this gets a warning in its report.")
    health_min_free_bytes: int = Field(
        1 * GiB, ge=0, description="/healthz reports `degraded` when the data dir's file system "
        "has less free space than this.")
    gc_interval_s: float = Field(
        3600.0, ge=0, description="How often the service collects garbage (outputs of failed, "
        "superseded or deleted work); 0 = only when a capture is deleted.")
    gc_grace_s: float = Field(
        3600.0, ge=0, description="Blobs and folders younger than this are never collected.")
    admin_token: str = Field(
        "", description="If set, an admin API token with this value is ensured at start-up."
    )
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="Log level.")

    @field_validator("dask_scheduler")
    @classmethod
    def _scheduler(cls, v: str) -> str:
        if v and "://" not in v:
            raise ValueError("must look like tcp://host:port (or be empty for a LocalCluster)")
        return v

    @field_validator("dask_memory_limit")
    @classmethod
    def _memory_limit(cls, v: str) -> str:
        from dask.utils import parse_bytes

        v = v.strip()
        if v != "auto":
            try:
                if parse_bytes(v) <= 0:
                    raise ValueError
            except (ValueError, TypeError):
                raise ValueError("must be auto, a byte count or a size such as 8GiB") from None
        return v

    @field_validator("database_url")
    @classmethod
    def _db(cls, v: str) -> str:
        if v and not (v.startswith("sqlite") or v.startswith("postgresql")):
            raise ValueError("only sqlite:/// and postgresql+psycopg:// URLs are supported")
        if v.startswith("postgresql://"):
            v = "postgresql+psycopg://" + v[len("postgresql://") :]
        return v

    @model_validator(mode="after")
    def _lease(self) -> Settings:
        if self.job_lease_timeout_s <= 2 * self.job_heartbeat_s:
            raise ValueError(
                "MATACQ_JOB_LEASE_TIMEOUT_S must be more than twice MATACQ_JOB_HEARTBEAT_S"
            )
        return self

    @cached_property
    def db_url(self) -> str:
        return self.database_url or sqlite_url(self.data_dir)

    @property
    def blob_dir(self) -> Path:
        return self.data_dir / "blobs"

    @property
    def upload_dir(self) -> Path:
        return self.data_dir / "uploads"

    @property
    def extra_job_modules(self) -> list[str]:
        return [m.strip() for m in self.job_modules.split(",") if m.strip()]


def load_settings(**overrides: object) -> Settings:
    """Settings from the environment; bad values exit with a message naming the variable."""
    try:
        return Settings(**overrides)  # type: ignore[arg-type]
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = err.get("loc") or ()
            name = f"MATACQ_{str(loc[0]).upper()}" if loc else "settings"
            lines.append(f"  {name}: {err['msg']} (got {err.get('input')!r})")
        raise SettingsError("invalid matacq settings:\n" + "\n".join(lines)) from None
