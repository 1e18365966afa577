"""Ground-truth checks of an extraction on a synthetic capture (shared by the tests).

Independent of the extractor: visibility is judged at the texel's true surface point with
the exact camera, the *geometric* face normal and a tight tolerance; shadows with the
renderer's own test (``GroundTruth.occluded``); directions and BRDF in float64.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from acquisition.manifest import ResolvedCapture, parse_manifest, resolve
from acquisition.samples_store import SampleStore
from acquisition.synthetic import GroundTruth, _rasterise_uv, load_ground_truth
from acquisition.texels import TexelMap


def load_capture(manifest: Path) -> ResolvedCapture:
    m, problems = parse_manifest(manifest.read_bytes())
    assert m is not None, problems
    return resolve(m)


def files_of(manifest: Path) -> Any:
    root = manifest.parent
    return lambda rel: root / rel


@dataclass
class PairTruth:
    """GT for every (shot, texel) pair: in image, visible, lit; keyed by shot id."""

    in_view: dict[int, NDArray[np.bool_]]
    visible: dict[int, NDArray[np.bool_]]
    lit: dict[int, NDArray[np.bool_]]


def texel_surface(gt: GroundTruth, texels: TexelMap) -> dict[str, NDArray[np.float64]]:
    """GT surface (point, frame, face normal) at each texel's own triangle, from its ij."""
    key = ("surface", texels.resolution, len(texels))
    got = gt.meta.get("_cache", {}).get(key)
    if got is not None:
        return got
    tri_id, bary = _rasterise_uv(gt.triangle_uvs, texels.resolution[0])
    r, c = texels.ij[:, 0], texels.ij[:, 1]
    prim = tri_id[r, c]
    assert (prim >= 0).all()
    surf = gt.surface(prim, bary[r, c][:, 1:3])
    gt.meta.setdefault("_cache", {})[key] = surf
    return surf


def _camera(gt: GroundTruth, view: str) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                 NDArray[np.float64], int, int]:
    cam = gt.cameras[view]
    pose = np.asarray(cam["cam_from_world"], dtype=np.float64)
    k = np.asarray(cam["K"], dtype=np.float64)
    dist = np.asarray(cam.get("distortion") or [0.0] * 4, dtype=np.float64)
    return pose, k, dist, int(cam["width"]), int(cam["height"])


