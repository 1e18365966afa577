"""The ``register`` and ``extract`` jobs: a committed capture → mesh + texel map → samples.

Each is a thin shell: load the capture and its parents' outputs, call the pure
pipeline in ``acquisition``, publish the outputs. Expected failures
(:class:`RegistrationError`, bad options) become failed jobs with the reason a
rig operator can act on; progress and cancellation go through the job context.
"""

from __future__ import annotations

import json
from dataclasses import replace
from typing import Any

import numpy as np

from acquisition.manifest import ManifestError, ResolvedCapture, resolve
from service.jobs import JobContext, JobInputError, job_kind
from service.jobs.files import capture_files, load_capture

TEXELS = "texels.zarr"
MESH = "mesh.ply"
CAMERAS = "cameras.json"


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
def register_job(ctx: JobContext) -> dict[str, Any]:
    from acquisition.registration import (
        RegistrationError,
        RegistrationOptions,
        register,
        write_outputs,
    )

    _cap, capture, files = _resolved(ctx)
    try:
        opts = RegistrationOptions.from_params({"threads": ctx.cfg.colmap_threads, **ctx.params})
        reg = register(capture, files.local, opts, _progress(ctx, 0.0, 0.95),
                       workdir=ctx.attempt_dir("colmap"))
    except RegistrationError as exc:
        raise JobInputError(str(exc)) from None
    finally:
        files.cleanup()
    ctx.check()
    ctx.progress(0.96, "writing outputs", force=True)
    paths = write_outputs(reg, ctx.attempt_dir("registration"))
    ctx.put_artifact(MESH, paths["mesh"], media_type="application/x-ply")
    ctx.put_artifact(CAMERAS, paths["cameras"], media_type="application/json")
    ctx.put_artifact("points.ply", paths["points"], media_type="application/x-ply")
    ctx.put_artifact("report.json", paths["report"], media_type="application/json")
    ctx.put_tree(TEXELS, paths["texels"], meta={"texels": len(reg.texels),
                                               "resolution": list(reg.texels.resolution)})
    r = reg.report
    return {"views": r["views"], "poses": r["poses"],
            "reprojection_error_px": r["reprojection_error_px"], "points3D": r["points3D"],
            "mesh": r["mesh"], "atlas_coverage": r["atlas"]["coverage"], "texels": len(reg.texels),
            "warnings": r["warnings"]}


def _registered(ctx: JobContext, capture: ResolvedCapture, arts: dict[str, Any]) -> ResolvedCapture:
    from acquisition.extract import with_cameras

    with open(ctx.blob_path(arts[CAMERAS])) as f:
        cams = json.load(f)["views"]
    poses = {c["view"]: np.asarray(c["cam_from_world"]) for c in cams
             if c["registered"] and c["cam_from_world"] is not None}
    if not poses:
        raise JobInputError("no view was registered: nothing to extract")
    cap = with_cameras(capture, poses)
    return replace(cap, images=[im for im in cap.images if im.view in poses])


@job_kind("extract")
def extract_job(ctx: JobContext) -> dict[str, Any]:
    from acquisition.extract import ExtractOptions, extract
    from acquisition.registration import read_ply
    from acquisition.texels import TexelMap

    _cap, capture, files = _resolved(ctx)
    arts = ctx.parent_artifacts(TEXELS)
    try:
        opts = ExtractOptions.from_params(ctx.params)
    except ValueError as exc:
        raise JobInputError(str(exc)) from None
    capture = _registered(ctx, capture, arts)
    texels = TexelMap.load(ctx.tree_path(arts[TEXELS]))
    mesh = read_ply(ctx.blob_path(arts[MESH]))
    out = ctx.attempt_dir("extract") / "samples.zarr"
    try:
        report = extract(capture, texels, mesh.vertices, mesh.triangles, files.local, out, opts,
                         _progress(ctx, 0.0, 0.97))
    finally:
        files.cleanup()
    ctx.check()
    summary = report.to_dict()
    ctx.put_tree("samples.zarr", out, meta={"texels": len(texels)})
    ctx.put_artifact("report.json", json.dumps(summary, indent=1).encode(),
                     media_type="application/json")
    keep = ("n_samples", "n_weighted", "n_texels", "n_images", "n_candidates", "masked",
            "holdout_images", "warnings")
    return {k: summary[k] for k in keep} | {"dense": summary["dense"] is not None}
