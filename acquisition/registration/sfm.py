"""pycolmap: SIFT extraction, matching, incremental mapping with validation and retries,
triangulation with known poses, and reading an uploaded COLMAP sparse model.

Everything here works in the frame pycolmap produces (arbitrary for SfM, the rig frame for
known poses); :mod:`acquisition.registration.similarity` brings it into the rig frame.
Intrinsics from the manifest are held fixed unless ``refine_intrinsics``.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap
from numpy.typing import NDArray

from acquisition.manifest import ResolvedCapture, camera_model_problem
from acquisition.registration.errors import RegistrationError
from acquisition.registration.images import FileMap, ViewImage
from acquisition.registration.model import SparseModel
from acquisition.registration.options import RegistrationOptions
from acquisition.registration.similarity import centre_agreement
from acquisition.registration.timing import Timer

F64 = NDArray[np.float64]
Progress = Callable[[float, str], None]

pycolmap.logging.minloglevel = 2  # warnings and errors only: INFO lines flood job logs


def _image_name(view: str) -> str:
    return f"{view}.png"


def _write_images(images: dict[str, ViewImage], image_dir: Path) -> None:
    image_dir.mkdir(parents=True, exist_ok=True)
    for v, im in images.items():
        cv2.imwrite(str(image_dir / _image_name(v)), im.grey)


def _extraction(opts: RegistrationOptions, attempt: int) -> pycolmap.FeatureExtractionOptions:
    eo = pycolmap.FeatureExtractionOptions()
    eo.num_threads = opts.threads
    eo.max_image_size = opts.max_image_size
    eo.sift.max_num_features = opts.max_features
    if opts.sift_affine:
        eo.sift.estimate_affine_shape = True
        eo.sift.domain_size_pooling = True
    if attempt >= 1:  # more, weaker features
        eo.sift.peak_threshold = eo.sift.peak_threshold / (2.0 * attempt)
    return eo


def _matching(opts: RegistrationOptions, attempt: int) -> pycolmap.FeatureMatchingOptions:
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = opts.threads
    if attempt >= 1:
        mo.guided_matching = True
    return mo


def _pipeline(opts: RegistrationOptions, attempt: int) -> pycolmap.IncrementalPipelineOptions:
    po = pycolmap.IncrementalPipelineOptions()
    po.num_threads = opts.threads
    po.random_seed = opts.seed + attempt
    po.multiple_models = True
    po.ba_refine_focal_length = opts.refine_intrinsics
    po.ba_refine_principal_point = False
    po.ba_refine_extra_params = opts.refine_intrinsics
    if attempt >= 1:
        po.mapper.init_min_num_inliers = max(30, po.mapper.init_min_num_inliers // (2 * attempt))
        po.mapper.abs_pose_min_num_inliers = max(12, po.mapper.abs_pose_min_num_inliers // 2)
        po.min_num_matches = max(8, po.min_num_matches // 2)
    if attempt >= 2:
        po.mapper.init_min_tri_angle = po.mapper.init_min_tri_angle / 2
        po.mapper.abs_pose_max_error = po.mapper.abs_pose_max_error * 1.5
    return po


def build_database(capture: ResolvedCapture, images: dict[str, ViewImage], work: Path,
                   opts: RegistrationOptions, attempt: int, timer: Timer,
                   progress: Progress, frac: tuple[float, float]) -> tuple[Path, Path]:
    """Extract SIFT (one camera per sensor, intrinsics from the manifest) and match."""
    image_dir = work / "images"
    if not image_dir.exists():
        _write_images(images, image_dir)
    db = work / f"database{attempt}.db"
    db.unlink(missing_ok=True)
    by_sensor: dict[str, list[str]] = {}
    for v in images:
        by_sensor.setdefault(capture.views[v].sensor, []).append(v)
    lo, hi = frac
    with timer.stage("extraction"):
        for sid, views in sorted(by_sensor.items()):
            s = capture.sensors[sid]
            ro = pycolmap.ImageReaderOptions()
            ro.camera_model = s.model
            ro.camera_params = ",".join(repr(float(x)) for x in s.params)
            with timer.lib():
                pycolmap.extract_features(
                    db, image_dir, image_names=[_image_name(v) for v in views],
                    camera_mode=pycolmap.CameraMode.SINGLE, reader_options=ro,
                    extraction_options=_extraction(opts, attempt), device=pycolmap.Device.cpu)
    progress(lo + 0.5 * (hi - lo), "matching features")
    n = len(images)
    mode = opts.matching
    if mode == "auto":
        mode = "exhaustive" if n <= opts.max_exhaustive_views else "sequential"
    with timer.stage("matching"), timer.lib():
        mo = _matching(opts, attempt)
        vo = pycolmap.TwoViewGeometryOptions()
        if mode == "exhaustive":
            pycolmap.match_exhaustive(db, matching_options=mo, verification_options=vo,
                                      device=pycolmap.Device.cpu)
        elif mode == "sequential":
            so = pycolmap.SequentialPairingOptions()
            so.overlap = opts.sequential_overlap
            so.num_threads = opts.threads
            pycolmap.match_sequential(db, matching_options=mo, pairing_options=so,
                                      verification_options=vo, device=pycolmap.Device.cpu)
        else:
            sp = pycolmap.SpatialPairingOptions()
            sp.num_threads = opts.threads
            pycolmap.match_spatial(db, matching_options=mo, pairing_options=sp,
                                   verification_options=vo, device=pycolmap.Device.cpu)
    progress(hi, "features matched")
    return db, image_dir


def keypoint_counts(db: Path) -> dict[str, int]:
    with pycolmap.Database.open(db) as d:
        return {im.name.removesuffix(".png"): int(d.num_keypoints_for_image(im.image_id))
                for im in d.read_all_images()}


def to_model(rec: pycolmap.Reconstruction, frame: str, source: str,
             name_to_view: Callable[[str], str | None],
             camera_to_sensor: dict[int, str]) -> SparseModel:
    poses: dict[str, F64] = {}
    for img in rec.images.values():
        view = name_to_view(img.name)
        if view is not None and img.has_pose:
            poses[view] = np.asarray(img.cam_from_world().matrix(), dtype=np.float64)
    intr = {}
    for cid, cam in rec.cameras.items():
        sid = camera_to_sensor.get(cid)
        if sid is not None:
            intr[sid] = (cam.model.name, np.asarray(cam.params, dtype=np.float64))
    pts = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
    err = np.array([p.error for p in pts], dtype=np.float64)
    tl = np.array([p.track.length() for p in pts], dtype=np.int64)
    return SparseModel(frame=frame, source=source, cam_from_world=poses, intrinsics=intr,
                       points=xyz, point_errors=err, track_lengths=tl)


def _camera_sensors(capture: ResolvedCapture, rec: pycolmap.Reconstruction,
                    name_to_view: Callable[[str], str | None]) -> dict[int, str]:
    out: dict[int, str] = {}
    for img in rec.images.values():
        v = name_to_view(img.name)
        if v is not None:
            out.setdefault(img.camera_id, capture.views[v].sensor)
    return out


def _view_of_png(name: str) -> str | None:
    return name.removesuffix(".png") if name.endswith(".png") else None


def validate(model: SparseModel, capture: ResolvedCapture, n_views: int,
             opts: RegistrationOptions) -> list[str]:
    """Problems of an SfM model, in words (empty = acceptable)."""
    problems = []
    n_reg = len(model.cam_from_world)
    if n_reg < max(3, int(np.ceil(opts.min_registered_fraction * n_views))):
        missing = sorted(set(capture.views) - set(model.cam_from_world))
        problems.append(f"only {n_reg} of {n_views} views registered (need "
                        f"{opts.min_registered_fraction:.0%}); not registered: "
                        f"{', '.join(missing[:12])}{' …' if len(missing) > 12 else ''}")
    if model.points.size and model.mean_reprojection_error > opts.max_reprojection_error_px:
        problems.append(f"mean reprojection error {model.mean_reprojection_error:.2f} px "
                        f"exceeds {opts.max_reprojection_error_px} px")
    agree = centre_agreement(model, capture)
    if agree is not None and agree > opts.max_centre_error:
        problems.append(f"camera centres disagree with the manifest's poses by "
                        f"{agree:.1%} of the camera distance (max {opts.max_centre_error:.0%})")
    return problems


class _MappingProgress:
    """pycolmap's ``next_image_callback`` → ``progress(fraction, stage)``.

    C++ calls it, so it never raises: an exception of ``progress`` (a cancelled job) is
    held, later calls are skipped, and :meth:`reraise` raises it once pycolmap returns."""

    def __init__(self, progress: Progress, start: float, span: float, n: int) -> None:
        self.progress, self.start, self.span, self.n, self.count = progress, start, span, n, 0
        self.error: BaseException | None = None

    def __call__(self) -> None:
        self.count += 1
        if self.error is not None:
            return
        frac = self.start + self.span * min(1.0, self.count / max(self.n, 1))
        try:
            self.progress(frac, f"mapping: {self.count}/{self.n} views")
        except BaseException as exc:  # never into C++
            self.error = exc

    def reraise(self) -> None:
        if self.error is not None:
            raise self.error


def run_sfm(capture: ResolvedCapture, images: dict[str, ViewImage], work: Path,
            opts: RegistrationOptions, timer: Timer, progress: Progress) -> SparseModel:
    """Incremental SfM with validation; retries with other seeds and relaxed settings."""
    n = len(images)
    attempts: list[dict[str, Any]] = []
    best: SparseModel | None = None
    best_problems: list[str] = []
    for attempt in range(opts.retries + 1):
        base = 0.05 + 0.5 * attempt / (opts.retries + 1)
        span = 0.5 / (opts.retries + 1)
        progress(base, f"extracting features (attempt {attempt + 1})")
        db, image_dir = build_database(capture, images, work, opts, attempt, timer, progress,
                                       (base, base + 0.4 * span))
        kp = keypoint_counts(db)
        median_kp = float(np.median(list(kp.values()))) if kp else 0.0
        if median_kp < opts.min_features and attempt == opts.retries:
            raise RegistrationError(
                f"too few features: the registration images have a median of {median_kp:.0f} "
                f"SIFT keypoints (need {opts.min_features}); the object looks weakly textured. "
                "Add texture (spray, a projected pattern or markers near the object), raise the "
                "exposure of the registration images, or give the view poses in the manifest.",
                reason="too_few_features", stage="extraction",
                details={"median_keypoints": median_kp, "keypoints": kp})
        if median_kp < opts.min_features:
            attempts.append({"attempt": attempt, "seed": opts.seed + attempt,
                             "median_keypoints": median_kp, "problems": ["too few features"]})
            continue
        on_image = _MappingProgress(progress, base + 0.4 * span, 0.6 * span, n)

        out = work / f"sparse{attempt}"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        t0 = time.perf_counter()
        pycolmap.set_random_seed(opts.seed + attempt)
        with timer.stage("mapping"), timer.lib():
            recs = pycolmap.incremental_mapping(db, image_dir, out,
                                                options=_pipeline(opts, attempt),
                                                next_image_callback=on_image)
        on_image.reraise()
        record: dict[str, Any] = {"attempt": attempt, "seed": opts.seed + attempt,
                                  "median_keypoints": median_kp, "models": len(recs),
                                  "seconds": round(time.perf_counter() - t0, 3)}
        if not recs:
            record["problems"] = ["no initial image pair could be reconstructed"]
            attempts.append(record)
            if best is None:
                best_problems = record["problems"]
            continue
        rec = max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
        model = to_model(rec, "sfm", "sfm", _view_of_png,
                         _camera_sensors(capture, rec, _view_of_png))
        model.keypoints = kp
        problems = validate(model, capture, n, opts)
        record.update({"registered": len(model.cam_from_world), "points": len(model.points),
                       "mean_reprojection_error_px": model.mean_reprojection_error,
                       "problems": problems})
        attempts.append(record)
        if best is None or len(model.cam_from_world) > len(best.cam_from_world) or (
                not problems and best_problems):
            best, best_problems = model, problems
        if not problems:
            break
    if best is None or best_problems:
        registered_n = len(best.cam_from_world) if best is not None else 0
        detail = "; ".join(best_problems) if best_problems else "no model"
        raise RegistrationError(
            f"structure from motion failed after {len(attempts)} attempt(s): {detail}. "
            "Check that neighbouring views overlap (about 15–20° apart), that the object is "
            "textured and in focus, or give the view poses in the manifest.",
            reason="views_not_registered", stage="mapping",
            details={"registered": registered_n, "views": n, "attempts": attempts})
    best.attempts = attempts
    if len(best.cam_from_world) < n:
        missing = sorted(set(images) - set(best.cam_from_world))
        best.warnings.append(f"{len(missing)} of {n} views did not register: "
                             f"{', '.join(missing[:12])}")
    return best


def _rigid(m: F64) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(rotation=pycolmap.Rotation3d(np.ascontiguousarray(m[:, :3])),
                            translation=np.ascontiguousarray(m[:, 3]))


def triangulate_known(capture: ResolvedCapture, images: dict[str, ViewImage], work: Path,
                      opts: RegistrationOptions, timer: Timer,
                      progress: Progress) -> SparseModel:
    """Points from the known poses (held fixed); intrinsics refined only if asked."""
    db, image_dir = build_database(capture, images, work, opts, 0, timer, progress,
                                   (0.05, 0.4))
    kp = keypoint_counts(db)
    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(db) as d:
        for cam in d.read_all_cameras():
            rec.add_camera_with_trivial_rig(cam)
        for img in d.read_all_images():
            view = _view_of_png(img.name)
            assert view is not None
            pose = capture.views[view].cam_from_world
            assert pose is not None
            new = pycolmap.Image(name=img.name, camera_id=img.camera_id, image_id=img.image_id)
            new.points2D = pycolmap.Point2DList(
                [pycolmap.Point2D(xy) for xy in d.read_keypoints(img.image_id)[:, :2]])
            rec.add_image_with_trivial_frame(new, _rigid(pose))
    out = work / "triangulated"
    out.mkdir(parents=True, exist_ok=True)
    po = _pipeline(opts, 0)
    progress(0.45, "triangulating with known poses")
    with timer.stage("mapping"), timer.lib():
        rec = pycolmap.triangulate_points(rec, db, image_dir, out, clear_points=True,
                                          options=po, refine_intrinsics=opts.refine_intrinsics)
    model = to_model(rec, "rig", "known_poses", _view_of_png,
                     _camera_sensors(capture, rec, _view_of_png))
    # known poses are reused exactly, whatever BA did to the intrinsics
    model.cam_from_world = {v: np.asarray(capture.views[v].cam_from_world, dtype=np.float64)
                            for v in images}
    model.keypoints = kp
    progress(0.55, "triangulated")
    return model


def load_colmap_model(capture: ResolvedCapture, files: FileMap, work: Path) -> SparseModel:
    """An uploaded COLMAP sparse model (cameras/images/points3D, .bin or .txt).

    Model images are matched to views by name: the view id, a view's image file (path or
    basename), with or without suffix."""
    assert capture.colmap_sparse is not None
    d = work / "uploaded_sparse"
    d.mkdir(parents=True, exist_ok=True)
    for rel in capture.colmap_sparse:
        p = files(rel)
        shutil.copyfile(p, d / Path(rel).name)
    try:
        rec = pycolmap.Reconstruction(d)
    except Exception as exc:  # pycolmap raises RuntimeError/ValueError on bad files
        raise RegistrationError(f"cannot read the uploaded COLMAP model: {exc}",
                                reason="bad_input", stage="colmap_model") from None
    names: dict[str, str] = {}
    for v in capture.views:
        names[v] = v
    image_views = [(im.file, im.view) for im in capture.images]
    image_views += [(im.file, im.view) for im in capture.registration_images]
    for file, view in image_views:
        for key in (file, Path(file).name, Path(file).stem):
            names.setdefault(key, view)

    def view_of(name: str) -> str | None:
        return names.get(name) or names.get(Path(name).stem) or names.get(Path(name).name)

    model = to_model(rec, "sfm", "colmap_model", view_of, _camera_sensors(capture, rec, view_of))
    for sid, (name, _params) in model.intrinsics.items():
        problem = camera_model_problem(name)
        if problem is not None:
            raise RegistrationError(
                f"the uploaded COLMAP model's camera for sensor {sid!r}: {problem}",
                reason="bad_input", stage="colmap_model", details={"sensor": sid, "model": name})
    if len(model.cam_from_world) < 2:
        raise RegistrationError(
            "the uploaded COLMAP model has fewer than 2 registered images whose names match "
            "the capture's views (name images after the view id or the image file)",
            reason="bad_input", stage="colmap_model",
            details={"model_images": [im.name for im in rec.images.values()][:20]})
    return model
