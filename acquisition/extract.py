"""Sample extraction: registered images → per-texel irregular reflectance samples.

For every image (an EXR, or an LDR bracket merged to HDR: a *shot*) and every texel of a
:class:`~acquisition.texels.TexelMap`, vectorised over texels per image:

1. **Projection.** The texel centre goes into the camera frame with ``cam_from_world``
   (3×4, world → camera, COLMAP/OpenCV axes: x right, y down, z forward) and through the
   sensor's lens model (:class:`~acquisition.camera.Camera`, ``cv2.projectPoints``) to
   *index* coordinates, in which the centre of pixel (row r, column c) is (c, r). A texel is a candidate when it projects
   inside [0, W−1] × [0, H−1] (both bilinear taps inside), lies in front of the camera,
   and faces it (shading normal · direction to camera > 0).
2. **Visibility.** A ray camera → texel centre is cast into the mesh (Open3D
   ``RaycastingScene.test_occlusions``, direction = texel − camera, so the texel is at
   t = 1): any hit before ``1 − visibility_eps`` occludes it (a relative epsilon).
3. **Cast shadow.** A ray from the texel centre offset by ``shadow_offset`` along the
   normal to the light; any hit before the light shadows it. Texels whose normal faces
   away from the light are unlit without a ray.
4. **Directions.** ``wi`` (to the light) and ``wo`` (to the camera) in the texel's local
   frame: rows tangent (+x), bitangent (+y), normal (+z) of :meth:`TexelMap.frames`.
5. **Pixel.** Bilinear interpolation at the projected centre; where a texel covers whole
   pixels (``footprint="auto"``), the mean of its *footprint*: the pixels whose rays (cast
   once per view into a depth map) hit the surface inside the texel's cell, i.e. closer
   to its centre than to any other texel's (3D nearest neighbour, within one texel side).
   At chart seams this follows the surface, not the atlas.
6. **Radiometry.** ``value = L · d² / I`` with L the pixel's radiance per second of
   exposure (``pixel / exposure_s``, divided by an optional per-sensor vignetting map),
   d the texel–light distance and I the light's RGB intensity: BRDF · cos θi.
7. **Masks and weight.** A sample whose pixels are saturated, underexposed, NaN/Inf, or
   *mixed* (a bilinear tap whose ray hits a different surface or the background, judged
   against a per-view depth map and the texel's tangent plane: silhouettes and occlusion
   edges) keeps its row with weight 0, as does one with cos θi or cos θo below
   ``min_cos``. Otherwise ``weight = cos θo · confidence`` (foreshortening: fewer pixels
   per texel at grazing views; the HDR merge's confidence in [0, 1]).

Visibility, the per-view depth map and the footprint are computed once per view, the
shadow test once per light position (both cached), so a dome with V views × L lights
costs V visibility passes and L shadow passes. Shots stream in batches into the
:class:`~acquisition.samples_store.SampleStoreWriter`; memory does not grow with their
number. Bad data (an unreadable image, NaNs, an all-saturated image) yields masked samples
and a warning in the report, never an exception.

Execution: the per-element steps (front/facing test, ray bundles, ``wo``, mixed-pixel
test, atlas step, footprint grouping, pixel gathers and radiometry, dense directions) are
fused numba kernels (``cache=True``: compiled once, a few seconds, then loaded from
``__pycache__``); the nearest texel of each depth-map hit comes from Open3D's
nearest-neighbour index (the ``k`` nearest from a ``cKDTree`` only for the ~2 % of hits
outside their nearest texel's cell); the depth map is cast only over the box around the
visible texels' projections. Images are decoded one shot ahead on a worker thread.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import cv2
import numba
import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from acquisition import hdr as hdrmod
from acquisition.camera import Camera
from acquisition.extract_options import ExtractOptions, Prefer
from acquisition.imageio import (
    EXR_SUFFIXES,
    ImageReadError,
    ResponseCurve,
    read_codes,
    read_image,
    srgb_to_linear,
)
from acquisition.manifest import ResolvedCapture, ResolvedImage, ResolvedSensor, ResolvedView
from acquisition.samples_store import SampleStore, SampleStoreWriter, write_dense
from acquisition.texels import TexelMap

F32 = NDArray[np.float32]
I64 = NDArray[np.int64]


# ============================================================================ options
# ExtractOptions (the job's params record) lives in acquisition.extract_options.


# ============================================================================ report


@dataclass
class ExtractReport:
    """JSON-able outcome of :func:`extract` (``to_dict``)."""

    store: str
    n_texels: int
    n_images: int  # manifest images used
    n_shots: int  # after merging brackets
    n_candidates: int = 0  # shots × texels
    n_in_view: int = 0  # projected inside the image, in front, facing the camera
    n_visible: int = 0
    n_lit: int = 0  # visible and not in cast shadow: the samples
    n_samples: int = 0  # rows written
    n_weighted: int = 0  # rows with weight > 0
    masked: dict[str, int] = field(default_factory=lambda: {
        "saturated": 0, "underexposed": 0, "invalid": 0, "mixed": 0, "grazing": 0,
        "missing_image": 0})
    holdout_images: list[int] = field(default_factory=list)
    hdr: str = "linear"
    dense: dict[str, Any] | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    per_image: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    options: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# ============================================================================ shots


@dataclass(frozen=True)
class Shot:
    """One HDR observation: an EXR image, or the LDR images of one bracket."""

    id: int  # the manifest index of its first image: the ``image`` column of the store
    view: str
    light: str
    images: tuple[ResolvedImage, ...]
    linear: bool  # EXR (linear) rather than LDR codes

    @property
    def key(self) -> str:
        return f"{self.view}/{self.light}/{self.images[0].file}"


def group_shots(capture: ResolvedCapture, prefer: Prefer = "exr") -> list[Shot]:
    """Group images into shots (brackets merged) and apply ``prefer`` to duplicates."""
    groups: dict[str, list[ResolvedImage]] = {}
    for im in capture.images:
        linear = Path(im.file).suffix.lower() in EXR_SUFFIXES
        key = f"b:{im.bracket}" if (im.bracket and not linear) else f"i:{im.index}"
        groups.setdefault(key, []).append(im)
    shots = []
    for ims in groups.values():
        ims = sorted(ims, key=lambda i: i.exposure_s)
        linear = Path(ims[0].file).suffix.lower() in EXR_SUFFIXES
        shots.append(Shot(min(i.index for i in ims), ims[0].view, ims[0].light, tuple(ims),
                          linear))
    if prefer != "all":
        kinds: dict[tuple[str, str], set[bool]] = {}
        for s in shots:
            kinds.setdefault((s.view, s.light), set()).add(s.linear)
        want = prefer == "exr"
        shots = [s for s in shots if len(kinds[(s.view, s.light)]) == 1 or s.linear == want]
    return sorted(shots, key=lambda s: s.id)


def holdout_split(shots: Sequence[Shot], fraction: float, seed: int) -> list[int]:
    """A stable, seeded choice of whole shots for validation: the ``round(fraction·n)``
    shots with the smallest blake2b(seed, view, light, file) (≥ 1 if fraction > 0 and
    n ≥ 2, ≤ n − 1). Independent of the order of the shots."""
    n = len(shots)
    if fraction <= 0 or n < 2:
        return []
    k = min(n - 1, max(1, round(fraction * n)))

    def h(s: Shot) -> bytes:
        return hashlib.blake2b(f"{seed}\x00{s.key}".encode(), digest_size=16).digest()

    return sorted(s.id for s in sorted(shots, key=h)[:k])


def with_cameras(capture: ResolvedCapture, cam_from_world: Mapping[str, NDArray[np.floating]],
                 sensors: Mapping[str, ResolvedSensor] | None = None) -> ResolvedCapture:
    """A copy of ``capture`` with registered poses and, where given, the sensors' lenses as
    registration refined them (by sensor id). ValueError for a view or sensor the capture
    does not have, or a refined sensor of another image size."""
    views = dict(capture.views)
    for vid, pose in cam_from_world.items():
        v = views.get(vid)
        if v is None:
            raise ValueError(f"registered view {vid!r} is not a view of the capture")
        views[vid] = ResolvedView(v.id, v.sensor, "known", np.asarray(pose, dtype=np.float64))
    for sid, s in (sensors or {}).items():
        own = capture.sensors.get(sid)
        if own is None:
            raise ValueError(f"registered sensor {sid!r} is not a sensor of the capture")
        if (s.width, s.height) != (own.width, own.height):
            raise ValueError(f"registered sensor {sid!r} is {s.width}×{s.height} px, the "
                             f"capture's is {own.width}×{own.height}")
    return replace(capture, views=views, sensors={**capture.sensors, **(sensors or {})})



# ============================================================================ kernels
# Fused per-element loops (numba, compiled once and cached on disk). Each replaces a
# chain of whole-array numpy passes with the same float32 arithmetic; error_model="numpy"
# so that a division by zero gives inf/NaN as in numpy rather than raising.


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _atlas_cell_kernel(near: I64, pts: F32, pos: F32, inv: F32, ij: I64,
                       index_image: I64) -> I64:  # pragma: no cover - compiled
    n = near.shape[0]
    h, w = index_image.shape
    out = np.full(n, -1, dtype=np.int64)
    for i in range(n):
        t = near[i]
        d0 = pts[i, 0] - pos[t, 0]
        d1 = pts[i, 1] - pos[t, 1]
        d2 = pts[i, 2] - pos[t, 2]
        dc = inv[t, 0, 0] * d0 + inv[t, 0, 1] * d1 + inv[t, 0, 2] * d2
        dr = inv[t, 1, 0] * d0 + inv[t, 1, 1] * d1 + inv[t, 1, 2] * d2
        r = ij[t, 0] + np.int64(np.rint(dr))
        c = ij[t, 1] + np.int64(np.rint(dc))
        if r >= 0 and r < h and c >= 0 and c < w:
            out[i] = index_image[r, c]
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _shot_kernel(sel: I64, start: I64, taps: I64, tap_w: F32, rad: F32, conf: F32,
                 status: NDArray[np.uint8], use_conf: bool, d2: F32, inten: F32, invalid: int
                 ) -> tuple[F32, F32, NDArray[np.uint8]]:  # pragma: no cover - compiled
    """Per lit texel ``sel[i]`` (a position in the view's visible list): the mean of its
    sub-reads (each a 4-tap weighted sum of ``rad``) times ``d2[i] / inten`` (0 and status
    ``invalid`` where not finite), their confidence and worst status."""
    n = sel.shape[0]
    value = np.zeros((n, 3), np.float32)
    c_t = np.ones(n, np.float32)
    s_t = np.zeros(n, np.uint8)
    for i in range(n):
        k = sel[i]
        v0 = np.float32(0.0)
        v1 = np.float32(0.0)
        v2 = np.float32(0.0)
        cc = np.float32(0.0)
        ss = np.uint8(0)
        a, b = start[k], start[k + 1]
        for m in range(a, b):
            s0 = np.float32(0.0)
            s1 = np.float32(0.0)
            s2 = np.float32(0.0)
            sc = np.float32(0.0)
            for j in range(4):
                p = taps[m, j]
                wj = tap_w[m, j]
                s0 += rad[p, 0] * wj
                s1 += rad[p, 1] * wj
                s2 += rad[p, 2] * wj
                if use_conf:
                    sc += conf[p] * wj
                    if wj > 0 and status[p] > ss:
                        ss = status[p]
            v0 += s0
            v1 += s1
            v2 += s2
            cc += sc
        ns = np.float32(b - a)
        if b - a > 1:
            v0 /= ns
            v1 /= ns
            v2 /= ns
            cc /= ns
        v0 *= d2[i] / inten[0]
        v1 *= d2[i] / inten[1]
        v2 *= d2[i] / inten[2]
        if use_conf:
            c_t[i] = cc
            s_t[i] = ss
        if np.isfinite(v0) and np.isfinite(v1) and np.isfinite(v2):
            value[i, 0] = v0
            value[i, 1] = v1
            value[i, 2] = v2
        else:
            if s_t[i] == 0:
                s_t[i] = invalid
            value[i, 0] = v0 if np.isfinite(v0) else np.float32(0.0)
            value[i, 1] = v1 if np.isfinite(v1) else np.float32(0.0)
            value[i, 2] = v2 if np.isfinite(v2) else np.float32(0.0)
    return value, c_t, s_t


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _light_kernel(sel: I64, pos: F32, frames: F32, lp: F32
                  ) -> tuple[F32, F32]:  # pragma: no cover - compiled
    """``wi`` in the local frame of texels ``sel`` and their squared distance to ``lp``."""
    n = sel.shape[0]
    wi = np.empty((n, 3), np.float32)
    d2 = np.empty(n, np.float32)
    for i in range(n):
        k = sel[i]
        l0 = lp[0] - pos[k, 0]
        l1 = lp[1] - pos[k, 1]
        l2 = lp[2] - pos[k, 2]
        dd = l0 * l0 + l1 * l1 + l2 * l2
        d2[i] = dd
        inv_d = np.float32(1.0) / np.sqrt(dd)
        l0 *= inv_d
        l1 *= inv_d
        l2 *= inv_d
        for r in range(3):
            wi[i, r] = frames[k, r, 0] * l0 + frames[k, r, 1] * l1 + frames[k, r, 2] * l2
    return wi, d2


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _front_kernel(pos: F32, normal: F32, rot: F32, t: F32, c: F32, r2_max: float
                  ) -> tuple[I64, F32]:  # pragma: no cover - compiled
    """Texels in front of the camera (z > 0), facing it, and (distorted lenses) inside
    the normalised radius ``r2_max``: their indices and camera-frame positions."""
    n = pos.shape[0]
    cand = np.empty(n, np.int64)
    xc = np.empty((n, 3), np.float32)
    m = 0
    for i in range(n):
        p0, p1, p2 = pos[i, 0], pos[i, 1], pos[i, 2]
        z = rot[2, 0] * p0 + rot[2, 1] * p1 + rot[2, 2] * p2 + t[2]
        if not z > 0:
            continue
        if not ((c[0] - p0) * normal[i, 0] + (c[1] - p1) * normal[i, 1]
                + (c[2] - p2) * normal[i, 2]) > 0:
            continue
        x = rot[0, 0] * p0 + rot[0, 1] * p1 + rot[0, 2] * p2 + t[0]
        y = rot[1, 0] * p0 + rot[1, 1] * p1 + rot[1, 2] * p2 + t[1]
        if not (x * x + y * y) / (z * z) <= r2_max:
            continue
        cand[m] = i
        xc[m, 0], xc[m, 1], xc[m, 2] = x, y, z
        m += 1
    return cand[:m].copy(), xc[:m].copy()


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _rays_to_kernel(c: F32, pos: F32, idx: I64) -> F32:  # pragma: no cover - compiled
    """Rays (origin c, direction pos[idx] − c): the target at t = 1."""
    out = np.empty((idx.shape[0], 6), np.float32)
    for i in range(idx.shape[0]):
        k = idx[i]
        for j in range(3):
            out[i, j] = c[j]
            out[i, 3 + j] = pos[k, j] - c[j]
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _wo_kernel(idx: I64, pos: F32, frames: F32, c: F32
               ) -> tuple[F32, F32]:  # pragma: no cover - compiled
    """Unit direction to the camera in the local frame of texels ``idx``, and the distance."""
    n = idx.shape[0]
    wo = np.empty((n, 3), np.float32)
    dist = np.empty(n, np.float32)
    for i in range(n):
        k = idx[i]
        d0, d1, d2 = c[0] - pos[k, 0], c[1] - pos[k, 1], c[2] - pos[k, 2]
        dd = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        dist[i] = dd
        d0, d1, d2 = d0 / dd, d1 / dd, d2 / dd
        for r in range(3):
            wo[i, r] = frames[k, r, 0] * d0 + frames[k, r, 1] * d1 + frames[k, r, 2] * d2
    return wo, dist


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _pixel_rays_kernel(c: F32, cam_rays: F32, rot: F32, width: int, y0: int, y1: int,
                       x0: int, x1: int) -> tuple[F32, F32, I64]:  # pragma: no cover
    """World directions of every pixel ray (``cam_rays @ rot``), and the rays (origin c)
    and flat indices of the pixels of rows y0..y1 − 1, columns x0..x1 − 1."""
    n = cam_rays.shape[0]
    dirs = np.empty((n, 3), np.float32)
    for i in range(n):
        a0, a1, a2 = cam_rays[i, 0], cam_rays[i, 1], cam_rays[i, 2]
        for j in range(3):
            dirs[i, j] = a0 * rot[0, j] + a1 * rot[1, j] + a2 * rot[2, j]
    m = max(0, y1 - y0) * max(0, x1 - x0)
    rays = np.empty((m, 6), np.float32)
    pix = np.empty(m, np.int64)
    q = 0
    for yy in range(y0, y1):
        for xx in range(x0, x1):
            p = yy * width + xx
            pix[q] = p
            for j in range(3):
                rays[q, j] = c[j]
                rays[q, 3 + j] = dirs[p, j]
            q += 1
    return dirs, rays, pix


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _mixed_kernel(idx: I64, pos: F32, frames: F32, c: F32, taps: I64, tap_w: F32, dirs: F32,
                  depth: F32, side: F32, dist: F32, f: np.float32
                  ) -> NDArray[np.bool_]:  # pragma: no cover - compiled
    """Whether a bilinear tap (weight > 0) of texel ``idx[i]`` sees, per the depth map,
    something other than the texel's tangent plane (within a tolerance)."""
    n = idx.shape[0]
    out = np.zeros(n, np.bool_)
    for i in range(n):
        k = idx[i]
        n0, n1, n2 = frames[k, 2, 0], frames[k, 2, 1], frames[k, 2, 2]
        plane = n0 * (pos[k, 0] - c[0]) + n1 * (pos[k, 1] - c[1]) + n2 * (pos[k, 2] - c[2])
        tol = np.float32(2.0) * max(side[k], dist[i] / f) + np.float32(1e-3) * dist[i]
        for j in range(4):
            if not tap_w[i, j] > 0:
                continue
            p = taps[i, j]
            denom = n0 * dirs[p, 0] + n1 * dirs[p, 1] + n2 * dirs[p, 2]
            off = abs(depth[p] - plane / denom) if denom != 0 else np.inf
            if not off <= tol:
                out[i] = True
                break
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _footprint_csr_kernel(taps: I64, tap_w: F32, has: NDArray[np.bool_], f_owner: I64,
                          f_pix: I64) -> tuple[I64, F32, I64, I64]:  # pragma: no cover
    """Sub-reads grouped by texel (a counting sort): texel i keeps its bilinear row unless
    ``has[i]``, then its footprint pixels (weight 1 on the first tap) in the given order.
    Returns taps, weights, owner and the per-texel counts."""
    k = has.shape[0]
    nsub = np.zeros(k, np.int64)
    for i in range(k):
        if not has[i]:
            nsub[i] = 1
    for q in range(f_owner.shape[0]):
        nsub[f_owner[q]] += 1
    start = np.zeros(k + 1, np.int64)
    for i in range(k):
        start[i + 1] = start[i] + nsub[i]
    m = start[k]
    out_t = np.empty((m, 4), np.int64)
    out_w = np.zeros((m, 4), np.float32)
    owner = np.empty(m, np.int64)
    fill = start[:k].copy()
    for i in range(k):
        if not has[i]:
            r = fill[i]
            for j in range(4):
                out_t[r, j] = taps[i, j]
                out_w[r, j] = tap_w[i, j]
            owner[r] = i
            fill[i] += 1
    for q in range(f_owner.shape[0]):
        i = f_owner[q]
        r = fill[i]
        for j in range(4):
            out_t[r, j] = f_pix[q]
        out_w[r, 0] = 1.0
        owner[r] = i
        fill[i] += 1
    return out_t, out_w, owner, nsub


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _local_dirs_kernel(targets: F32, pos: F32, frames: F32, lo: int, hi: int
                       ) -> F32:  # pragma: no cover - compiled
    """(V, hi − lo, 3): unit direction from texel lo + i to ``targets[v]``, local frame."""
    nv = targets.shape[0]
    out = np.empty((nv, hi - lo, 3), np.float32)
    for v in range(nv):
        for i in range(hi - lo):
            k = lo + i
            d0 = targets[v, 0] - pos[k, 0]
            d1 = targets[v, 1] - pos[k, 1]
            d2 = targets[v, 2] - pos[k, 2]
            dd = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            d0, d1, d2 = d0 / dd, d1 / dd, d2 / dd
            for r in range(3):
                out[v, i, r] = frames[k, r, 0] * d0 + frames[k, r, 1] * d1 + frames[k, r, 2] * d2
    return out


# ============================================================================ geometry


def _tensor(a: NDArray[Any]) -> o3d.core.Tensor:
    return o3d.core.Tensor(np.ascontiguousarray(a, dtype=np.float32))


@dataclass
class _ViewGeometry:
    """Everything about one view that does not depend on the light."""

    idx: I64  # (k,) visible texels (ascending)
    pos: F32  # (k,3)
    frames: F32  # (k,3,3) rows t, b, n
    wo: F32  # (k,3) local
    taps: NDArray[np.int64]  # (m,4) flat pixel indices of the bilinear taps of sub-reads
    tap_w: F32  # (m,4)
    owner: I64  # (m,) position in idx of each sub-read (non-decreasing)
    nsub: I64  # (k,) sub-reads per texel
    start: I64  # (k+1,) texel i owns sub-reads start[i]:start[i+1]
    mixed: NDArray[np.bool_]  # (k,)
    n_in_view: int

    @classmethod
    def make(cls, idx: I64, pos: F32, frames: F32, wo: F32, taps: I64, tap_w: F32, owner: I64,
             nsub: I64, mixed: NDArray[np.bool_], n_in_view: int) -> _ViewGeometry:
        start = np.zeros(nsub.shape[0] + 1, dtype=np.int64)
        np.cumsum(nsub, out=start[1:])
        c = np.ascontiguousarray
        return cls(idx=idx, pos=c(pos, dtype=np.float32), frames=c(frames, dtype=np.float32),
                   wo=wo, taps=c(taps, dtype=np.int64), tap_w=c(tap_w, dtype=np.float32),
                   owner=owner, nsub=nsub, start=start, mixed=mixed, n_in_view=n_in_view)


class _Geometry:
    """Mesh scene, texel arrays and the per-view / per-light caches."""

    def __init__(self, texels: TexelMap, vertices: NDArray[np.floating],
                 triangles: NDArray[np.integer], options: ExtractOptions) -> None:
        self.opt = options
        self.pos = np.ascontiguousarray(texels.position, dtype=np.float32)
        self.normal = np.ascontiguousarray(texels.normal, dtype=np.float32)
        self.frames = np.ascontiguousarray(texels.frames(), dtype=np.float32)
        self.side = np.sqrt(np.maximum(texels.area, 0)).astype(np.float32)
        self.n = int(self.pos.shape[0])
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = _tensor(np.asarray(vertices))
        mesh.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32))
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(mesh)
        v = np.asarray(vertices, dtype=np.float64)
        diag = float(np.linalg.norm(v.max(0) - v.min(0))) if v.size else 1.0
        self.shadow_offset = (options.shadow_offset if options.shadow_offset is not None
                              else 1e-4 * diag)
        self.sensors: dict[str, Camera] = {}
        self._view_key: str | None = None
        self._view: _ViewGeometry | None = None
        self._lights: OrderedDict[bytes, tuple[NDArray[np.bool_], NDArray[np.bool_]]] = \
            OrderedDict()
        self.t_view = self.t_light = 0.0
        self._tree: cKDTree | None = None
        self._nns: o3d.core.nns.NearestNeighborSearch | None = None
        self._atlas_inv: F32 | None = None
        self._border: I64 | None = None
        self._allowed: I64 = np.zeros((0, 9), dtype=np.int64)
        self.ij = np.ascontiguousarray(texels.ij, dtype=np.int64)
        self.index_image = np.ascontiguousarray(
            texels.image(np.arange(self.n, dtype=np.int64), fill=-1))

    def sensor(self, s: ResolvedSensor) -> Camera:
        """The camera of sensor ``s`` (its pixel rays cached with it)."""
        if s.id not in self.sensors:
            self.sensors[s.id] = Camera.from_sensor(s.model, s.params, s.width, s.height,
                                                    name=s.id)
        return self.sensors[s.id]

    # ---- per view
    def view(self, key: str, pose: NDArray[np.float64], sensor: Camera) -> _ViewGeometry:
        if self._view_key == key and self._view is not None:
            return self._view
        t0 = time.perf_counter()
        self._view = self._compute_view(pose, sensor)
        self._view_key = key
        self.t_view += time.perf_counter() - t0
        return self._view

    def _compute_view(self, pose: NDArray[np.float64], sensor: Camera) -> _ViewGeometry:
        opt = self.opt
        r = pose[:, :3].astype(np.float32)
        t = pose[:, 3].astype(np.float32)
        c = (-pose[:, :3].T @ pose[:, 3]).astype(np.float32)
        w, h = sensor.width, sensor.height
        cand, xc = _front_kernel(self.pos, self.normal, r, t, c, sensor.max_radius2)
        px = sensor.index_from_cam(xc)
        inside = (px[:, 0] >= 0) & (px[:, 0] <= w - 1) & (px[:, 1] >= 0) & (px[:, 1] <= h - 1)
        cand, xc, px = cand[inside], xc[inside], px[inside]
        n_in_view = int(cand.size)
        # visibility: ray camera → texel, texel at t = 1
        occ = self.scene.test_occlusions(_tensor(_rays_to_kernel(c, self.pos, cand)), tnear=0.0,
                                         tfar=1.0 - opt.visibility_eps).numpy()
        vis = ~occ
        idx, xc, px = cand[vis], xc[vis], px[vis]
        pos = self.pos[idx]
        fr = self.frames[idx]
        wo, dist = _wo_kernel(idx, self.pos, self.frames, c)

        # reads: bilinear at the centre, or the pixels whose centres lie in the footprint
        k = idx.size
        cx, cy = px[:, 0], px[:, 1]
        x0 = np.clip(np.floor(cx), 0, max(w - 2, 0)).astype(np.int64)
        y0 = np.clip(np.floor(cy), 0, max(h - 2, 0)).astype(np.int64)
        fx = (cx - x0).astype(np.float32)
        fy = (cy - y0).astype(np.float32)
        base = y0 * w + x0
        dx, dy = min(1, w - 1), min(1, h - 1) * w
        taps = np.stack([base, base + dx, base + dy, base + dx + dy], axis=1)
        tap_w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
        owner = np.arange(k, dtype=np.int64)
        nsub = np.ones(k, dtype=np.int64)
        mixed = np.zeros(k, dtype=bool)
        if k == 0 or (opt.footprint == "bilinear" and not opt.mixed_pixel_check):
            return _ViewGeometry.make(idx, pos, fr, wo, taps, tap_w, owner, nsub, mixed,
                                      n_in_view)
        # per-view depth map: one ray through every pixel centre of the box around the
        # visible texels' projections, widened by 3× the largest projected texel side
        # (+4 px): a footprint pixel hits within one side of its texel's centre, and
        # every bilinear tap is inside; outside the box the depth map stays empty
        margin = int(math.ceil(3.0 * float(np.max(self.side[idx] * sensor.focal / xc[:, 2])))) + 4
        bx0, by0 = (max(0, int(np.floor(px[:, j].min())) - margin) for j in (0, 1))
        bx1 = min(w, int(np.ceil(px[:, 0].max())) + margin + 1)
        by1 = min(h, int(np.ceil(px[:, 1].max())) + margin + 1)
        dirs, prays, pix = _pixel_rays_kernel(c, sensor.pixel_cam_rays, r, w, by0, by1, bx0, bx1)
        ans = self.scene.cast_rays(o3d.core.Tensor(prays))
        depth = np.full(w * h, np.inf, dtype=np.float32)
        depth[pix] = ans["t_hit"].numpy()
        prim = np.full(w * h, -1, dtype=np.int64)
        prim[pix] = ans["primitive_ids"].numpy()
        if opt.mixed_pixel_check:
            # a bilinear tap whose ray does not meet the texel's tangent plane where the
            # depth map says (background, an occluding edge) makes the read mixed
            mixed = _mixed_kernel(idx, self.pos, self.frames, c, taps,
                                  tap_w.astype(np.float32), dirs, depth, self.side, dist,
                                  np.float32(sensor.focal))
        if opt.footprint == "auto":
            # footprint: every pixel whose ray hits the surface within a texel's (3D
            # Voronoi) cell belongs to that texel; texels with enough such pixels read
            # their mean instead of the bilinear centre
            hit = np.flatnonzero(np.isfinite(depth))
            pts = c[None, :] + depth[hit, None] * dirs[hit]
            nn, dd = self.assign(pts)
            chart = self.on_chart(nn, prim[hit])
            nn[~chart] = 0
            dd[~chart] = np.inf
            where = np.full(self.n, -1, dtype=np.int64)
            where[idx] = np.arange(k)
            o = where[nn]
            ok = (o >= 0) & (dd <= self.side[nn])
            f_owner, f_pix = o[ok], hit[ok]
            cnt = np.bincount(f_owner, minlength=k)
            has = cnt >= opt.footprint_min_pixels
            use = has[f_owner]
            f_owner, f_pix = f_owner[use], f_pix[use]
            if f_owner.size:
                mixed &= ~has  # footprint reads hit this texel by construction
                taps, tap_w, owner, nsub = _footprint_csr_kernel(
                    taps, tap_w.astype(np.float32), has, f_owner, f_pix)
        return _ViewGeometry.make(idx, pos, fr, wo, taps, tap_w, owner, nsub, mixed,
                                  n_in_view)

    def on_chart(self, texel: I64, prim: I64) -> NDArray[np.bool_]:
        """Whether triangle ``prim`` may hold part of ``texel``'s cell: always for texels
        inside a chart; for chart-border texels (an atlas neighbour missing) only the
        triangles under the texel and its atlas neighbours, so that a cell that pokes
        across a seam does not take pixels of the chart on the other side."""
        if self._border is None:
            img = self.index_image
            h, w = img.shape
            r, c = self.ij[:, 0], self.ij[:, 1]
            nbr = np.full((self.n, 9), -1, dtype=np.int64)
            for j, (dr, dc) in enumerate((dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)):
                rr, cc = r + dr, c + dc
                ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
                nbr[ok, j] = img[rr[ok], cc[ok]]
            border = (nbr < 0).any(axis=1)
            ans = self.scene.compute_closest_points(_tensor(self.pos))
            tri = ans["primitive_ids"].numpy().astype(np.int64)
            b = np.flatnonzero(border)
            allowed = np.where(nbr[b] >= 0, tri[np.maximum(nbr[b], 0)], -1)
            self._border = np.full(self.n, -1, dtype=np.int64)
            self._border[b] = np.arange(b.size)
            self._allowed = allowed
        row = self._border[texel]
        ok = row < 0
        bt = np.flatnonzero(~ok)
        if bt.size:
            ok[bt] = (self._allowed[row[bt]] == prim[bt, None]).any(axis=1)
        return ok

    def assign(self, pts: F32, k: int = 4) -> tuple[I64, NDArray[np.float64]]:
        """The texel whose cell holds each surface point (−1: none) and its distance.

        Of the ``k`` nearest texel centres, the first whose atlas cell contains the point
        (one step of its local atlas Jacobian lands on itself) wins; else the cell the
        nearest one steps into. Follows chart seams, where 3D neighbours are atlas strangers.

        Nearly every point lies in the cell of its nearest texel, so the nearest one is
        looked up first (Open3D's nearest-neighbour index, multi-threaded) and the ``k``
        nearest only for the others (same result)."""
        out = np.full(pts.shape[0], -1, dtype=np.int64)
        dist = np.full(pts.shape[0], np.inf)
        if pts.shape[0]:
            nn, d2 = self.nns().knn_search(_tensor(pts), 1)
            nn = nn.numpy().reshape(-1).astype(np.int64)
            cell = self.atlas_cell(nn, pts)
            own = cell == nn
            out[own] = nn[own]
            dist[own] = np.sqrt(d2.numpy().reshape(-1)[own].astype(np.float64))
        rest = np.flatnonzero(out < 0)
        if rest.size and min(k, self.n) > 1:
            out[rest], dist[rest] = self._assign(pts[rest], k)
        return np.maximum(out, 0), np.where(out >= 0, dist, np.inf)

    def _assign(self, pts: F32, k: int) -> tuple[I64, NDArray[np.float64]]:
        """``assign`` with the ``k`` nearest texels; −1 where none of them owns the point
        (k = 1), else where the nearest one's step lands outside the atlas (k > 1)."""
        if pts.shape[0] == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        dd, nn = self.tree().query(pts, k=min(k, self.n), workers=-1)
        dd, nn = dd.reshape(pts.shape[0], -1), np.asarray(nn, dtype=np.int64).reshape(pts.shape[0], -1)
        nn = np.minimum(nn, self.n - 1)  # missing neighbours come back as n
        out = np.full(pts.shape[0], -1, dtype=np.int64)
        dist = np.full(pts.shape[0], np.inf)
        todo = np.ones(pts.shape[0], dtype=bool)
        for j in range(nn.shape[1]):
            cell = self.atlas_cell(nn[:, j], pts)
            own = todo & (cell == nn[:, j])
            out[own], dist[own] = cell[own], dd[own, j]
            todo &= ~own
            if j == 0:
                first = cell
            if not todo.any():
                break
        if nn.shape[1] > 1:
            late = todo & (first >= 0)
            out[late] = first[late]
            dist[late] = np.linalg.norm(pts[late] - self.pos[first[late]], axis=1)
        return out, dist

    def atlas_cell(self, near: I64, pts: F32) -> I64:
        """The texel whose atlas cell holds each point, starting from a nearby texel and
        stepping by the local atlas Jacobian (−1 where that cell is not a texel)."""
        return _atlas_cell_kernel(np.ascontiguousarray(near, dtype=np.int64),
                                  np.ascontiguousarray(pts, dtype=np.float32), self.pos,
                                  self.atlas_inv(), self.ij, self.index_image)

    def atlas_inv(self) -> F32:
        """(T, 2, 3) pseudo-inverse of each texel's atlas Jacobian [∂p/∂col, ∂p/∂row]."""
        if self._atlas_inv is None:
            img = self.index_image
            h, w = img.shape
            r, c = self.ij[:, 0], self.ij[:, 1]

            def neighbour(dr: int, dc: int) -> I64:
                rr, cc = r + dr, c + dc
                ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
                out = np.full(self.n, -1, dtype=np.int64)
                out[ok] = img[rr[ok], cc[ok]]
                return out

            def deriv(dr: int, dc: int, fallback: F32) -> F32:
                fwd, bwd = neighbour(dr, dc), neighbour(-dr, -dc)
                d = np.where((fwd >= 0)[:, None], self.pos[np.maximum(fwd, 0)], self.pos)
                d = d - np.where((bwd >= 0)[:, None], self.pos[np.maximum(bwd, 0)], self.pos)
                steps = (fwd >= 0).astype(np.float32) + (bwd >= 0)
                d = d / np.maximum(steps, 1)[:, None]
                return np.where((steps > 0)[:, None], d, fallback).astype(np.float32)

            s = self.side[:, None]
            jc = deriv(0, 1, self.frames[:, 0] * s)
            jr = deriv(1, 0, -self.frames[:, 1] * s)  # rows run down the atlas (v up)
            jac = np.stack([jc, jr], axis=2)  # (T, 3, 2)
            self._atlas_inv = np.ascontiguousarray(np.linalg.pinv(jac), dtype=np.float32)
        return self._atlas_inv

    def nns(self) -> o3d.core.nns.NearestNeighborSearch:
        if self._nns is None:
            self._nns = o3d.core.nns.NearestNeighborSearch(_tensor(self.pos))
            self._nns.knn_index()
        return self._nns

    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.pos)
        return self._tree

    # ---- per light
    def lit(self, light: NDArray[np.float64], idx: I64) -> NDArray[np.bool_]:
        """Not in cast shadow (and facing the light), for texels ``idx``."""
        t0 = time.perf_counter()
        key = np.asarray(light, dtype=np.float64).tobytes()
        entry = self._lights.get(key)
        if entry is None:
            entry = (np.zeros(self.n, dtype=bool), np.zeros(self.n, dtype=bool))
            self._lights[key] = entry
            while len(self._lights) > self.opt.light_cache:
                self._lights.popitem(last=False)
        else:
            self._lights.move_to_end(key)
        known, lit = entry
        todo = idx[~known[idx]]
        if todo.size:
            lp = np.asarray(light, dtype=np.float32)
            p, nrm = self.pos[todo], self.normal[todo]
            facing = np.einsum("ij,ij->i", lp[None, :] - p, nrm) > 0
            res = np.zeros(todo.size, dtype=bool)
            f = np.flatnonzero(facing)
            o = p[f] + np.float32(self.shadow_offset) * nrm[f]
            rays = np.concatenate([o, lp[None, :] - o], axis=1)
            occ = self.scene.test_occlusions(_tensor(rays), tnear=0.0, tfar=1.0).numpy()
            res[f] = ~occ
            lit[todo] = res
            known[todo] = True
        self.t_light += time.perf_counter() - t0
        return lit[idx]


