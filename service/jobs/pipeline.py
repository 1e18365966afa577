"""The ``register`` and ``extract`` jobs: a committed capture → mesh + texel map → samples.

Each is a thin shell: load the capture and its parents' outputs, call the pure
pipeline in ``acquisition``, publish the outputs. Expected failures
(:class:`RegistrationError`, bad options) become failed jobs with the reason a
rig operator can act on; progress and cancellation go through the job context.
"""

from __future__ import annotations

import io
import json
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from acquisition.manifest import ManifestError, ResolvedCapture, resolve
from service.jobs import JobContext, JobInputError, job_kind
from service.jobs.files import capture_files, load_capture

if TYPE_CHECKING:
    from acquisition.extract_resume import ExtractedBatch
    from acquisition.registration import Registered

# acquisition.registration (pycolmap, Open3D) and acquisition.extract (cv2) are imported
# inside the jobs: the API process loads this module but never runs them.

#: The extract job's output (a sample store), read by the fit jobs.
SAMPLES = "samples.zarr"
#: Its report (``ExtractReport.to_dict()``).
REPORT = "report.json"


def _resolved(ctx: JobContext) -> tuple[Any, ResolvedCapture, Any]:
    cap, manifest, rig = load_capture(ctx)
    try:
        return cap, resolve(manifest, rig), capture_files(ctx, cap)
    except ManifestError as exc:
        raise JobInputError(str(exc)) from None


def _progress(ctx: JobContext, lo: float, hi: float) -> Any:
    """A progress callback for library code: writes progress and raises JobCancelled when
    the job was cancelled, so the library stops at its next chunk. Callbacks that C++
    calls (pycolmap's) hold the exception and raise it when the native call returns."""

    def report(fraction: float, stage: str) -> None:
        ctx.progress(lo + (hi - lo) * min(max(fraction, 0.0), 1.0), stage)

    return report


@job_kind("register")
def register_job(ctx: JobContext) -> dict[str, object]:
    from acquisition.registration import (
        RegistrationError,
        RegistrationOptions,
        RegistrationOutputs,
        outputs,
        register,
    )
    from service.jobs.resources import Limits
    from service.jobs.texel_cap import texel_cap

    _cap, capture, files = _resolved(ctx)
    try:
        opts = RegistrationOptions.from_params({"threads": ctx.cfg.colmap_threads, **ctx.params})
        cap = texel_cap(ctx.db, ctx.job_id,
                        Limits(colmap_threads=ctx.cfg.colmap_threads,
                               ssf_threads=ctx.cfg.ssf_threads), ctx.cfg.fit_memory_bytes)
        reg = register(capture, files.local, opts, _progress(ctx, 0.0, 0.95),
                       workdir=ctx.attempt_dir("colmap"), checkpoint=JobCheckpoint(ctx, "register"),
                       texel_cap=cap)
    except RegistrationError as exc:
        raise JobInputError(str(exc)) from None
    finally:
        files.cleanup()
    ctx.check()
    ctx.progress(0.96, "writing outputs", force=True)
    out = RegistrationOutputs.write(reg, ctx.attempt_dir("registration"))
    assert out.points is not None and out.report is not None
    ctx.put_artifact(outputs.MESH, out.mesh, media_type="application/x-ply")
    ctx.put_artifact(outputs.CAMERAS, out.cameras, media_type="application/json")
    ctx.put_artifact(outputs.POINTS, out.points, media_type="application/x-ply")
    ctx.put_artifact(outputs.REPORT, out.report, media_type="application/json")
    ctx.put_tree(outputs.TEXELS, out.texels, meta={"texels": len(reg.texels),
                                                  "resolution": list(reg.texels.resolution)})
    r = reg.report
    return {"views": r["views"], "poses": r["poses"],
            "reprojection_error_px": r["reprojection_error_px"], "points3D": r["points3D"],
            "mesh": r["mesh"], "atlas_coverage": r["atlas"]["coverage"], "texels": len(reg.texels),
            "warnings": r["warnings"]}


def registered_capture(capture: ResolvedCapture, reg: Registered) -> ResolvedCapture:
    """``capture`` with the registration's poses and refined lenses, restricted to the
    images of registered views; JobInputError if none was registered or the outputs do
    not fit the capture."""
    from acquisition.extract import with_cameras

    poses = reg.poses
    if not poses:
        raise JobInputError("no view was registered: nothing to extract")
    try:
        cap = with_cameras(capture, poses, reg.sensors)
    except ValueError as exc:
        raise JobInputError(f"the registration does not fit the capture: {exc}") from None
    return replace(cap, images=[im for im in cap.images if im.view in poses])


