"""Similarity transform of a sparse model into the rig frame.

* known camera centres (dome, or approximate poses): robust Sim3 (LO-RANSAC) from the SfM
  centres to the manifest's centres;
* a baseline (coaxial): scale from the distance between two view centres; the rig has no
  fixed frame then, so the world frame is object-centred (origin where the optical axes
  meet, z = the cameras' mean up direction, x from the first view), stated in the report;
* an ArUco grid / ChArUco board: marker corners detected with OpenCV, triangulated with the
  SfM poses and matched to the board's corners (world = board frame).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import pycolmap
from numpy.typing import NDArray

from acquisition.camera import colmap_to_opencv
from acquisition.manifest import BaselineReference, BoardReference, ResolvedCapture
from acquisition.registration.errors import RegistrationError
from acquisition.registration.images import ViewImage
from acquisition.registration.model import SparseModel

F64 = NDArray[np.float64]


def known_centres(capture: ResolvedCapture) -> dict[str, F64]:
    out = {}
    for v, view in capture.views.items():
        c = view.centre
        if c is not None and view.pose in ("known", "approximate"):
            out[v] = c
    return out


def _sim3_parts(sim: Any) -> tuple[float, F64, F64]:
    if isinstance(sim, dict):  # some pycolmap versions return {tgt_from_src, …}
        sim = sim["tgt_from_src"]
    m = np.asarray(sim.matrix(), dtype=np.float64)
    s = float(np.cbrt(np.linalg.det(m[:, :3])))
    return s, m[:, :3] / s, m[:, 3]


def fit_sim3(src: F64, tgt: F64, max_error: float | None = None) -> tuple[float, F64, F64] | None:
    """tgt ≈ s·R·src + t; robust (LO-RANSAC) when ``max_error`` is given."""
    if max_error is None:
        sim = pycolmap.estimate_sim3d(src, tgt)
    else:
        ro = pycolmap.RANSACOptions()
        ro.max_error = max_error
        ro.random_seed = 0
        sim = pycolmap.estimate_sim3d_robust(src, tgt, ro)
    return None if sim is None else _sim3_parts(sim)


def apply_sim3(model: SparseModel, s: float, r: F64, t: F64, frame: str = "rig") -> SparseModel:
    """Model in the new frame: X' = s R X + t; cameras [R_c Rᵀ | s t_c − R_c Rᵀ t]."""
    poses = {}
    for v, m in model.cam_from_world.items():
        rc = m[:, :3] @ r.T
        poses[v] = np.concatenate([rc, (s * m[:, 3] - rc @ t)[:, None]], axis=1)
    return SparseModel(frame=frame, source=model.source, cam_from_world=poses,
                       intrinsics=model.intrinsics, points=s * model.points @ r.T + t,
                       point_errors=model.point_errors, track_lengths=model.track_lengths,
                       keypoints=model.keypoints, attempts=model.attempts,
                       warnings=list(model.warnings))


def centre_agreement(model: SparseModel, capture: ResolvedCapture) -> float | None:
    """RMS distance of the model's centres to the manifest's after a Sim3 fit, as a fraction
    of the mean camera distance from the centres' centroid; None without ≥ 3 known centres."""
    known = known_centres(capture)
    mine = model.centres()
    common = sorted(set(known) & set(mine))
    if len(common) < 3:
        return None
    src = np.array([mine[v] for v in common])
    tgt = np.array([known[v] for v in common])
    scale = float(np.mean(np.linalg.norm(tgt - tgt.mean(axis=0), axis=1)))
    if model.frame == "rig":
        res = np.linalg.norm(src - tgt, axis=1)
    else:
        fit = fit_sim3(src, tgt)
        if fit is None:
            return float("inf")
        s, r, t = fit
        res = np.linalg.norm(s * src @ r.T + t - tgt, axis=1)
    return float(np.sqrt(np.mean(res**2)) / max(scale, 1e-12))