# ============================================================================ images


class _ImageSource:
    """Reads a shot into an :class:`~acquisition.hdr.HdrImage` (radiance per second)."""

    def __init__(self, capture: ResolvedCapture, files: Callable[[str], Path],
                 options: ExtractOptions, warnings: list[str]) -> None:
        self.capture, self.files, self.opt, self.warnings = capture, files, options, warnings
        self.encoding = capture.colour.encoding
        self._curve: dict[int, ResponseCurve] = {}
        self._debevec: NDArray[np.float32] | None = None
        self._vignetting: dict[str, F32 | None] = {}
        self.methods: set[str] = set()

    def _response(self, bits: int) -> ResponseCurve:
        if bits not in self._curve:
            codes = np.arange(2**bits, dtype=np.float64) / (2**bits - 1)
            if self.encoding == "response_curve" and self.opt.hdr != "debevec":
                assert self.capture.colour.response_curve is not None
                self._curve[bits] = ResponseCurve.from_file(
                    self.files(self.capture.colour.response_curve))
            elif self.encoding == "srgb":
                self._curve[bits] = ResponseCurve(np.repeat(
                    srgb_to_linear(codes)[:, None].astype(np.float64), 3, axis=1))
            else:
                self._curve[bits] = ResponseCurve(np.repeat(codes[:, None], 3, axis=1))
        return self._curve[bits]

    def vignetting(self, sensor: Camera, sensor_id: str) -> F32 | None:
        if sensor_id not in self._vignetting:
            name = (self.opt.vignetting or {}).get(sensor_id)
            gain: F32 | None = None
            if name:
                g = read_image(self.files(name))
                if g.shape[:2] != (sensor.height, sensor.width):
                    g = cv2.resize(g, (sensor.width, sensor.height), interpolation=cv2.INTER_LINEAR)
                gain = np.where(g > 1e-6, g, np.nan).astype(np.float32)
            self._vignetting[sensor_id] = gain
        return self._vignetting[sensor_id]

    def read(self, shot: Shot) -> hdrmod.HdrImage:
        opt = self.opt
        if shot.linear:
            im = shot.images[0]
            self.methods.add("linear")
            return hdrmod.from_linear(read_image(self.files(im.file)), im.exposure_s,
                                      opt.exr_saturation, opt.exr_floor)
        stack, bits = [], 8
        for im in shot.images:
            codes, bits = read_codes(self.files(im.file))
            stack.append(codes)
        times = [im.exposure_s for im in shot.images]
        if opt.hdr == "debevec":
            if bits != 8:
                raise ImageReadError("Debevec calibration needs 8-bit images")
            if self._debevec is None:
                self._debevec = hdrmod.calibrate_debevec([c.astype(np.uint8) for c in stack],
                                                         times)
                self.warnings.append("HDR by OpenCV Debevec: the response is estimated, so "
                                     "values are relative (one unknown global scale)")
            self.methods.add("debevec")
            return hdrmod.merge_debevec([c.astype(np.uint8) for c in stack], times,
                                        self._debevec, opt.saturation, opt.underexposure)
        self.methods.add("response_curve" if self.encoding == "response_curve"
                         else self.encoding)
        return hdrmod.merge_response_curve(stack, times, bits, self._response(bits),
                                           opt.saturation, opt.underexposure)


