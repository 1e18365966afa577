"""What a running job sees: its row, storage, progress, artifacts, checkpoints."""

from __future__ import annotations

import datetime as dt
import io
import os
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict

import numpy as np

from service.jobs.errors import JobCancelled, JobInputError
from storage import jobs as jobrepo
from storage.blobs import BlobNotFound, BlobStore, FileBlobStore, artifact_tree
from storage.db import Database
from storage.jobs import ArtifactRef
from storage.models import Job

#: media type of a tree artifact (:meth:`JobContext.put_tree`): a folder in the blob store
TREE = "application/x-directory"

if TYPE_CHECKING:
    from collections.abc import Iterable

    from distributed import Client


@dataclass(frozen=True)
class WorkerConfig:
    """What a worker needs to run jobs; sent with every task so workers need no env."""

    database_url: str
    data_dir: str
    heartbeat_s: float
    progress_interval_s: float
    retry_backoff_s: float
    job_modules: tuple[str, ...] = ()
    colmap_threads: int = 1
    ssf_backend: str = "numba"
    ssf_threads: int = 0
    fit_warn_rel_rms: float = 0.25
    #: The memory a fit may use (0: no limit): the register job caps an automatic texel
    #: count by what the queued fits can hold in it (``service/jobs/texel_cap.py``).
    fit_memory_bytes: int = 0

    def to_dict(self) -> dict[str, object]:
        """Plain values (a list for the modules), for a Dask task's arguments."""
        return {**self.__dict__, "job_modules": list(self.job_modules)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> WorkerConfig:
        return cls(**{**d, "job_modules": tuple(d.get("job_modules", ()))})


#: One output of a parent job, as :meth:`JobContext.parent_outputs` lists it: where its
#: bytes are (the storage layer's one type for that).
ParentArtifact = ArtifactRef


class ParentOutput(TypedDict):
    """A parent job's result and outputs (by artifact name)."""

    id: str
    kind: str
    result: Mapping[str, object] | None
    artifacts: dict[str, ParentArtifact]
    created_at: dt.datetime


def worker_threads() -> int:
    """The threads this process was given: the Dask worker's, else the CPUs it may use."""
    try:
        from distributed import get_worker

        return int(get_worker().state.nthreads)
    except (ImportError, ValueError, AttributeError):
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


class JobContext:
    def __init__(self, job: Job, attempt: int, cfg: WorkerConfig, db: Database, worker: str,
                 threads: int | None = None) -> None:
        self.job_id = job.id
        self.kind = job.kind
        self.params: dict[str, Any] = dict(job.params or {})
        self.inputs: dict[str, Any] = dict(job.inputs or {})
        self.capture_id = job.capture_id
        self.attempt = attempt
        self.worker = worker
        #: threads this job may use (BLAS/OpenMP are pinned to it by the worker)
        self.threads = threads or worker_threads()
        self.cfg = cfg
        self.db = db
        self.data_dir = Path(cfg.data_dir)
        self.blobs: BlobStore = FileBlobStore(self.data_dir / "blobs")
        self._checkpoint_sha = job.checkpoint
        self._artifacts: dict[str, jobrepo.ArtifactSpec] = {}
        self._last_write = 0.0
        self._stop = threading.Event()
        self.cancel_requested = False
        self.lease_lost = False
        self._hb = threading.Thread(target=self._heartbeat, name=f"hb-{job.id}", daemon=True)

    # -- lease -----------------------------------------------------------------------
    def start(self) -> None:
        self._hb.start()

    def stop(self) -> None:
        self._stop.set()
        if self._hb.is_alive():
            self._hb.join(timeout=5)

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.cfg.heartbeat_s):
            try:
                held, cancel = jobrepo.heartbeat(self.db, self.job_id, self.attempt)
            except Exception:  # a DB hiccup: try again next beat
                continue
            self.lease_lost = not held
            self.cancel_requested = self.cancel_requested or cancel
            if not held:
                return

    # -- progress & cancellation -------------------------------------------------------
    def cancelled(self) -> bool:
        """True once the job was cancelled or this attempt lost its lease.

        Costs no database round trip (the heartbeat thread refreshes the flags every
        ``MATACQ_JOB_HEARTBEAT_S``), so inner loops and kernels' chunk boundaries may poll
        it freely and stop (raise :class:`JobCancelled`, or return early) when it is set."""
        return self.cancel_requested or self.lease_lost

    def check(self) -> None:
        """Raise JobCancelled if the job was cancelled or this attempt lost its lease."""
        if self.lease_lost:
            raise JobCancelled("lease lost: another attempt owns this job")
        if self.cancel_requested:
            raise JobCancelled("cancelled")

    def progress(self, fraction: float, message: str = "", *, force: bool = False) -> None:
        """Report progress (throttled into the database) and check for cancellation."""
        now = time.monotonic()
        if force or now - self._last_write >= self.cfg.progress_interval_s:
            self._last_write = now
            held, cancel = jobrepo.report_progress(
                self.db, self.job_id, self.attempt, fraction, message
            )
            self.lease_lost = self.lease_lost or not held
            self.cancel_requested = self.cancel_requested or cancel
        self.check()

    # -- Dask from inside a job ---------------------------------------------------------
    @contextmanager
    def dask_client(self) -> Iterator[Client | None]:
        """A client of the cluster this job runs on, or None when it runs outside Dask.

        The job's thread secedes from the worker's pool, so that the tasks it submits can
        use the slot, and does **not** rejoin when done: ``rejoin()`` blocks until a slot is
        free, and a job that rejoined after its last inner task waited for whatever
        unrelated job had taken the slot meanwhile before it could publish its result."""
        try:
            from distributed import get_client, get_worker, secede

            get_worker()
        except (ImportError, ValueError):
            yield None
            return
        client = get_client()
        try:
            secede()
        except KeyError:  # already seceded (a second call in the same job)
            pass
        yield client

    # -- outputs -----------------------------------------------------------------------
    def put_artifact(
        self,
        name: str,
        data: bytes | Path | Iterable[bytes],
        *,
        media_type: str = "application/octet-stream",
        meta: Mapping[str, object] | None = None,
    ) -> jobrepo.ArtifactSpec:
        """Store bytes as a blob and stage it as an output published with the result."""
        if isinstance(data, bytes):
            ref = self.blobs.put_bytes(data)
        elif isinstance(data, Path):
            ref = self.blobs.put_stream(_file_chunks(data))
        else:
            ref = self.blobs.put_stream(data)
        spec = jobrepo.ArtifactSpec(name, ref.sha256, ref.size, media_type, dict(meta or {}))
        self._artifacts[name] = spec
        return spec

    def attempt_dir(self, name: str) -> Path:
        """A folder private to this attempt (``jobs/<id>/a<n>/<name>`` under the data dir).

        Outputs too big or too structured for one blob (zarr stores) are written here and
        published with :meth:`put_tree`; a zombie attempt writes only under its own number,
        so it can never touch what a newer attempt staged."""
        d = self.data_dir / "jobs" / self.job_id / f"a{self.attempt}" / name
        d.mkdir(parents=True, exist_ok=True)
        return d

    def put_tree(self, name: str, path: Path, *, meta: Mapping[str, object] | None = None
                 ) -> jobrepo.ArtifactSpec:
        """Move a folder written under :meth:`attempt_dir` into the blob store (named by
        its content hash, :func:`storage.blobs.tree_digest`) and stage it as an output.
        The folder is gone from ``path`` afterwards: read it with :meth:`tree_path`."""
        ref = self.blobs.put_tree(path)
        # meta.path: where the tree is, relative to the data folder, for tools and people
        # (the service itself asks the store: storage.blobs.artifact_tree)
        where = self.blobs.tree_path(ref.sha256).resolve().relative_to(self.data_dir.resolve())
        spec = jobrepo.ArtifactSpec(name, ref.sha256, ref.size, TREE,
                                    {**(meta or {}), "path": where.as_posix()})
        self._artifacts[name] = spec
        return spec

    def tree_path(self, artifact: ParentArtifact) -> Path:
        """The folder of a tree artifact of a parent (see :meth:`parent_outputs`); one
        published before trees moved into the store is where its ``meta.path`` says."""
        try:
            return artifact_tree(self.blobs, self.data_dir, artifact["sha256"], artifact["meta"])
        except BlobNotFound:
            raise JobInputError(f"the folder of {artifact['sha256'][:12]} is gone") from None

    def blob_path(self, artifact: ParentArtifact) -> Path:
        return self.blobs.local_path(artifact["sha256"])

    @property
    def artifacts(self) -> list[jobrepo.ArtifactSpec]:
        return list(self._artifacts.values())

    def parent_outputs(self) -> list[ParentOutput]:
        """Result and artifacts of each parent job, in creation order."""
        with self.db.session() as s:
            parents = jobrepo.parents_of(s, [self.job_id])[self.job_id]
            out: list[ParentOutput] = []
            for pid in parents:
                p = jobrepo.get_job(s, pid)
                arts = {a.name: ParentArtifact(sha256=a.sha256, size=a.size, meta=dict(a.meta))
                        for a in jobrepo.artifacts_of(s, pid)}
                out.append(ParentOutput(id=p.id, kind=p.kind, result=p.result, artifacts=arts,
                                        created_at=p.created_at))
        out.sort(key=lambda d: d["created_at"])
        return out

    def parent_artifacts(self, name: str, hint: str = "") -> dict[str, ParentArtifact]:
        """The outputs of the newest parent that produced ``name`` (a bad-input failure
        naming it when none did)."""
        for parent in reversed(self.parent_outputs()):
            if name in parent["artifacts"]:
                return dict(parent["artifacts"])
        raise JobInputError(hint or f"no parent job produced {name}: run this job after the one "
                            "that does")

    # -- checkpoints -------------------------------------------------------------------
    def save_checkpoint(self, arrays: dict[str, np.ndarray]) -> None:
        buf = io.BytesIO()
        np.savez(buf, allow_pickle=False, **arrays)
        ref = self.blobs.put_bytes(buf.getvalue())
        if jobrepo.set_checkpoint(self.db, self.job_id, self.attempt, ref.sha256):
            self._checkpoint_sha = ref.sha256

    def load_checkpoint(self) -> dict[str, np.ndarray] | None:
        if not self._checkpoint_sha or not self.blobs.exists(self._checkpoint_sha):
            return None
        with self.blobs.open(self._checkpoint_sha) as f, np.load(f, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}


def _file_chunks(path: Path, size: int = 1 << 20) -> Iterable[bytes]:
    with open(path, "rb") as f:
        while chunk := f.read(size):
            yield chunk