def _axes_meeting_point(model: SparseModel) -> F64:
    """Least-squares point closest to all optical axes."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for m in model.cam_from_world.values():
        c = -m[:, :3].T @ m[:, 3]
        d = m[2, :3]
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ c
    return np.asarray(np.linalg.solve(a, b), dtype=np.float64)


def _residuals(model: SparseModel, known: dict[str, F64]) -> dict[str, Any]:
    mine = model.centres()
    common = sorted(set(known) & set(mine))
    if not common:
        return {}
    res = np.array([np.linalg.norm(mine[v] - known[v]) for v in common])
    return {"views": len(common), "mean_m": float(res.mean()), "max_m": float(res.max()),
            "rms_m": float(np.sqrt(np.mean(res**2)))}


def to_rig_frame(model: SparseModel, capture: ResolvedCapture,
                 images: dict[str, ViewImage]) -> tuple[SparseModel, dict[str, Any]]:
    """Bring ``model`` into the rig frame; returns it and the alignment record."""
    if model.frame == "rig":
        return model, {"method": "known_poses", "scale": 1.0}
    known = known_centres(capture)
    mine = model.centres()
    common = sorted(set(known) & set(mine))
    sr = capture.scale_reference
    if len(common) >= 3:
        src = np.array([mine[v] for v in common])
        tgt = np.array([known[v] for v in common])
        spread = float(np.mean(np.linalg.norm(tgt - tgt.mean(axis=0), axis=1)))
        fit = fit_sim3(src, tgt, max_error=0.05 * spread)
        if fit is None:
            raise RegistrationError("could not fit a similarity transform from the SfM camera "
                                    "centres to the manifest's", reason="alignment_failed",
                                    stage="similarity")
        s, r, t = fit
        out = apply_sim3(model, s, r, t)
        return out, {"method": "known_centres", "scale": s, "centres": _residuals(out, known)}
    if isinstance(sr, BaselineReference):
        if sr.view_a not in mine or sr.view_b not in mine:
            raise RegistrationError(
                f"scale reference not found: baseline views {sr.view_a!r} and {sr.view_b!r} "
                "must both register; reshoot them or choose a baseline between registered views",
                reason="scale_reference_not_found", stage="similarity")
        d = float(np.linalg.norm(mine[sr.view_a] - mine[sr.view_b]))
        if d <= 0:
            raise RegistrationError("scale reference: the baseline views coincide in the SfM "
                                    "model", reason="scale_reference_not_found",
                                    stage="similarity")
        s = sr.distance / d
        origin = _axes_meeting_point(model)
        ups = np.array([-m[1, :3] for m in model.cam_from_world.values()])
        z = ups.mean(axis=0)
        z /= np.linalg.norm(z)
        x0 = next(iter(model.cam_from_world.values()))[0, :3]
        x = x0 - np.dot(x0, z) * z
        x /= np.linalg.norm(x)
        r = np.stack([x, np.cross(z, x), z])
        out = apply_sim3(model, s, r, -s * r @ origin)
        return out, {"method": "baseline", "scale": s, "baseline_m": sr.distance,
                     "frame": "object-centred: origin where the optical axes meet, z = mean "
                              "camera up, x from the first view (no rig poses given)"}
    if isinstance(sr, BoardReference):
        return _board_frame(model, capture, images, sr)
    raise RegistrationError(
        "scale reference not found: the views have no known poses and the manifest gives no "
        "scale_reference (a baseline between two views, or an ArUco/ChArUco board)",
        reason="scale_reference_not_found", stage="similarity")


def _board_points(grey: NDArray[np.uint8], sr: BoardReference) -> dict[int, F64]:
    """Detected board points: id → pixel (OpenCV convention), and their board coordinates."""
    aruco = cv2.aruco
    name = sr.dictionary
    if not hasattr(aruco, name):
        raise RegistrationError(f"unknown ArUco dictionary {name!r}", reason="bad_input",
                                stage="similarity")
    dictionary = aruco.getPredefinedDictionary(getattr(aruco, name))
    out: dict[int, F64] = {}
    if sr.kind == "charuco":
        board = aruco.CharucoBoard((sr.squares_x, sr.squares_y), sr.square_length,
                                   sr.marker_length, dictionary)
        corners, ids, _, _ = aruco.CharucoDetector(board).detectBoard(grey)
        if ids is not None:
            for c, i in zip(np.asarray(corners).reshape(-1, 2), np.asarray(ids).ravel(),
                            strict=True):
                out[int(i)] = c.astype(np.float64)
    else:
        markers, marker_ids, _ = aruco.ArucoDetector(dictionary).detectMarkers(grey)
        if marker_ids is not None:
            for c, i in zip(markers, np.asarray(marker_ids).ravel(), strict=True):
                for k, xy in enumerate(np.asarray(c).reshape(4, 2)):
                    out[int(i) * 4 + k] = xy.astype(np.float64)
    return out


def _board_object_points(sr: BoardReference) -> dict[int, F64]:
    aruco = cv2.aruco
    dictionary = aruco.getPredefinedDictionary(getattr(aruco, sr.dictionary))
    out: dict[int, F64] = {}
    if sr.kind == "charuco":
        board = aruco.CharucoBoard((sr.squares_x, sr.squares_y), sr.square_length,
                                   sr.marker_length, dictionary)
        for i, p in enumerate(np.asarray(board.getChessboardCorners()).reshape(-1, 3)):
            out[i] = p.astype(np.float64)
    else:
        grid = aruco.GridBoard((sr.squares_x, sr.squares_y), sr.marker_length,
                               sr.square_length - sr.marker_length, dictionary)
        for mid, pts in zip(np.asarray(grid.getIds()).ravel(), grid.getObjPoints(),
                            strict=True):
            for k, p in enumerate(np.asarray(pts).reshape(4, 3)):
                out[int(mid) * 4 + k] = p.astype(np.float64)
    return out


def _board_frame(model: SparseModel, capture: ResolvedCapture, images: dict[str, ViewImage],
                 sr: BoardReference) -> tuple[SparseModel, dict[str, Any]]:
    seen: dict[int, list[tuple[str, F64]]] = {}
    for v in model.cam_from_world:
        if v not in images:
            continue
        for pid, xy in _board_points(images[v].grey, sr).items():
            seen.setdefault(pid, []).append((v, xy))
    obj = _board_object_points(sr)
    src, tgt = [], []
    for pid, obs in seen.items():
        if len(obs) < 2 or pid not in obj:
            continue
        rows = []
        for v, xy in obs:
            k = colmap_to_opencv(capture.sensor_of(v).K)  # the detections' convention
            p = k @ model.cam_from_world[v]
            rows += [xy[0] * p[2] - p[0], xy[1] * p[2] - p[1]]
        _, _, vt = np.linalg.svd(np.asarray(rows))
        x = vt[-1]
        src.append(x[:3] / x[3])
        tgt.append(obj[pid])
    if len(src) < 4:
        raise RegistrationError(
            f"scale reference not found: the {sr.kind} board ({sr.dictionary}, "
            f"{sr.squares_x}×{sr.squares_y}) was detected in too few registered views "
            f"({len(src)} board points seen twice, need 4). Make sure the board is in view, "
            "sharp and lit in the registration images, and that the dictionary is right.",
            reason="scale_reference_not_found", stage="similarity",
            details={"board_points": len(src)})
    fit = fit_sim3(np.asarray(src), np.asarray(tgt))
    if fit is None:
        raise RegistrationError("scale reference: board points are degenerate",
                                reason="scale_reference_not_found", stage="similarity")
    s, r, t = fit
    out = apply_sim3(model, s, r, t)
    res = np.linalg.norm(s * np.asarray(src) @ r.T + t - np.asarray(tgt), axis=1)
    return out, {"method": sr.kind, "scale": s, "board_points": len(src),
                 "board_residual_rms_m": float(np.sqrt(np.mean(res**2))),
                 "frame": "board frame"}