# ============================================================================ extract


def extract(capture: ResolvedCapture, texels: TexelMap, mesh_vertices: NDArray[np.floating],
            mesh_triangles: NDArray[np.integer], files: Callable[[str], Path], out: Path,
            options: ExtractOptions | None = None,
            progress: Callable[[float, str], None] | None = None) -> ExtractReport:
    """Extract the samples of ``capture`` on ``texels`` into a sample store at ``out``.

    ``capture`` must carry the registered poses (see :func:`with_cameras`); ``files`` maps
    a capture-relative path to a local file. Returns the report (statistics, warnings)."""
    opt = options or ExtractOptions()
    prog = progress or (lambda _f, _m: None)
    t_start = time.perf_counter()
    out = Path(out)
    warnings: list[str] = []
    shots_all = group_shots(capture, opt.prefer)
    shots = []
    for s in shots_all:
        v = capture.views.get(s.view)
        if v is None or v.cam_from_world is None:
            warnings.append(f"image {s.id} ({s.images[0].file}): view {s.view!r} has no pose; "
                            "skipped")
            continue
        if capture.light_position(s.images[0]) is None:
            warnings.append(f"image {s.id} ({s.images[0].file}): light {s.light!r} has no "
                            "position; skipped")
            continue
        shots.append(s)
    # view-major order: a view's geometry is computed once for all its lights
    view_rank = {vid: i for i, vid in enumerate(capture.views)}
    light_rank = {lid: i for i, lid in enumerate(capture.lights)}
    shots.sort(key=lambda s: (view_rank.get(s.view, 0), light_rank.get(s.light, 0), s.id))
    holdout = holdout_split(shots, opt.holdout_fraction, opt.seed)
    geo = _Geometry(texels, mesh_vertices, mesh_triangles, opt)
    source = _ImageSource(capture, files, opt, warnings)
    report = ExtractReport(store=str(out), n_texels=geo.n,
                           n_images=sum(len(s.images) for s in shots), n_shots=len(shots),
                           holdout_images=holdout, options=opt.to_dict())
    writer = SampleStoreWriter(out, geo.n, holdout_images=holdout, chunk_texels=opt.chunk_texels,
                               chunk_samples=opt.chunk_samples)
    t_pix = t_read = t_decode = 0.0
    # images are read (decoded, merged to HDR) one shot ahead on a worker thread, in
    # shot order, while the previous shot is extracted: at most two images in memory
    reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="extract-read")

    def read(shot: Shot) -> tuple[hdrmod.HdrImage | Exception, float]:
        t0 = time.perf_counter()
        try:
            return source.read(shot), time.perf_counter() - t0
        except (ImageReadError, OSError, ValueError) as exc:
            return exc, time.perf_counter() - t0

    ahead: Future[tuple[hdrmod.HdrImage | Exception, float]] | None = \
        reader.submit(read, shots[0]) if shots else None
    si = 0
    try:
        for b0 in range(0, len(shots), opt.batch_images):
            batch = shots[b0:b0 + opt.batch_images]
            cols: dict[str, list[NDArray[Any]]] = {k: [] for k in
                                                   ("texel", "image", "wi", "wo", "value", "weight")}
            for shot in batch:
                t0 = time.perf_counter()
                assert ahead is not None
                got, dt = ahead.result()
                si += 1
                ahead = reader.submit(read, shots[si]) if si < len(shots) else None
                t_decode += dt
                img: hdrmod.HdrImage | None = None
                if isinstance(got, Exception):
                    warnings.append(f"image {shot.id} ({shot.images[0].file}): cannot be read "
                                    f"({got}); its samples are masked")
                else:
                    img = got
                t1 = time.perf_counter()
                t_read += t1 - t0
                g0 = geo.t_view + geo.t_light
                res = _extract_shot(capture, shot, img, geo, source, opt, report, warnings)
                t_pix += time.perf_counter() - t1 - (geo.t_view + geo.t_light - g0)
                for k in cols:
                    cols[k].append(res[k])
            writer.append(**{k: np.concatenate(v) for k, v in cols.items()})
            del cols
            prog(0.9 * min(1.0, (b0 + len(batch)) / max(1, len(shots))),
                 f"extracted {b0 + len(batch)}/{len(shots)} images")
        t_merge = time.perf_counter()
        store = writer.finish(
            attrs={"kind": capture.kind, "hdr": sorted(source.methods),
                   "images": [{"id": s.id, "view": s.view, "light": s.light,
                               "files": [i.file for i in s.images]} for s in shots]},
            progress=lambda f: prog(0.9 + 0.07 * f, "sorting samples by texel"))
    except BaseException:
        writer.abort()
        raise
    finally:
        reader.shutdown(wait=True, cancel_futures=True)
    report.timings_s.update({"read_s": t_read, "read_decode_s": t_decode,
                             "view_geometry_s": geo.t_view,
                             "shadow_s": geo.t_light, "pixels_s": t_pix,
                             "store_merge_s": time.perf_counter() - t_merge})
    report.hdr = ",".join(sorted(source.methods)) or "none"
    report.stats = store.stats
    report.n_samples = store.n_samples
    report.n_weighted = int(store.stats["n_weighted"])
    t_dense = time.perf_counter()
    report.dense = _maybe_dense(capture, shots, store, geo, opt, warnings)
    report.timings_s["dense_s"] = time.perf_counter() - t_dense
    report.timings_s["total_s"] = time.perf_counter() - t_start
    report.warnings = warnings
    prog(1.0, "done")
    return report