def pair_truth(gt: GroundTruth, texels: TexelMap, shots: list[dict[str, Any]],
               light_positions: dict[int, NDArray[np.float64]]) -> PairTruth:
    surf = texel_surface(gt, texels)
    p = surf["point"]
    face_n = surf["face_normal"]
    shade_n = surf["normal"]
    in_view, visible, lit = {}, {}, {}
    cache: dict[str, tuple[NDArray[np.bool_], NDArray[np.bool_]]] = {}
    for s in shots:
        view = s["view"]
        if view not in cache:
            pose, k, dist, w, h = _camera(gt, view)
            c = -pose[:, :3].T @ pose[:, 3]
            xc = p @ pose[:, :3].T + pose[:, 3]
            kcv = k.copy()
            kcv[0, 2] -= 0.5
            kcv[1, 2] -= 0.5
            front = xc[:, 2] > 1e-6
            px = np.full((p.shape[0], 2), -1e9)
            if front.any():
                pts, _ = cv2.projectPoints(xc[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                           kcv, dist)
                px[front] = pts.reshape(-1, 2)
            inside = front & (px[:, 0] >= 0) & (px[:, 0] <= w - 1) & (px[:, 1] >= 0) & (
                px[:, 1] <= h - 1)
            facing = np.sum((c[None, :] - p) * face_n, axis=1) > 0
            rays = np.concatenate([np.broadcast_to(c, p.shape), p - c], axis=1).astype(np.float32)
            t_hit = gt.scene().cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            seen = facing & ~(t_hit < 1.0 - 1e-4)
            cache[view] = (inside, seen & inside)
        in_view[s["id"]], visible[s["id"]] = cache[view]
        lp = light_positions[s["id"]]
        to_l = lp[None, :] - p
        cos_i = np.sum(to_l * shade_n, axis=1)
        lit[s["id"]] = (cos_i > 0) & ~gt.occluded(p, face_n, lp)
    return PairTruth(in_view, visible, lit)


def shot_light_positions(capture: ResolvedCapture, shots: list[dict[str, Any]]
                         ) -> dict[int, NDArray[np.float64]]:
    out = {}
    for s in shots:
        im = capture.images[s["id"]]
        lp = capture.light_position(im)
        assert lp is not None
        out[s["id"]] = np.asarray(lp, dtype=np.float64)
    return out


def gt_samples(gt: GroundTruth, capture: ResolvedCapture, texels: TexelMap,
               texel: NDArray[np.integer], image: NDArray[np.integer]
               ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """GT (wi, wo, value = brdf · cos θi) for sample rows, float64, exact cameras."""
    full = texel_surface(gt, texels)
    fr = {k: v[texel] for k, v in full.items()}
    p = fr["point"]
    cam_c = np.zeros_like(p)
    light = np.zeros_like(p)
    for img in np.unique(image):
        rows = image == img
        im = capture.images[int(img)]
        pose = np.asarray(gt.cameras[im.view]["cam_from_world"], dtype=np.float64)
        cam_c[rows] = -pose[:, :3].T @ pose[:, 3]
        lp = capture.light_position(im)
        assert lp is not None
        light[rows] = lp
    wi_w = light - p
    wi_w /= np.linalg.norm(wi_w, axis=1, keepdims=True)
    wo_w = cam_c - p
    wo_w /= np.linalg.norm(wo_w, axis=1, keepdims=True)
    wi, wo = gt.to_local(fr, wi_w), gt.to_local(fr, wo_w)
    f = gt.brdf(fr["uv"], wi, wo)
    return wi, wo, f * np.maximum(wi[:, 2], 0.0)[:, None]


def angle_deg(a: NDArray[np.floating], b: NDArray[np.floating]) -> NDArray[np.float64]:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


def evaluate(manifest: Path, store: SampleStore, texels: TexelMap,
             gt: GroundTruth | None = None) -> dict[str, Any]:
    """Accuracy, visibility precision/recall and direction errors of ``store``."""
    gt = gt or load_ground_truth(manifest)
    capture = load_capture(manifest)
    shots = store.attrs["images"]
    samples, image = store.read_all()
    texel = samples.texel
    lpos = shot_light_positions(capture, shots)
    truth = pair_truth(gt, texels, shots, lpos)
    # precision / recall over (shot, texel) pairs
    tp = fp = 0
    positives = 0
    for s in shots:
        sid = s["id"]
        ok = truth.in_view[sid] & truth.visible[sid] & truth.lit[sid]
        positives += int(ok.sum())
        got = texel[image == sid]
        good = ok[got]
        tp += int(good.sum())
        fp += int((~good).sum())
    wi_gt, wo_gt, v_gt = gt_samples(gt, capture, texels, texel, image)
    used = samples.weight > 0
    rel = np.abs(samples.value - v_gt).sum(axis=1) / np.maximum(np.abs(v_gt).sum(axis=1), 1e-12)
    r = rel[used]
    return {
        "pairs_positive": positives, "samples": int(texel.size), "true_positive": tp,
        "false_positive": fp, "precision": tp / max(1, tp + fp), "recall": tp / max(1, positives),
        "weighted": int(used.sum()), "excluded_weight0": int((~used).sum()),
        "rel_err_median": float(np.median(r)) if r.size else float("nan"),
        "rel_err_p95": float(np.percentile(r, 95)) if r.size else float("nan"),
        "wi_err_max_deg": float(angle_deg(samples.wi, wi_gt).max()),
        "wo_err_max_deg": float(angle_deg(samples.wo, wo_gt).max()),
        "rel": rel, "used": used,
    }
