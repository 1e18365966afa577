"""Sample extraction: registered images → per-texel irregular reflectance samples.

For every image (an EXR, or an LDR bracket merged to HDR: a *shot*) and every texel of a
:class:`~acquisition.texels.TexelMap`, vectorised over texels per image:

1. **Projection.** The texel centre goes into the camera frame with ``cam_from_world``
   (3×4, world → camera, COLMAP/OpenCV axes: x right, y down, z forward) and through the
   sensor's lens model with ``cv2.projectPoints``. COLMAP puts pixel centres at +0.5, so
   the OpenCV matrix is ``K`` with ``cx − 0.5, cy − 0.5``: in the resulting coordinates the
   centre of pixel (row r, column c) is (c, r). A texel is a candidate when it projects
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
"""

from __future__ import annotations

import hashlib
import math
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, get_args

import cv2
import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from acquisition import hdr as hdrmod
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
FootprintMode = Literal["auto", "bilinear"]
HdrMethod = Literal["auto", "response_curve", "debevec"]
Prefer = Literal["exr", "ldr", "all"]


# ============================================================================ options


@dataclass(frozen=True)
class ExtractOptions:
    """Parameters of the ``extract`` job (build from a params dict with :meth:`from_params`)."""

    batch_images: int = 8  # shots per batch (per sorted run of the store)
    saturation: float = 0.98  # LDR: codes ≥ saturation·(2^bits − 1) are saturated
    underexposure: float = 0.005  # LDR: codes ≤ underexposure·(2^bits − 1) are underexposed
    exr_saturation: float | None = None  # linear images: values ≥ this are saturated
    exr_floor: float | None = None  # linear images: values ≤ this are underexposed
    min_cos: float = 0.05  # cos θi or cos θo below → weight 0
    footprint: FootprintMode = "auto"  # "bilinear": centre only
    footprint_min_pixels: int = 1  # texels with fewer footprint pixels read bilinearly
    holdout_fraction: float = 0.1  # fraction of shots (whole images) held out for validation
    seed: int = 0  # seeds the held-out split
    dense: bool | None = None  # None: write the dense tensor where the rig allows
    chunk_texels: int = 65536  # texels per store chunk (at most)
    chunk_samples: int = 1 << 21  # samples per store chunk (at most, unless one texel has more)
    visibility_eps: float = 1e-3  # relative: a hit before t = 1 − eps occludes the texel
    shadow_offset: float | None = None  # m; None = 1e-4 × the mesh's bounding-box diagonal
    hdr: HdrMethod = "auto"  # auto: the manifest's encoding / response curve
    prefer: Prefer = "exr"  # a (view, light) shot both as EXR and LDR: which to use
    vignetting: dict[str, str] | None = None  # sensor id → capture file of a gain map
    mixed_pixel_check: bool = True
    keep_masked: bool = True  # keep weight-0 rows (False: drop them)
    light_cache: int = 64  # shadow masks cached (light positions)

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> None:
            raise ValueError(f"extract option {name!r}: {why}")

        for name in ("batch_images", "chunk_texels", "chunk_samples", "footprint_min_pixels",
                     "light_cache"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(name, f"must be an integer ≥ 1, got {v!r}")
        if not 0.0 < self.saturation <= 1.0:
            bad("saturation", f"must be in (0, 1], got {self.saturation!r}")
        if not 0.0 <= self.underexposure < self.saturation:
            bad("underexposure", "must be in [0, saturation)")
        if not 0.0 <= self.min_cos < 1.0:
            bad("min_cos", f"must be in [0, 1), got {self.min_cos!r}")
        if not 0.0 <= self.holdout_fraction < 1.0:
            bad("holdout_fraction", f"must be in [0, 1), got {self.holdout_fraction!r}")
        if not 0.0 <= self.visibility_eps < 0.5:
            bad("visibility_eps", "must be in [0, 0.5)")
        if self.shadow_offset is not None and self.shadow_offset < 0:
            bad("shadow_offset", "must be ≥ 0")
        for name, tp in (("footprint", FootprintMode), ("hdr", HdrMethod), ("prefer", Prefer)):
            if getattr(self, name) not in get_args(tp):
                bad(name, f"must be one of {', '.join(get_args(tp))}, got {getattr(self, name)!r}")

    @classmethod
    def from_params(cls, params: Mapping[str, Any] | None) -> ExtractOptions:
        """From a job's params dict; unknown keys and wrong values raise ValueError."""
        params = dict(params or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(params) - known)
        if unknown:
            raise ValueError(f"unknown extract option(s) {', '.join(map(repr, unknown))}; "
                             f"known: {', '.join(sorted(known))}")
        try:
            return cls(**params)
        except TypeError as exc:  # pragma: no cover - guarded above
            raise ValueError(str(exc)) from None

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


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
    """A copy of ``capture`` with registered poses (and optionally refined sensors)."""
    views = dict(capture.views)
    for vid, pose in cam_from_world.items():
        v = views[vid]
        views[vid] = ResolvedView(v.id, v.sensor, "known", np.asarray(pose, dtype=np.float64))
    return replace(capture, views=views, sensors={**capture.sensors, **(sensors or {})})


# ============================================================================ geometry


class _Sensor:
    """OpenCV form of a COLMAP sensor, and its pixel rays (camera frame), cached."""

    def __init__(self, s: ResolvedSensor) -> None:
        self.width, self.height = int(s.width), int(s.height)
        k = np.array(s.K, dtype=np.float64)
        k[0, 2] -= 0.5
        k[1, 2] -= 0.5
        self.K_cv = k
        self.dist = np.asarray(s.distortion, dtype=np.float64)
        self.distorted = bool(np.any(self.dist != 0))
        self.f = float(0.5 * (k[0, 0] + k[1, 1]))
        self._rays: F32 | None = None
        self.r2_max = math.inf
        if self.distorted:
            # normalised radius of the image border: beyond it projectPoints may fold back
            w, h = self.width, self.height
            xs = np.linspace(-0.5, w - 0.5, 64)
            ys = np.linspace(-0.5, h - 0.5, 64)
            border = np.concatenate([np.stack([xs, np.full_like(xs, -0.5)], 1),
                                     np.stack([xs, np.full_like(xs, h - 0.5)], 1),
                                     np.stack([np.full_like(ys, -0.5), ys], 1),
                                     np.stack([np.full_like(ys, w - 0.5), ys], 1)])
            und = self.undistort(border)
            self.r2_max = float(np.max(np.sum(und**2, axis=1))) * 1.2

    def undistort(self, px: NDArray[np.float64]) -> NDArray[np.float64]:
        """OpenCV pixel coordinates (N,2) → normalised camera coordinates (N,2)."""
        if not self.distorted:
            k = self.K_cv
            return np.stack([(px[:, 0] - k[0, 2]) / k[0, 0], (px[:, 1] - k[1, 2]) / k[1, 1]], 1)
        und = cv2.undistortPointsIter(px.reshape(-1, 1, 2).astype(np.float64), self.K_cv,
                                      self.dist, None, None,
                                      (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12))
        return und.reshape(-1, 2)

    def rays(self) -> F32:
        """(H·W, 3) unit camera-frame directions through every pixel centre."""
        if self._rays is None:
            cols, rows = np.meshgrid(np.arange(self.width, dtype=np.float64),
                                     np.arange(self.height, dtype=np.float64))
            xy = self.undistort(np.stack([cols.ravel(), rows.ravel()], 1))
            d = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            self._rays = d.astype(np.float32)
        return self._rays

    def project(self, x_cam: F32) -> NDArray[np.float64]:
        """Camera-frame points (N,3), z > 0 → OpenCV pixel coordinates (N,2)."""
        if x_cam.shape[0] == 0:
            return np.zeros((0, 2))
        if not self.distorted:
            k = self.K_cv
            z = x_cam[:, 2].astype(np.float64)
            return np.stack([k[0, 0] * x_cam[:, 0] / z + k[0, 2],
                             k[1, 1] * x_cam[:, 1] / z + k[1, 2]], 1)
        pts, _ = cv2.projectPoints(x_cam.astype(np.float64).reshape(-1, 1, 3), np.zeros(3),
                                   np.zeros(3), self.K_cv, self.dist)
        return pts.reshape(-1, 2)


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
    mixed: NDArray[np.bool_]  # (k,)
    n_in_view: int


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
        self.sensors: dict[str, _Sensor] = {}
        self._view_key: str | None = None
        self._view: _ViewGeometry | None = None
        self._lights: OrderedDict[bytes, tuple[NDArray[np.bool_], NDArray[np.bool_]]] = \
            OrderedDict()
        self.t_view = self.t_light = 0.0
        self._tree: cKDTree | None = None
        self._atlas_inv: F32 | None = None
        self._border: I64 | None = None
        self._allowed: I64 = np.zeros((0, 9), dtype=np.int64)
        self.ij = np.asarray(texels.ij, dtype=np.int64)
        self.index_image = texels.image(np.arange(self.n, dtype=np.int64), fill=-1)

    def sensor(self, s: ResolvedSensor) -> _Sensor:
        if s.id not in self.sensors:
            self.sensors[s.id] = _Sensor(s)
        return self.sensors[s.id]

    # ---- per view
    def view(self, key: str, pose: NDArray[np.float64], sensor: _Sensor) -> _ViewGeometry:
        if self._view_key == key and self._view is not None:
            return self._view
        t0 = time.perf_counter()
        self._view = self._compute_view(pose, sensor)
        self._view_key = key
        self.t_view += time.perf_counter() - t0
        return self._view

    def _compute_view(self, pose: NDArray[np.float64], sensor: _Sensor) -> _ViewGeometry:
        opt = self.opt
        r = pose[:, :3].astype(np.float32)
        t = pose[:, 3].astype(np.float32)
        c = (-pose[:, :3].T @ pose[:, 3]).astype(np.float32)
        w, h = sensor.width, sensor.height
        x_cam = self.pos @ r.T + t
        to_cam = c[None, :] - self.pos
        front = (x_cam[:, 2] > 0) & (np.einsum("ij,ij->i", to_cam, self.normal) > 0)
        cand = np.flatnonzero(front)
        xc = x_cam[cand]
        if sensor.distorted:
            r2 = (xc[:, 0] ** 2 + xc[:, 1] ** 2) / xc[:, 2] ** 2
            ok = r2 <= sensor.r2_max
            cand, xc = cand[ok], xc[ok]
        px = sensor.project(xc)
        inside = (px[:, 0] >= 0) & (px[:, 0] <= w - 1) & (px[:, 1] >= 0) & (px[:, 1] <= h - 1)
        cand, xc, px = cand[inside], xc[inside], px[inside]
        n_in_view = int(cand.size)
        # visibility: ray camera → texel, texel at t = 1
        d = self.pos[cand] - c[None, :]
        rays = np.concatenate([np.broadcast_to(c, d.shape), d], axis=1)
        occ = self.scene.test_occlusions(_tensor(rays), tnear=0.0,
                                         tfar=1.0 - opt.visibility_eps).numpy()
        vis = ~occ
        idx, xc, px = cand[vis], xc[vis], px[vis]
        pos = self.pos[idx]
        fr = self.frames[idx]
        dcam = c[None, :] - pos
        dist = np.linalg.norm(dcam, axis=1)
        dcam /= dist[:, None]
        wo = np.einsum("kij,kj->ki", fr, dcam).astype(np.float32)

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
            return _ViewGeometry(idx=idx, pos=pos, frames=fr, wo=wo, taps=taps,
                                 tap_w=tap_w.astype(np.float32), owner=owner, nsub=nsub,
                                 mixed=mixed, n_in_view=n_in_view)
        # per-view depth map: one ray through every pixel centre
        dirs = sensor.rays() @ r  # camera → world, unit
        ans = self.scene.cast_rays(_tensor(np.concatenate(
            [np.broadcast_to(c, dirs.shape), dirs], axis=1)))
        depth = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        if opt.mixed_pixel_check:
            # a bilinear tap whose ray does not meet the texel's tangent plane where the
            # depth map says (background, an occluding edge) makes the read mixed
            nrm = fr[:, 2]
            plane = np.einsum("ij,ij->i", nrm, pos - c[None, :])
            denom = np.einsum("mj,mtj->mt", nrm, dirs[taps])
            with np.errstate(divide="ignore", invalid="ignore"):
                expect = plane[:, None] / denom
            tol = 2.0 * np.maximum(self.side[idx], dist / sensor.f) + 1e-3 * dist
            off = np.abs(depth[taps] - expect)
            mixed = (~(off <= tol[:, None]) & (tap_w > 0)).any(axis=1)
        if opt.footprint == "auto":
            # footprint: every pixel whose ray hits the surface within a texel's (3D
            # Voronoi) cell belongs to that texel; texels with enough such pixels read
            # their mean instead of the bilinear centre
            hit = np.flatnonzero(np.isfinite(depth))
            pts = c[None, :] + depth[hit, None] * dirs[hit]
            nn, dd = self.assign(pts)
            nn[~self.on_chart(nn, prim[hit])] = 0
            dd = np.where(self.on_chart(nn, prim[hit]), dd, np.inf)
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
                keep = ~has
                mixed &= keep  # footprint reads hit this texel by construction
                owner = np.concatenate([owner[keep], f_owner])
                f_taps = np.repeat(f_pix[:, None], 4, axis=1)
                f_w = np.zeros((f_pix.size, 4), np.float32)
                f_w[:, 0] = 1.0
                taps = np.concatenate([taps[keep], f_taps])
                tap_w = np.concatenate([tap_w[keep], f_w])
                order = np.argsort(owner, kind="stable")
                owner, taps, tap_w = owner[order], taps[order], tap_w[order]
                nsub = np.bincount(owner, minlength=k).astype(np.int64)
        return _ViewGeometry(idx=idx, pos=pos, frames=fr, wo=wo, taps=taps,
                             tap_w=tap_w.astype(np.float32), owner=owner, nsub=nsub,
                             mixed=mixed, n_in_view=n_in_view)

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
        nearest one steps into. Follows chart seams, where 3D neighbours are atlas strangers."""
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
        first = self.atlas_cell(nn[:, 0], pts)
        late = todo & (first >= 0)
        out[late] = first[late]
        dist[late] = np.linalg.norm(pts[late] - self.pos[first[late]], axis=1)
        return np.maximum(out, 0), np.where(out >= 0, dist, np.inf)

    def atlas_cell(self, near: I64, pts: F32) -> I64:
        """The texel whose atlas cell holds each point, starting from a nearby texel and
        stepping by the local atlas Jacobian (−1 where that cell is not a texel)."""
        inv = self.atlas_inv()
        x = np.einsum("nij,nj->ni", inv[near], pts - self.pos[near])  # (Δcol, Δrow)
        rc = self.ij[near] + np.rint(x[:, ::-1]).astype(np.int64)
        h, w = self.index_image.shape
        ok = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
        out = np.full(near.shape[0], -1, dtype=np.int64)
        out[ok] = self.index_image[rc[ok, 0], rc[ok, 1]]
        return out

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
            self._atlas_inv = np.linalg.pinv(jac).astype(np.float32)
        return self._atlas_inv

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

    def vignetting(self, sensor: _Sensor, sensor_id: str) -> F32 | None:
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
    t_pix = t_read = 0.0
    try:
        for b0 in range(0, len(shots), opt.batch_images):
            batch = shots[b0:b0 + opt.batch_images]
            cols: dict[str, list[NDArray[Any]]] = {k: [] for k in
                                                   ("texel", "image", "wi", "wo", "value", "weight")}
            for shot in batch:
                t0 = time.perf_counter()
                try:
                    img: hdrmod.HdrImage | None = source.read(shot)
                except (ImageReadError, OSError, ValueError) as exc:
                    img = None
                    warnings.append(f"image {shot.id} ({shot.images[0].file}): cannot be read "
                                    f"({exc}); its samples are masked")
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
    report.timings_s.update({"read_s": t_read, "view_geometry_s": geo.t_view,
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
    pos = vg.pos[sel]
    fr = vg.frames[sel]
    lp = np.asarray(light_pos, dtype=np.float32)
    to_l = lp[None, :] - pos
    d2 = np.einsum("ij,ij->i", to_l, to_l)
    to_l /= np.sqrt(d2)[:, None]
    wi = np.einsum("kij,kj->ki", fr, to_l).astype(np.float32)
    wo = vg.wo[sel]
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
            # sub-reads of the lit texels
            all_single = vg.owner.shape[0] == vg.idx.shape[0]
            if all_single:
                taps, tw = vg.taps[sel], vg.tap_w[sel]
            else:
                keep = lit[vg.owner]
                taps, tw = vg.taps[keep], vg.tap_w[keep]
            sub = np.zeros((taps.shape[0], 3), np.float32)
            sub_c = np.zeros(taps.shape[0], np.float32)
            sub_s = np.zeros(taps.shape[0], np.uint8)
            if all_ok:
                sub_c[:] = 1.0
            for j in range(4):
                tj, wj = taps[:, j], tw[:, j]
                if j and all_single is False and not wj.any():
                    continue
                sub += np.take(rad, tj, axis=0) * wj[:, None]
                if conf is not None:
                    sub_c += np.take(conf, tj) * wj
                    sub_s = np.maximum(sub_s, np.where(wj > 0, np.take(status, tj),
                                                       np.uint8(0)))
            if all_single:
                value, c_t, s_t = sub, sub_c, sub_s
            else:
                ns = vg.nsub[sel]
                starts = np.concatenate([[0], np.cumsum(ns)[:-1]])
                value = np.add.reduceat(sub, starts, axis=0) / ns[:, None].astype(np.float32)
                c_t = np.add.reduceat(sub_c, starts) / ns.astype(np.float32)
                s_t = np.maximum.reduceat(sub_s, starts)
            inten = np.where(intensity > 0, intensity, np.nan).astype(np.float32)
            value = value * (d2[:, None] / inten[None, :])
            bad_value = ~np.isfinite(value).all(axis=1)
            s_t = np.where(bad_value & (s_t == 0), np.uint8(hdrmod.INVALID), s_t)
            value[~np.isfinite(value)] = 0.0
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
        p, fr = geo.pos[lo:hi], geo.frames[lo:hi]

        def local(targets: F32) -> F32:
            d = targets[:, None, :] - p[None, :, :]
            d /= np.linalg.norm(d, axis=2, keepdims=True)
            return np.einsum("kij,vkj->vki", fr, d).astype(np.float32)

        return local(centres), local(lpos)

    dense = write_dense(store, view_ids, light_ids, pair_of_image, directions,
                        chunk_texels=opt.chunk_texels)
    return {"shape": list(dense.shape), "views": len(view_ids), "lights": len(light_ids),
            "chunk_texels": dense.chunk_texels, "observed": int(dense.group.attrs["observed"])}