def _empty(n: int = 0) -> dict[str, NDArray[Any]]:
    return {"texel": np.zeros(n, np.int32), "image": np.zeros(n, np.int32),
            "wi": np.zeros((n, 3), np.float32), "wo": np.zeros((n, 3), np.float32),
            "value": np.zeros((n, 3), np.float32), "weight": np.zeros(n, np.float32)}


def _extract_shot(capture: ResolvedCapture, shot: Shot, img: hdrmod.HdrImage | None,
                  geo: _Geometry, source: _ImageSource, opt: ExtractOptions,
                  report: ExtractReport, warnings: list[str]) -> dict[str, NDArray[Any]]:
    view = capture.views[shot.view]
    assert view.cam_from_world is not None
    sres = capture.sensor_of(shot.view)
    sensor = geo.sensor(sres)
    light_pos = capture.light_position(shot.images[0])
    assert light_pos is not None
    intensity = np.asarray(capture.lights[shot.light].intensity, dtype=np.float32)
    vg = geo.view(shot.view + view.cam_from_world.tobytes().hex()[:32], view.cam_from_world,
                  sensor)
    lit = geo.lit(light_pos, vg.idx)
    sel = np.flatnonzero(lit)
    report.n_candidates += geo.n
    report.n_in_view += vg.n_in_view
    report.n_visible += int(vg.idx.size)
    report.n_lit += int(sel.size)
    entry: dict[str, Any] = {"id": shot.id, "file": shot.images[0].file, "view": shot.view,
                             "light": shot.light, "in_view": vg.n_in_view,
                             "visible": int(vg.idx.size), "lit": int(sel.size)}
    n = sel.size
    out = _empty(n)
    if n == 0:
        report.per_image.append({**entry, "samples": 0, "weighted": 0})
        return out
    wi, d2 = _light_kernel(sel, vg.pos, vg.frames, np.asarray(light_pos, dtype=np.float32))
    wo = np.take(vg.wo, sel, axis=0)
    weight = np.clip(wo[:, 2], 0.0, 1.0).astype(np.float32)
    grazing = (wi[:, 2] < opt.min_cos) | (wo[:, 2] < opt.min_cos)
    mixed = vg.mixed[sel]
    masked = {"saturated": 0, "underexposed": 0, "invalid": 0}
    if img is None:
        value = np.zeros((n, 3), np.float32)
        weight[:] = 0.0
        report.masked["missing_image"] += n
    else:
        h, w = img.radiance.shape[:2]
        if (w, h) != (sensor.width, sensor.height):
            warnings.append(f"image {shot.id} ({shot.images[0].file}) is {w}×{h} but its "
                            f"sensor is {sensor.width}×{sensor.height}; its samples are masked")
            report.masked["missing_image"] += n
            value = np.zeros((n, 3), np.float32)
            weight[:] = 0.0
        else:
            rad = img.radiance.reshape(-1, 3)
            gain = source.vignetting(sensor, sres.id)
            all_ok = not img.status.any()
            status = (np.zeros(1, np.uint8) if all_ok
                      else img.status.max(axis=2).reshape(-1))
            conf = None if all_ok else img.confidence.min(axis=2).reshape(-1)
            if gain is not None:
                rad = rad / gain.reshape(-1, 3)
                if conf is None:
                    status = np.zeros(rad.shape[0], np.uint8)
                    conf = np.ones(rad.shape[0], np.float32)
                    all_ok = False
                status = np.where(np.isfinite(gain).all(axis=2).reshape(-1), status,
                                  np.uint8(hdrmod.INVALID))
            # the mean of the sub-reads of the lit texels, its confidence and status
            if conf is None:
                conf = np.ones(1, np.float32)
            inten = np.where(intensity > 0, intensity, np.nan).astype(np.float32)
            value, c_t, s_t = _shot_kernel(
                sel, vg.start, vg.taps, vg.tap_w, np.ascontiguousarray(rad, dtype=np.float32),
                np.ascontiguousarray(conf, dtype=np.float32),
                np.ascontiguousarray(status, dtype=np.uint8), not all_ok, d2, inten,
                hdrmod.INVALID)
            weight *= np.clip(c_t, 0.0, 1.0)
            for name, code in (("saturated", hdrmod.SATURATED),
                               ("underexposed", hdrmod.UNDEREXPOSED),
                               ("invalid", hdrmod.INVALID)):
                masked[name] = int(np.count_nonzero(s_t == code))
                report.masked[name] += masked[name]
            weight[s_t != 0] = 0.0
            if n and masked["invalid"] > 0:
                warnings.append(f"image {shot.id} ({shot.images[0].file}): {masked['invalid']} "
                                f"of {n} samples read NaN/Inf pixels; masked")
            for name in ("saturated", "underexposed"):
                if masked[name] > 0.25 * n:
                    warnings.append(f"image {shot.id} ({shot.images[0].file}): "
                                    f"{masked[name]} of {n} samples {name}; masked")
    report.masked["mixed"] += int(np.count_nonzero(mixed & (weight > 0)))
    weight[mixed] = 0.0
    report.masked["grazing"] += int(np.count_nonzero(grazing & (weight > 0)))
    weight[grazing] = 0.0
    out = {"texel": vg.idx[sel].astype(np.int32), "image": np.full(n, shot.id, np.int32),
           "wi": wi, "wo": wo, "value": value.astype(np.float32, copy=False), "weight": weight}
    if not opt.keep_masked:
        good = weight > 0
        out = {k: v[good] for k, v in out.items()}
    report.per_image.append({**entry, "samples": int(out["texel"].shape[0]),
                             "weighted": int(np.count_nonzero(weight > 0)), **masked})
    return out


