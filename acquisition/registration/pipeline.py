"""The ``register`` job's core: a committed capture → cameras in the rig frame, a mesh with a
UV atlas, the texel map and a JSON report. Pure: files come in through ``files`` (capture
path → local path), results go out as a :class:`Registration`; :func:`write_outputs` writes
them as :class:`~acquisition.registration.outputs.RegistrationOutputs` (which also reads
them back for extraction).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from acquisition.camera import intrinsics, opencv_distortion
from acquisition.jsonable import jsonable
from acquisition.manifest import ResolvedCapture
from acquisition.o3dtensor import tensor
from acquisition.registration import geometry as geo
from acquisition.registration import resume
from acquisition.registration.atlas import atlas_coverage, texel_map, uv_atlas
from acquisition.registration.errors import RegistrationError
from acquisition.registration.images import FileMap, ViewImage, load_view_images
from acquisition.registration.model import SparseModel
from acquisition.registration.mvs import MvsOptions, hull_mvs_mesh
from acquisition.registration.options import RegistrationOptions
from acquisition.registration.outputs import CameraResult, RegistrationOutputs
from acquisition.registration.resume import RegistrationCheckpoint
from acquisition.registration.sfm import load_colmap_model, run_sfm, triangulate_known
from acquisition.registration.similarity import known_centres, to_rig_frame
from acquisition.registration.texel_size import (
    CAP_MARGIN,
    MAX_ATLAS,
    TexelCapFn,
    refit_side,
    texel_budget,
)
from acquisition.registration.timing import Timer
from acquisition.texels import TexelMap

F64 = NDArray[np.float64]
Progress = Callable[[float, str], None]
REPORT_FORMAT = "matacq.registration/1"
#: A surface point within this fraction of the object size of an MVS point is supported.
STEREO_SUPPORT = 0.01


@dataclass
class Registration:
    cameras: dict[str, CameraResult]
    mesh: geo.Mesh  # with triangle_uvs
    texels: TexelMap
    points: F64  # (N,3) sparse points in the rig frame
    report: dict[str, Any] = field(default_factory=dict)


def _noop(_f: float, _s: str) -> None:
    return None


def register(capture: ResolvedCapture, files: FileMap,
             options: RegistrationOptions | None = None,
             progress: Progress | None = None, *, workdir: str | Path | None = None,
             checkpoint: RegistrationCheckpoint | None = None,
             texel_cap: TexelCapFn | None = None) -> Registration:
    """Register ``capture``: cameras, mesh, UV atlas and texel map in the rig frame.

    ``files`` maps a capture-relative path to a readable local file (suffix preserved);
    ``progress(fraction, stage)`` is called from 0 to 1. Expected failures raise
    :class:`RegistrationError`; ``workdir`` keeps pycolmap's database and models (default: a
    temporary folder removed afterwards). With ``checkpoint``, the poses are saved once
    known and the mesh once built, and what it holds already is not computed again
    (:mod:`acquisition.registration.resume`). ``texel_cap`` bounds an automatic texel count
    by what the fits to come can hold (:mod:`acquisition.registration.texel_size`).
    """
    opts = options or RegistrationOptions()
    opts.check()
    prog = progress or _noop
    if workdir is not None:
        Path(workdir).mkdir(parents=True, exist_ok=True)
        return _register(capture, files, opts, prog, Path(workdir), checkpoint, texel_cap)
    with tempfile.TemporaryDirectory(prefix="matacq-register-") as tmp:
        return _register(capture, files, opts, prog, Path(tmp), checkpoint, texel_cap)


def _pose_strategy(capture: ResolvedCapture) -> str:
    if capture.colmap_sparse:
        return "colmap_model"
    kinds = {v.pose for v in capture.views.values()}
    if kinds == {"known"}:
        return "known"
    return "sfm"


def _register(capture: ResolvedCapture, files: FileMap, opts: RegistrationOptions,
              progress: Progress, work: Path,
              checkpoint: RegistrationCheckpoint | None = None,
              texel_cap: TexelCapFn | None = None) -> Registration:
    timer = Timer()
    warnings: list[str] = []
    views = sorted(capture.views)
    n = len(views)
    strategy = _pose_strategy(capture)
    if n < opts.min_views and strategy == "sfm":
        raise RegistrationError(
            f"too few views: the capture has {n} view(s) and structure from motion needs at "
            f"least {opts.min_views} overlapping views (about 15–20° apart); shoot more views "
            "or give the view poses in the manifest", reason="too_few_views", stage="input",
            details={"views": n, "min_views": opts.min_views})
    progress(0.0, "reading registration images")
    with timer.stage("images"):
        images = load_view_images(capture, views, files, opts.masks, opts.mask_threshold)
    empty = [v for v, im in images.items() if not im.mask.any()]
    if empty:
        warnings.append(f"no object found against the background in views {empty[:8]}")

    # ---- poses (checkpointed: a retried job does not run structure from motion again)
    key = resume.fingerprint(capture, opts)
    saved = checkpoint.load(key) if checkpoint is not None else None
    alignment: dict[str, Any]
    if saved is not None:
        progress(0.6, "poses from the checkpoint")
        model, alignment = resume.poses_from_arrays(saved)
    elif strategy == "known":
        if opts.triangulate_known or opts.refine_intrinsics:
            model = triangulate_known(capture, images, work, opts, timer, progress)
        else:
            model = SparseModel("rig", "known_poses",
                                {v: np.asarray(capture.views[v].cam_from_world) for v in views},
                                {}, np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.int64))
        alignment = {"method": "known_poses", "scale": 1.0}
    else:
        if strategy == "colmap_model":
            with timer.stage("mapping"), timer.lib():
                model = load_colmap_model(capture, files, work)
        else:
            model = run_sfm(capture, images, work, opts, timer, progress)
        progress(0.6, "similarity transform to the rig frame")
        with timer.stage("similarity"):
            model, alignment = to_rig_frame(model, capture, images)
    poses = resume.poses_to_arrays(model, alignment) if checkpoint is not None else {}
    if saved is None and checkpoint is not None:
        checkpoint.save(key, poses)
    warnings += model.warnings

    # ---- cameras
    cameras: dict[str, CameraResult] = {}
    for v in views:
        s = capture.sensor_of(v)
        mname, params = model.intrinsics.get(s.id, (s.model, s.params))
        k, dist = intrinsics(mname, params), opencv_distortion(mname, params)
        pose = model.cam_from_world.get(v)
        src = "none" if pose is None else (
            "manifest" if model.source == "known_poses" else model.source)
        cameras[v] = CameraResult(v, s.id, mname, np.asarray(params), k, dist, s.width,
                                  s.height, pose, pose is not None, src)
    cams = {v: geo.Camera(K=c.K, distortion=c.distortion, cam_from_world=c.cam_from_world,
                          width=c.width, height=c.height)
            for v, c in cameras.items() if c.cam_from_world is not None}

    # ---- geometry
    progress(0.62, "meshing")
    mode = opts.geometry
    if mode == "auto":
        mode = ("scan" if capture.geometry is not None
                else capture.profile.default_geometry)
    geometry_info: dict[str, Any] = {"method": mode}
    pts = geo.good_points(model)
    stereo: NDArray[np.float64] | None = None
    meshed = resume.mesh_from_arrays(saved) if saved is not None else None
    with timer.stage("meshing"):
        if meshed is not None:  # checkpointed after meshing: not computed again
            mesh, stereo, geometry_info = meshed
            progress(0.78, "mesh from the checkpoint")
        elif mode == "scan":
            if capture.geometry is None:
                raise RegistrationError("geometry='scan' but the capture has no uploaded scan",
                                        reason="bad_params", stage="meshing")
            with timer.lib():
                scan = geo.load_scan(files(capture.geometry.file))
            if capture.geometry.frame == "rig":
                geometry_info["frame"] = "rig (declared)"
            else:
                rims = geo.rim_samples(cams, images, model, opts.hull_resolution)
                with timer.lib():
                    rig_from_scan, info = geo.align_scan(scan, pts, opts.seed, opts.threads,
                                                         hull_points=rims)
                    scan = geo.transform_mesh(scan, rig_from_scan)
                geometry_info.update(info)
                geometry_info["rig_from_scan"] = rig_from_scan.tolist()
            mesh = geo.Mesh.from_legacy(scan)
            if pts.shape[0]:
                with timer.lib():
                    d = np.abs(mesh.scene().compute_distance(
                        tensor(pts.astype(np.float32))).numpy())
                geometry_info["points_to_scan_m"] = {"mean": float(d.mean()),
                                                     "median": float(np.median(d))}
        elif mode == "hull" and opts.mvs:
            mesh, stereo, info = hull_mvs_mesh(
                cams, images, model, opts.hull_resolution, opts.poisson_depth, opts.threads,
                timer, MvsOptions(stride=opts.mvs_stride, min_ncc=opts.mvs_min_ncc,
                                  slanted=opts.mvs_slanted, threads=opts.threads),
                opts.hull_outvoted,
                lambda k, n: progress(0.62 + 0.15 * k / max(n, 1), f"stereo: {k}/{n} views"))
            geometry_info.update(info)
        elif mode == "hull":
            mesh, info = geo.hull_mesh(cams, images, model, opts.hull_resolution,
                                       opts.poisson_depth, opts.threads, timer,
                                       opts.hull_outvoted)
            geometry_info.update(info)
        elif mode == "poisson":
            with timer.lib():
                mesh, info = geo.points_mesh(model, cams, opts.poisson_depth, opts.threads,
                                             opts.poisson_density_quantile)
            geometry_info.update(info)
        else:
            with timer.lib():
                mesh, info = geo.plane_mesh(model, cams, images, opts.seed)
            geometry_info.update(info)
        if mode != "plane" and meshed is None:
            with timer.lib():
                mesh = geo.simplify(mesh, opts.target_triangles)
    if meshed is None and checkpoint is not None:
        checkpoint.save(key, {**poses, **resume.mesh_to_arrays(mesh, stereo, geometry_info)})
    progress(0.8, "UV atlas")

    # ---- atlas and texels
    with timer.stage("atlas"):
        budget = _texel_budget(capture, mesh, cams, opts, texel_cap)
        side = opts.atlas_resolution or int(budget["atlas_resolution"])
        if mode == "plane":
            assert mesh.triangle_uvs is not None
            w_m, h_m = geometry_info["rectangle_m"]

            def plane_res(side: int) -> tuple[int, int]:
                return (max(1, round(side * h_m / w_m)), side)

            if not opts.atlas_resolution:  # the rectangle fills its atlas
                side = refit_side(budget["texels"], plane_res(side)[0] * side, side)
            res: tuple[int, int] = plane_res(side)
            atlas_info: dict[str, Any] = {"method": "plane"}
        else:
            with timer.lib():
                mesh, atlas_info, fitted = _fitting_atlas(mesh, side, opts)
            grown = fitted != side
            side = fitted
            res = (side, side)
    progress(0.92, "texel map")
    cap = _applied_cap(budget)
    with timer.stage("texels"):
        with timer.lib():
            texels = texel_map(mesh, res)
            if not opts.atlas_resolution and mode != "plane" and not grown:
                # the charts' real fill is known now: one correction to the texel target
                again = refit_side(budget["texels"], len(texels), side)
                if abs(again - side) > 0.1 * side:
                    res = (again, again)
                    texels = texel_map(mesh, res)
            for _ in range(3):  # a memory cap is a bound, not a target: shrink until under it
                if (cap is None or len(texels) <= cap or opts.atlas_resolution
                        or mode == "plane" or grown):
                    break
                smaller = min(refit_side(int(CAP_MARGIN * cap), len(texels), res[0]),
                              res[0] - 8)
                res = (smaller, smaller)
                texels = texel_map(mesh, res)
    if cap is not None and len(texels) > cap:
        warnings.append(f"{len(texels)} texels, more than the {cap} the queued fits can hold "
                        f"({budget['texel_cap']['reason']}): those fits will be refused")
    elif budget.get("texel_cap") and not budget["texel_cap"]["applied"]:
        warnings.append(f"the queued fits can hold only {budget['texel_cap']['texels']} "
                        f"texels ({budget['texel_cap']['reason']}), too few for a useful "
                        "material: the texel size was not capped and those fits will be "
                        "refused; ask for smaller fits")
    atlas_info.update({"resolution": list(res), "automatic": not opts.atlas_resolution,
                       "texels": len(texels),
                       "fill": len(texels) / float(res[0] * res[1]), **budget})
    progress(0.96, "report")
    with timer.stage("report"):
        size = mesh.size
        with timer.lib():
            coverage = geo.view_coverage(mesh, cams)
            support = geo.supported_fraction(mesh, cams, images, pts, opts.support_radius * size,
                                             use_rims=mode in ("hull", "plane"),
                                             stereo=stereo,
                                             stereo_radius=STEREO_SUPPORT * size)
    if mode in ("hull", "poisson") and support["total"] < 0.8:
        warnings.append(f"only {support['total']:.0%} of the surface is supported by data "
                        "(SfM points, stereo or silhouettes); the rest is interpolated")
    unseen = [v for v, c in coverage.items() if c == 0.0]
    if unseen:
        warnings.append(f"views that see none of the mesh: {unseen[:8]}")
    report = _report(capture, model, cameras, mesh, texels, alignment, geometry_info,
                     atlas_info, coverage, support, timer, warnings, opts, images)
    progress(1.0, "done")
    return Registration(cameras=cameras, mesh=mesh, texels=texels, points=model.points,
                        report=report)


def _fitting_atlas(mesh: geo.Mesh, side: int, opts: RegistrationOptions
                   ) -> tuple[geo.Mesh, dict[str, Any], int]:
    """The UV atlas at ``side``; for the automatic chart atlas, at a doubled side until its
    charts fit (large texels on a mesh of many charts: every chart needs a few texels and
    its gutter), which the report states (``grown_from``). The atlas side it used is
    returned: the texel refit does not shrink it again."""
    start = side
    while True:
        try:
            mesh_uv, info = uv_atlas(mesh, side, opts.atlas_partitions, opts.atlas_gutter,
                                     opts.threads, opts.atlas_method)
        except RegistrationError:
            if opts.atlas_resolution or opts.atlas_method != "charts" or side >= MAX_ATLAS:
                raise
            side = min(2 * side, MAX_ATLAS)
            continue
        if side != start:
            info["grown_from"] = start
        return mesh_uv, info, side


def _applied_cap(budget: dict[str, Any]) -> int | None:
    """The texel count a memory cap bounds this registration to (None: no cap applied)."""
    cap = budget.get("texel_cap")
    return int(cap["texels"]) if cap and cap["applied"] else None


def _texel_budget(capture: ResolvedCapture, mesh: geo.Mesh, cams: dict[str, geo.Camera],
                  opts: RegistrationOptions, texel_cap: TexelCapFn | None = None
                  ) -> dict[str, Any]:
    """The automatic atlas side and the samples per texel to expect (``texel_size``)."""
    shots = []
    for im in capture.images:
        view = capture.views.get(im.view)
        cam = cams.get(im.view)
        if view is None or cam is None:
            continue
        pos = capture.lights[im.light].position_for(cam.cam_from_world)
        if pos is not None:
            shots.append((im.view, pos))
    return texel_budget(mesh.vertices, mesh.triangles, cams, shots,
                        texel_footprint=opts.texel_footprint,
                        target_observations=opts.target_observations_per_texel,
                        texel_cap=texel_cap, seed=opts.seed)


def _report(capture: ResolvedCapture, model: SparseModel, cameras: dict[str, CameraResult],
            mesh: geo.Mesh, texels: TexelMap, alignment: dict[str, Any],
            geometry_info: dict[str, Any], atlas_info: dict[str, Any],
            coverage: dict[str, float], support: dict[str, float], timer: Timer,
            warnings: list[str], opts: RegistrationOptions,
            images: dict[str, ViewImage]) -> dict[str, Any]:
    n_reg = sum(c.registered for c in cameras.values())
    known = known_centres(capture)
    residuals = None
    if model.source != "known_poses" and known:
        res = [float(np.linalg.norm(-c.cam_from_world[:, :3].T @ c.cam_from_world[:, 3]
                                    - known[v]))
               for v, c in cameras.items() if c.cam_from_world is not None and v in known]
        if res:
            residuals = {"mean_m": float(np.mean(res)), "max_m": float(np.max(res))}
    return jsonable({
        "format": REPORT_FORMAT,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "rig": capture.kind,
        "poses": model.source,
        "views": {"registered": n_reg, "total": len(cameras),
                  "not_registered": sorted(v for v, c in cameras.items() if not c.registered)},
        "reprojection_error_px": {"mean": model.mean_reprojection_error,
                                  "median": model.median_reprojection_error},
        "points3D": int(model.points.shape[0]),
        "keypoints": model.keypoints,
        "sfm_attempts": model.attempts,
        "alignment": {**alignment, "camera_centre_residuals": residuals},
        "geometry": geometry_info,
        "mesh": {"vertices": int(mesh.vertices.shape[0]),
                 "triangles": int(mesh.triangles.shape[0]),
                 "area_m2": float(mesh.triangle_areas.sum()), "size_m": mesh.size},
        "atlas": {**atlas_info, "resolution": list(texels.resolution), "texels": len(texels),
                  "coverage": atlas_coverage(mesh, texels)},
        "coverage": coverage,
        "supported_fraction": support,
        "registration_images": {v: im.file for v, im in images.items()},
        "timings_s": timer.summary(),
        "options": opts.to_params(),
        "warnings": warnings,
    })


# ============================================================================ outputs


def write_outputs(reg: Registration, out_dir: str | Path) -> RegistrationOutputs:
    """Write ``mesh.ply``, ``texels.zarr``, ``report.json``, ``cameras.json`` and
    ``points.ply`` (the sparse points) into ``out_dir``; returns where they are."""
    return RegistrationOutputs.write(reg, out_dir)