@job_kind("extract")
def extract_job(ctx: JobContext) -> dict[str, object]:
    from acquisition.extract import ExtractOptions, extract
    from acquisition.registration import RegistrationOutputs, outputs

    arts = ctx.parent_artifacts(outputs.TEXELS)
    try:
        opts = ExtractOptions.from_params(ctx.params)
        reg = RegistrationOutputs(mesh=ctx.blob_path(arts[outputs.MESH]),
                                  cameras=ctx.blob_path(arts[outputs.CAMERAS]),
                                  texels=ctx.tree_path(arts[outputs.TEXELS])).read()
    except ValueError as exc:
        raise JobInputError(str(exc)) from None
    _cap, capture, files = _resolved(ctx)
    out = ctx.attempt_dir("extract") / SAMPLES
    batches = JobBatches(ctx)
    try:
        report = extract(registered_capture(capture, reg), reg.texels, reg.mesh.vertices,
                         reg.mesh.triangles, files.local, out, opts, _progress(ctx, 0.0, 0.97),
                         checkpoint=batches)
    finally:
        files.cleanup()
    ctx.check()
    batches.discard()  # the store is whole: its batches would only double its disk use
    summary = report.to_dict()
    ctx.put_tree(SAMPLES, out, meta={"texels": len(reg.texels)})
    ctx.put_artifact(REPORT, json.dumps(summary, indent=1).encode(),
                     media_type="application/json")
    keep = ("n_samples", "n_weighted", "n_texels", "n_images", "n_candidates", "masked",
            "holdout_images", "warnings")
    return {k: summary[k] for k in keep} | {"dense": summary["dense"] is not None}


class JobCheckpoint:
    """A stage's checkpoint kept as the job's own (``ctx.save_checkpoint``), tagged with the
    stage and the fingerprint it is valid for; the registration's
    :class:`~acquisition.registration.resume.RegistrationCheckpoint`."""

    def __init__(self, ctx: JobContext, stage: str) -> None:
        self.ctx, self.stage = ctx, stage

    def load(self, fingerprint: str) -> dict[str, np.ndarray] | None:
        saved = self.ctx.load_checkpoint()
        if (saved is None or str(saved.get("stage", "")) != self.stage
                or str(saved.get("fingerprint", "")) != fingerprint):
            return None
        return {k: v for k, v in saved.items() if k not in ("stage", "fingerprint")}

    def save(self, fingerprint: str, arrays: dict[str, np.ndarray]) -> None:
        self.ctx.save_checkpoint({**arrays, "stage": np.array(self.stage),
                                  "fingerprint": np.array(fingerprint)})


class JobBatches:
    """The extract job's :class:`~acquisition.extract_resume.BatchCheckpoint`: each batch
    is a blob (its columns and state in one ``.npz``), and the job's checkpoint
    (:class:`JobCheckpoint`) lists the blobs saved so far, so the next attempt of the job
    appends them instead of extracting those shots again."""

    def __init__(self, ctx: JobContext) -> None:
        self.ctx = ctx
        self.index = JobCheckpoint(ctx, "extract")
        self.blobs: list[str] = []

    def load(self, fingerprint: str) -> list[dict[str, Any]]:
        saved = self.index.load(fingerprint)
        states: list[dict[str, Any]] = []
        for sha in (str(x) for x in (saved or {}).get("batches", [])):
            if not self.ctx.blobs.exists(sha):  # a batch lost: extract from there on
                break
            with self.ctx.blobs.open(sha) as f, np.load(f, allow_pickle=False) as z:
                states.append(json.loads(z["state"].tobytes().decode()))  # not the columns
            self.blobs.append(sha)
        return states

    def columns(self, index: int) -> dict[str, np.ndarray]:
        from acquisition.extract_resume import COLUMNS

        with self.ctx.blobs.open(self.blobs[index]) as f, np.load(f, allow_pickle=False) as z:
            return {k: z[k] for k in COLUMNS}

    def save(self, fingerprint: str, batch: ExtractedBatch) -> None:
        from acquisition.jsonable import jsonable

        buf = io.BytesIO()
        state = np.frombuffer(json.dumps(jsonable(batch.state)).encode(), dtype=np.uint8)
        np.savez(buf, allow_pickle=False, state=state, **batch.columns)
        self.blobs = [*self.blobs[:batch.index], self.ctx.blobs.put_bytes(buf.getvalue()).sha256]
        self.index.save(fingerprint, {"batches": np.array(self.blobs)})

    def discard(self) -> None:
        """Delete the batch blobs (a later attempt finding them gone extracts again)."""
        for sha in self.blobs:
            self.ctx.blobs.delete(sha)
        self.blobs = []