def _maybe_dense(capture: ResolvedCapture, shots: Sequence[Shot], store: SampleStore,
                 geo: _Geometry, opt: ExtractOptions, warnings: list[str]) -> dict[str, Any] | None:
    if opt.dense is False or not shots:
        return None
    why = None
    pairs = [(s.view, s.light) for s in shots]
    if capture.kind not in ("dome", "planar"):
        why = f"rig kind {capture.kind!r} has no fixed discrete directions"
    elif len(set(pairs)) != len(pairs):
        why = "some (view, light) pairs have several images"
    elif any(capture.lights[s.light].position is None for s in shots):
        why = "some lights are not fixed in the rig frame"
    if why is not None:
        if opt.dense:
            warnings.append(f"dense tensor not written: {why}")
        return None
    view_ids = [v for v in capture.views if any(s.view == v for s in shots)]
    light_ids = [x for x in capture.lights if any(s.light == x for s in shots)]
    vrank = {v: i for i, v in enumerate(view_ids)}
    lrank = {x: i for i, x in enumerate(light_ids)}
    pair_of_image = {s.id: (vrank[s.view], lrank[s.light]) for s in shots}
    centres = np.stack([np.asarray(capture.views[v].centre) for v in view_ids]).astype(np.float32)
    lpos = np.stack([np.asarray(capture.lights[x].position) for x in light_ids]).astype(np.float32)

    def directions(lo: int, hi: int) -> tuple[F32, F32]:
        return (_local_dirs_kernel(centres, geo.pos, geo.frames, lo, hi),
                _local_dirs_kernel(lpos, geo.pos, geo.frames, lo, hi))

    dense = write_dense(store, view_ids, light_ids, pair_of_image, directions,
                        chunk_texels=opt.chunk_texels)
    return {"shape": list(dense.shape), "views": len(view_ids), "lights": len(light_ids),
            "chunk_texels": dense.chunk_texels, "observed": int(dense.group.attrs["observed"])}
