"""Synthetic captures of a known spatially varying material, rendered by ray casting.

What is rendered (one :class:`Scene` per rig kind, :data:`SCENES`)
    * ``dome``: a procedural closed "bumpy blob" (an icosphere displaced radially, with
      dents that cast shadows), fixed views on rings of a hemisphere × point lights; one
      image per (view, light) plus one all-lights registration image per view.
    * ``coaxial``: the same blob, a camera pose per image, one light at a fixed offset from
      the camera centre (in the camera frame).
    * ``planar``: a flat square swatch in the plane z = 0 (normal +z, tangent +x) under a dome.

Material: three analytic BRDFs blended per texel by weight maps (sum 1)::

    f(t, wi, wo) = Σ_m w_m(t) · [kd_m · albedo(t) / π + ggx_m(wi, wo)]

``matte`` is Lambert; ``plastic`` adds isotropic GGX (Cook–Torrance, height-correlated
Smith G, Schlick Fresnel, grey F0); ``brushed_metal`` is anisotropic GGX (α_x along the
tangent) with a coloured F0. The albedo has Voronoi cells and fine stripes (SIFT features).

Radiometry: pixel = exposure_s · f · I · cos θi / d² (linear, EXR float32), 0 where the ray
misses (dark background) or the point is in cast shadow (``test_occlusions`` toward the
light). One ray per pixel through the pixel centre; textures are looked up nearest-texel, so
a pixel equals ``ground_truth_brdf(texel, wi, wo) · cos θi · I / d²`` exactly (float32).

Conventions: COLMAP/OpenCV cameras (PINHOLE; pixel centres at +0.5), ``cam_from_world``
3×4; rig frame in metres, z up, the object centred at the origin. UVs are v-up like
Open3D's atlas: texel row = floor((1 − v)·T), column = floor(u·T), texel = row·T + column.
Local shading frame: interpolated vertex normal n = +z, tangent t = +x (∂p/∂u of the
triangle, orthogonalised against n), bitangent b = n × t.

Ground truth goes to ``ground_truth/`` (not listed in the manifest): ``mesh.ply``,
``geometry.npz`` (exact float64 vertices, normals, per-corner UVs, tangents),
``maps.npz`` (albedo, weights, texel validity), ``cameras.json`` (exact poses, intrinsics,
lights) and ``brdf.json`` (material parameters). :func:`load_ground_truth` reads it back.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from acquisition.camera import Camera
from acquisition.imageio import ResponseCurve, write_exr, write_ldr
from acquisition.manifest import (
    FORMAT_VERSION,
    BaselineReference,
    CaptureManifest,
    ColourEncoding,
    FileEntry,
    Geometry,
    Image,
    Light,
    RegistrationImage,
    Rig,
    Sensor,
    View,
    to_json,
)
from acquisition.o3dtensor import tensor
from acquisition.rig import RigKind, kinds_where, names, profile, rig_kind
from acquisition.texels import texel_centre_uv

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class SizePreset:
    image: int  # width = height, pixels
    n_views: int
    n_lights: int  # dome/planar only
    texture: int  # texture maps are texture × texture
    subdiv: int  # icosphere: 20·subdiv² triangles


SIZES: dict[str, SizePreset] = {
    "tiny": SizePreset(image=256, n_views=8, n_lights=4, texture=512, subdiv=16),
    "small": SizePreset(image=384, n_views=24, n_lights=12, texture=1024, subdiv=24),
    "medium": SizePreset(image=512, n_views=36, n_lights=16, texture=2048, subdiv=32),
}

#: The three BRDFs blended by the weight maps (see module docstring).
MATERIALS: list[dict[str, Any]] = [
    {"name": "matte", "kind": "lambert", "kd": 1.0},
    {"name": "plastic", "kind": "ggx", "kd": 0.85, "alpha_x": 0.18, "alpha_y": 0.18,
     "f0": [0.04, 0.04, 0.04]},
    {"name": "brushed_metal", "kind": "ggx_anisotropic", "kd": 0.1, "alpha_x": 0.08,
     "alpha_y": 0.35, "f0": [0.95, 0.72, 0.42]},
]

OBJECT_RADIUS = 0.1  # m, blob before displacement
SWATCH_SIZE = 0.1  # m, planar sample edge
BORDER = 0.2  # width of the dark Voronoi cell borders, in cell sizes
FINE_LO = 0.35  # fine stripes modulate the albedo between FINE_LO and 1
SHADOW_EPS = 1e-5  # m, shadow-ray origin offset along the face normal
LIGHT_DISTANCE = 0.8  # m, rig-frame point lights from the origin


@dataclass(frozen=True)
class Scene:
    """What the synthetic renderers put in front of one rig kind: the object, and where the
    cameras and lights are (how the lights move is the rig profile's ``light_frame``)."""

    #: ``bumpy_sphere`` (closed, radius OBJECT_RADIUS) or ``swatch`` (flat, SWATCH_SIZE)
    object: Literal["bumpy_sphere", "swatch"]
    #: m, from the origin to every camera centre
    camera_distance: float
    #: deg, elevations of the view rings: for up to 16 views, and for more
    view_rings: tuple[tuple[float, ...], tuple[float, ...]]
    #: deg, azimuth step between the views of a ring; None: the renderer's ``view_step_deg``
    view_step_deg: float | None
    #: m, Voronoi cell size and smooth-region scale of the texel maps
    cell_size: float
    region_size: float
    #: deg, elevation band of rig-frame point lights (``light_frame == "rig"``)
    light_elevations: tuple[float, float] = (12.0, 75.0)
    #: m, the light's offset in the camera frame (``light_frame == "camera"``)
    light_offset: tuple[float, float, float] = (0.0, -0.03, 0.0)

    def mesh(self, subdiv: int, texture: int, seed: int) -> tuple[F64, NDArray[np.int64], F64]:
        """The object's vertices, triangles and per-corner UVs."""
        return _swatch() if self.object == "swatch" else _bumpy_sphere(subdiv, texture, seed)

    def view_centres(self, n: int, view_step_deg: float) -> list[F64]:
        """The centres of ``n`` cameras, on rings round the z axis."""
        rings = self.view_rings[0] if n <= 16 else self.view_rings[1]
        return _ring_centres(n, self.camera_distance, rings, self.view_step_deg or view_step_deg)

    def focal(self, width: int) -> float:
        """Focal length (px) at which the object fills 84 % of an image ``width`` wide."""
        if self.object == "swatch":
            half_angle = math.atan(SWATCH_SIZE / 2 / self.camera_distance)
        else:
            half_angle = math.asin(OBJECT_RADIUS / self.camera_distance)
        return 0.42 * width / math.tan(half_angle)

    def light_positions(self, n: int) -> list[F64]:
        """Positions of ``n`` rig-frame point lights (golden-angle spiral in the band)."""
        return _light_positions(n, LIGHT_DISTANCE, *self.light_elevations)

    def object_meta(self, n_triangles: int) -> dict[str, Any]:
        """The ground truth's description of the object."""
        if self.object == "swatch":
            return {"kind": "swatch", "size_m": SWATCH_SIZE}
        return {"kind": "bumpy_sphere", "radius_m": OBJECT_RADIUS, "centre": [0.0, 0.0, 0.0],
                "triangles": n_triangles}


#: The scene of every rig kind (a new kind needs one; tests/unit/test_rig_profile.py checks).
SCENES: dict[RigKind, Scene] = {
    RigKind.DOME: Scene("bumpy_sphere", 0.6, ((25.0, 45.0), (20.0, 40.0, 60.0)), None,
                        cell_size=0.005, region_size=0.06, light_elevations=(12.0, 75.0)),
    RigKind.COAXIAL: Scene("bumpy_sphere", 0.5, ((25.0, 45.0), (20.0, 40.0, 60.0)), None,
                           cell_size=0.005, region_size=0.06, light_offset=(0.0, -0.03, 0.0)),
    RigKind.PLANAR: Scene("swatch", 0.5, ((50.0, 72.0), (50.0, 72.0)), 360.0,
                          cell_size=0.003, region_size=0.03, light_elevations=(20.0, 80.0)),
}


# ============================================================================ BRDF


def _ggx_spec(wi: F64, wo: F64, ax: float, ay: float, f0: F64) -> F64:
    """Anisotropic GGX microfacet term, local frame; wi, wo (N,3) with z > 0. → (N,3)."""
    h = wi + wo
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    d = 1.0 / (math.pi * ax * ay * ((h[:, 0] / ax) ** 2 + (h[:, 1] / ay) ** 2 + h[:, 2] ** 2) ** 2)

    def lam(w: F64) -> F64:
        z2 = np.maximum(w[:, 2] ** 2, 1e-12)
        return 0.5 * (-1.0 + np.sqrt(1.0 + ((ax * w[:, 0]) ** 2 + (ay * w[:, 1]) ** 2) / z2))

    g = 1.0 / (1.0 + lam(wi) + lam(wo))
    cos_d = np.clip(np.sum(h * wi, axis=1), 0.0, 1.0)
    fres = f0[None, :] + (1.0 - f0[None, :]) * ((1.0 - cos_d) ** 5)[:, None]
    return (d * g / (4.0 * wi[:, 2] * wo[:, 2]))[:, None] * fres


def evaluate_brdf(albedo: F64, weights: F64, wi: F64, wo: F64,
                  materials: Sequence[dict[str, Any]] = MATERIALS) -> F64:
    """Blended BRDF (N,3) for per-sample albedo (N,3), weights (N,M), local wi, wo (N,3)."""
    wi = np.asarray(wi, dtype=np.float64).reshape(-1, 3)
    wo = np.asarray(wo, dtype=np.float64).reshape(-1, 3)
    wi = wi / np.linalg.norm(wi, axis=1, keepdims=True)
    wo = wo / np.linalg.norm(wo, axis=1, keepdims=True)
    out = np.zeros((wi.shape[0], 3))
    ok = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    if not ok.any():
        return out
    a, w, i, o = albedo[ok], weights[ok], wi[ok], wo[ok]
    acc = np.zeros((i.shape[0], 3))
    for m, mat in enumerate(materials):
        f = mat["kd"] * a / math.pi
        if "f0" in mat:
            f = f + _ggx_spec(i, o, mat["alpha_x"], mat["alpha_y"], np.asarray(mat["f0"]))
        acc += w[:, m : m + 1] * f
    out[ok] = acc
    return out


# ============================================================================ geometry


def _icosahedron() -> tuple[F64, NDArray[np.int64]]:
    p = (1.0 + math.sqrt(5.0)) / 2.0
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p],
                  [0, -1, -p], [0, 1, -p], [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]],
                 dtype=np.float64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    for k, (a, b, c) in enumerate(f):
        if np.dot(np.cross(v[b] - v[a], v[c] - v[a]), v[a] + v[b] + v[c]) < 0:
            f[k] = (a, c, b)
    return v, f


def _displacement(rng: np.random.Generator) -> Any:
    """A smooth radial displacement r(d) / R, d unit directions (N,3)."""
    ks = rng.normal(size=(5, 3))
    ks /= np.linalg.norm(ks, axis=1, keepdims=True)
    omegas = rng.uniform(2.0, 4.5, size=5)
    phases = rng.uniform(0, 2 * math.pi, size=5)
    amps = rng.uniform(0.02, 0.035, size=5)
    dents = rng.normal(size=(4, 3))
    dents /= np.linalg.norm(dents, axis=1, keepdims=True)
    # keep at least two dents on the upper hemisphere, where the dome sees them
    dents[:2, 2] = np.abs(dents[:2, 2]) + 0.6
    dents /= np.linalg.norm(dents, axis=1, keepdims=True)

    def r(d: F64) -> F64:
        s = np.ones(d.shape[0])
        for k, w, ph, a in zip(ks, omegas, phases, amps, strict=True):
            s += a * np.sin(w * (d @ k) + ph)
        for c in dents:
            s -= 0.18 * np.exp(-(1.0 - d @ c) / 0.025)
        return np.maximum(s, 0.5)

    return r


def _bumpy_sphere(subdiv: int, texture: int, seed: int) -> tuple[F64, NDArray[np.int64], F64]:
    """Closed mesh: vertices (V,3), triangles (F,3), per-corner UVs (F,3,2) (v up).

    Each of the 20 icosahedron faces is one UV chart, in a 5×4 grid of cells."""
    base_v, base_f = _icosahedron()
    n = subdiv
    index: dict[tuple[tuple[int, int], ...], int] = {}
    positions: list[F64] = []

    def vid(weights: dict[int, int]) -> int:
        key = tuple(sorted((b, w) for b, w in weights.items() if w))
        got = index.get(key)
        if got is None:
            p = np.zeros(3)
            for b, w in key:
                p = p + (w / n) * base_v[b]
            got = index[key] = len(positions)
            positions.append(p / np.linalg.norm(p))
        return got

    pad_u, pad_v = 2.5 * 5 / texture, 2.5 * 4 / texture
    corner = np.array([[pad_u, pad_v], [1 - pad_u, pad_v], [0.5, 1 - pad_v]])
    tris: list[tuple[int, int, int]] = []
    uvs: list[F64] = []
    for fi, (a, b, c) in enumerate(base_f):
        cell = np.array([fi % 5, fi // 5], dtype=np.float64)
        grid: dict[tuple[int, int], tuple[int, F64]] = {}
        for i in range(n + 1):
            for j in range(n + 1 - i):
                bary = np.array([n - i - j, i, j], dtype=np.float64) / n
                uv = (cell + bary @ corner) / np.array([5.0, 4.0])
                grid[(i, j)] = (vid({int(a): n - i - j, int(b): i, int(c): j}), uv)
        for i in range(n):
            for j in range(n - i):
                for tri in (((i, j), (i + 1, j), (i, j + 1)),
                            ((i + 1, j), (i + 1, j + 1), (i, j + 1))):
                    if all(k in grid for k in tri):
                        tris.append(tuple(grid[k][0] for k in tri))  # type: ignore[arg-type]
                        uvs.append(np.stack([grid[k][1] for k in tri]))
    dirs = np.asarray(positions)
    radius = _displacement(np.random.default_rng(seed))(dirs)
    verts = dirs * (OBJECT_RADIUS * radius)[:, None]
    return verts, np.asarray(tris, dtype=np.int64), np.asarray(uvs)


def _swatch() -> tuple[F64, NDArray[np.int64], F64]:
    s = SWATCH_SIZE / 2
    verts = np.array([[-s, -s, 0.0], [s, -s, 0.0], [s, s, 0.0], [-s, s, 0.0]])
    tris = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)
    uv_v = (verts[:, :2] + s) / SWATCH_SIZE
    return verts, tris, uv_v[tris]


def _vertex_normals(verts: F64, tris: NDArray[np.int64]) -> F64:
    fn = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
    vn = np.zeros_like(verts)
    for k in range(3):
        np.add.at(vn, tris[:, k], fn)
    return vn / np.linalg.norm(vn, axis=1, keepdims=True)


def _triangle_tangents(verts: F64, tris: NDArray[np.int64], uvs: F64) -> F64:
    """∂p/∂u per triangle (F,3), normalised."""
    e1 = verts[tris[:, 1]] - verts[tris[:, 0]]
    e2 = verts[tris[:, 2]] - verts[tris[:, 0]]
    d1 = uvs[:, 1] - uvs[:, 0]
    d2 = uvs[:, 2] - uvs[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    t = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / det[:, None]
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def _rasterise_uv(uvs: F64, texture: int) -> tuple[NDArray[np.int64], F64]:
    """Which triangle owns each texel centre, and its barycentrics. −1 where none."""
    tri_id = np.full((texture, texture), -1, dtype=np.int64)
    bary = np.zeros((texture, texture, 3))
    px = np.empty_like(uvs)
    px[..., 0] = uvs[..., 0] * texture - 0.5  # column coordinate of texel centres
    px[..., 1] = (1.0 - uvs[..., 1]) * texture - 0.5  # row coordinate
    for f in range(uvs.shape[0]):
        p = px[f]
        c0, c1 = int(max(0, math.floor(p[:, 0].min()))), int(min(texture - 1, math.ceil(p[:, 0].max())))
        r0, r1 = int(max(0, math.floor(p[:, 1].min()))), int(min(texture - 1, math.ceil(p[:, 1].max())))
        if c1 < c0 or r1 < r0:
            continue
        cc, rr = np.meshgrid(np.arange(c0, c1 + 1), np.arange(r0, r1 + 1))
        m = np.array([[p[1, 0] - p[0, 0], p[2, 0] - p[0, 0]], [p[1, 1] - p[0, 1], p[2, 1] - p[0, 1]]])
        inv = np.linalg.inv(m)
        q = np.stack([cc.ravel() - p[0, 0], rr.ravel() - p[0, 1]])
        b12 = inv @ q
        b = np.stack([1 - b12[0] - b12[1], b12[0], b12[1]], axis=1)
        inside = (b >= -1e-9).all(axis=1)
        r_in, c_in = rr.ravel()[inside], cc.ravel()[inside]
        tri_id[r_in, c_in] = f
        bary[r_in, c_in] = b[inside]
    return tri_id, bary


# ============================================================================ textures


def _sinusoids(rng: np.random.Generator, n: int, wl_min: float, wl_max: float) -> Any:
    k = rng.normal(size=(n, 3))
    k /= np.linalg.norm(k, axis=1, keepdims=True)
    k *= (2 * math.pi / rng.uniform(wl_min, wl_max, size=n))[:, None]
    ph = rng.uniform(0, 2 * math.pi, size=n)

    def f(p: F64) -> F64:
        return np.sin(p @ k.T + ph).sum(axis=1) / math.sqrt(n)

    return f


def _make_maps(points: F64, valid: NDArray[np.bool_], cell_size: float, region_scale: float,
               seed: int) -> tuple[F64, F64]:
    """Albedo (N,3) and material weights (N,3) at texel positions (N,3)."""
    rng = np.random.default_rng([seed, 7])
    n = points.shape[0]
    palette = np.array([[0.75, 0.55, 0.35], [0.35, 0.55, 0.75], [0.8, 0.8, 0.7],
                        [0.55, 0.7, 0.35], [0.7, 0.35, 0.4]])
    region = _sinusoids(rng, 6, 1.5 * region_scale, 3.0 * region_scale)(points)
    pos = np.clip((region + 1.5) / 3.0, 0.0, 0.999) * (len(palette) - 1)
    lo = np.floor(pos).astype(np.int64)
    frac = (pos - lo)[:, None]
    base = palette[lo] * (1 - frac) + palette[np.minimum(lo + 1, len(palette) - 1)] * frac

    vidx = np.flatnonzero(valid)
    area_texels = max(1, vidx.size)
    n_cells = max(16, int(area_texels * _texel_area(points, valid) / (cell_size**2)))
    seeds = points[vidx[rng.choice(vidx.size, size=min(n_cells, vidx.size), replace=False)]]
    dd, nearest = cKDTree(seeds).query(points, k=2)
    cell = nearest[:, 0]
    bright = rng.uniform(0.25, 1.0, size=(seeds.shape[0],))
    tint = rng.uniform(0.75, 1.25, size=(seeds.shape[0], 3))
    fine = np.tanh(2.0 * _sinusoids(rng, 10, 1.5 * cell_size, 4.0 * cell_size)(points))
    # dark cell borders: corners and edges for feature detectors
    border = np.clip((dd[:, 1] - dd[:, 0]) / (BORDER * cell_size), 0.0, 1.0)
    shade = bright[cell] * (0.35 + 0.65 * border) * (FINE_LO + (1 - FINE_LO) * 0.5 * (1 + fine))
    albedo = base * (shade[:, None] * tint[cell])
    albedo = np.clip(albedo, 0.02, 0.95)

    fields = np.stack([_sinusoids(rng, 5, 0.8 * region_scale, 2.0 * region_scale)(points)
                       for _ in range(3)], axis=1)
    logits = 5.0 * (fields + np.array([0.6, 0.0, -0.1]))
    logits -= logits.max(axis=1, keepdims=True)
    weights = np.exp(logits)
    weights /= weights.sum(axis=1, keepdims=True)
    assert weights.shape == (n, 3)
    return albedo, weights


def _texel_area(points: F64, valid: NDArray[np.bool_]) -> float:
    """Mean surface area of one texel (m²), from neighbour spacing on the grid."""
    t = int(round(math.sqrt(points.shape[0])))
    p = points.reshape(t, t, 3)
    v = valid.reshape(t, t)
    du = np.linalg.norm(p[:, 1:] - p[:, :-1], axis=2)[v[:, 1:] & v[:, :-1]]
    dv = np.linalg.norm(p[1:] - p[:-1], axis=2)[v[1:] & v[:-1]]
    return float(np.median(du) * np.median(dv)) if du.size and dv.size else 1e-6


# ============================================================================ ground truth


@dataclass
class GroundTruth:
    """The known scene of a synthetic capture: mesh, texel maps, BRDFs, cameras, lights."""

    rig: str
    vertices: F64  # (V,3) metres, rig frame
    triangles: NDArray[np.int64]  # (F,3)
    vertex_normals: F64  # (V,3)
    triangle_uvs: F64  # (F,3,2), v up
    triangle_tangents: F64  # (F,3), ∂p/∂u
    albedo: NDArray[np.float32]  # (T,T,3)
    weights: NDArray[np.float32]  # (T,T,M)
    texel_valid: NDArray[np.bool_]  # (T,T): texel centre lies inside a triangle
    materials: list[dict[str, Any]]
    cameras: dict[str, dict[str, Any]] = field(default_factory=dict)
    lights: dict[str, dict[str, Any]] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    _scene: Any = field(default=None, repr=False)

    # ---- texels
    @property
    def texture_size(self) -> int:
        return int(self.albedo.shape[0])

    def texel_of_uv(self, uv: NDArray[np.floating]) -> NDArray[np.int64]:
        t = self.texture_size
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        col = np.clip(np.floor(uv[:, 0] * t), 0, t - 1).astype(np.int64)
        row = np.clip(np.floor((1.0 - uv[:, 1]) * t), 0, t - 1).astype(np.int64)
        return row * t + col

    def uv_of_texel(self, texel: NDArray[np.integer]) -> F64:
        t = self.texture_size
        texel = np.asarray(texel, dtype=np.int64).reshape(-1)
        row, col = np.divmod(texel, t)
        return texel_centre_uv(row, col, (t, t))

    def brdf(self, texel_or_uv: NDArray[Any], wi: NDArray[np.floating],
             wo: NDArray[np.floating]) -> F64:
        """BRDF (N,3) at texels (int array (N,)) or UVs (float array (N,2)), local frame."""
        x = np.asarray(texel_or_uv)
        texel = self.texel_of_uv(x) if x.dtype.kind == "f" else x.astype(np.int64).reshape(-1)
        a = self.albedo.reshape(-1, 3)[texel].astype(np.float64)
        w = self.weights.reshape(-1, self.weights.shape[2])[texel].astype(np.float64)
        return evaluate_brdf(a, w, np.asarray(wi), np.asarray(wo), self.materials)

    # ---- surface
    def scene(self) -> o3d.t.geometry.RaycastingScene:
        if self._scene is None:
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = tensor(self.vertices.astype(np.float32))
            mesh.triangle.indices = tensor(self.triangles.astype(np.uint32))
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(mesh)
            self._scene = scene
        return self._scene

    def surface(self, primitive_ids: NDArray[np.integer], bary_uv: NDArray[np.floating]) -> dict[str, F64]:
        """Point, frame, UV and texel at triangle ``primitive_ids`` with Open3D barycentrics
        (u, v): p = (1−u−v)·p0 + u·p1 + v·p2."""
        prim = np.asarray(primitive_ids, dtype=np.int64).reshape(-1)
        uv = np.asarray(bary_uv, dtype=np.float64).reshape(-1, 2)
        w = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        tri = self.triangles[prim]
        p = np.einsum("nk,nkd->nd", w, self.vertices[tri])
        n = np.einsum("nk,nkd->nd", w, self.vertex_normals[tri])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        t = self.triangle_tangents[prim]
        t = t - np.sum(t * n, axis=1, keepdims=True) * n
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        b = np.cross(n, t)
        tex_uv = np.einsum("nk,nkd->nd", w, self.triangle_uvs[prim])
        e1 = self.vertices[tri[:, 1]] - self.vertices[tri[:, 0]]
        e2 = self.vertices[tri[:, 2]] - self.vertices[tri[:, 0]]
        ng = np.cross(e1, e2)
        ng /= np.linalg.norm(ng, axis=1, keepdims=True)
        return {"point": p, "normal": n, "tangent": t, "bitangent": b, "uv": tex_uv,
                "texel": self.texel_of_uv(tex_uv), "face_normal": ng}

    def closest(self, points: NDArray[np.floating]) -> dict[str, F64]:
        """:meth:`surface` at the closest mesh points, plus ``distance``."""
        q = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        ans = self.scene().compute_closest_points(tensor(q))
        out = self.surface(ans["primitive_ids"].numpy(), ans["primitive_uvs"].numpy())
        out["distance"] = np.linalg.norm(out["point"] - q, axis=1)
        return out

    def to_local(self, frame: dict[str, F64], d: NDArray[np.floating]) -> F64:
        d = np.asarray(d, dtype=np.float64).reshape(-1, 3)
        return np.stack([np.sum(d * frame["tangent"], axis=1), np.sum(d * frame["bitangent"], axis=1),
                         np.sum(d * frame["normal"], axis=1)], axis=1)

    def brdf_world(self, points: NDArray[np.floating], wi_world: NDArray[np.floating],
                   wo_world: NDArray[np.floating]) -> F64:
        """BRDF at the surface points closest to ``points``, directions in the rig frame."""
        fr = self.closest(points)
        return self.brdf(fr["texel"], self.to_local(fr, wi_world), self.to_local(fr, wo_world))

    def occluded(self, points: NDArray[np.floating], face_normals: NDArray[np.floating],
                 light_position: NDArray[np.floating]) -> NDArray[np.bool_]:
        """Cast-shadow test as the renderer does it (origin offset along the face normal)."""
        o = np.asarray(points, dtype=np.float64) + SHADOW_EPS * np.asarray(face_normals)
        d = np.asarray(light_position, dtype=np.float64)[None, :] - o
        rays = np.concatenate([o, d], axis=1).astype(np.float32)
        return self.scene().test_occlusions(tensor(rays), tnear=0.0, tfar=1.0).numpy()

    def camera_rays(self, view: str) -> tuple[F64, F64]:
        """World ray origins and unit directions (H·W, 3) through every pixel centre."""
        cam = self.cameras[view]
        return pixel_rays(np.asarray(cam["K"]), np.asarray(cam["cam_from_world"]), cam["width"],
                          cam["height"], cam.get("distortion"))

    def cast(self, view: str) -> dict[str, Any]:
        """Ray-cast a view: ``hit`` (H,W) and the :meth:`surface` of every hit pixel."""
        o, d = self.camera_rays(view)
        rays = np.concatenate([o, d], axis=1).astype(np.float32)
        ans = self.scene().cast_rays(tensor(rays))
        hit = np.isfinite(ans["t_hit"].numpy())
        surf = self.surface(ans["primitive_ids"].numpy()[hit], ans["primitive_uvs"].numpy()[hit])
        cam = self.cameras[view]
        surf["hit"] = hit.reshape(cam["height"], cam["width"])
        return surf


def pixel_rays(K: F64, cam_from_world: F64, width: int, height: int,
               distortion: Sequence[float] | None = None) -> tuple[F64, F64]:
    """World origins and unit directions (H·W, 3) of the rays through every pixel centre,
    row-major (:meth:`acquisition.camera.Camera.rays`)."""
    dist = np.zeros(4) if distortion is None else np.asarray(distortion, dtype=np.float64)
    return Camera(np.asarray(K, dtype=np.float64), dist,
                  np.asarray(cam_from_world, dtype=np.float64), width, height).rays()


def load_ground_truth(directory: str | Path) -> GroundTruth:
    """Load ``ground_truth/``, given it, the capture folder, or the manifest path."""
    root = Path(directory)
    if root.is_file():  # the manifest
        root = root.parent
    if (root / "ground_truth").is_dir():
        root = root / "ground_truth"
    geo = np.load(root / "geometry.npz")
    maps = np.load(root / "maps.npz")
    brdf = json.loads((root / "brdf.json").read_text())
    cams = json.loads((root / "cameras.json").read_text())
    return GroundTruth(
        rig=brdf["rig"], vertices=geo["vertices"], triangles=geo["triangles"],
        vertex_normals=geo["vertex_normals"], triangle_uvs=geo["triangle_uvs"],
        triangle_tangents=geo["triangle_tangents"], albedo=maps["albedo"],
        weights=maps["weights"], texel_valid=maps["texel_valid"], materials=brdf["materials"],
        cameras=cams["views"], lights=cams["lights"], meta=brdf,
    )


def ground_truth_brdf(gt: GroundTruth | str | Path, texel_or_uv: NDArray[Any],
                      wi: NDArray[np.floating], wo: NDArray[np.floating]) -> F64:
    """``GroundTruth.brdf`` for a loaded ground truth or its folder."""
    g = gt if isinstance(gt, GroundTruth) else load_ground_truth(gt)
    return g.brdf(texel_or_uv, wi, wo)


def texel_points(verts: F64, tris: NDArray[np.int64], uvs: F64,
                 texture: int) -> tuple[F64, NDArray[np.bool_]]:
    """Surface point of every texel centre (T·T, 3) and texel validity (T, T).

    Padding texels (centre outside every triangle) take the nearest valid texel's point."""
    tri_id, bary = _rasterise_uv(uvs, texture)
    valid = tri_id >= 0
    _, (ri, ci) = ndimage.distance_transform_edt(~valid, return_indices=True)
    tri_f, bary_f = tri_id[ri, ci], bary[ri, ci]
    pts = np.einsum("hwk,hwkd->hwd", bary_f, verts[tris[tri_f]]).reshape(-1, 3)
    return pts, valid


def _build_ground_truth(rig: RigKind, preset: SizePreset, texture: int, seed: int) -> GroundTruth:
    scene = SCENES[rig]
    verts, tris, uvs = scene.mesh(preset.subdiv, texture, seed)
    vn = _vertex_normals(verts, tris)
    tan = _triangle_tangents(verts, tris, uvs)
    pts, valid = texel_points(verts, tris, uvs, texture)
    albedo, weights = _make_maps(pts, valid.ravel(), scene.cell_size, scene.region_size, seed)
    return GroundTruth(
        rig=rig.value, vertices=verts, triangles=tris, vertex_normals=vn, triangle_uvs=uvs,
        triangle_tangents=tan, albedo=albedo.reshape(texture, texture, 3).astype(np.float32),
        weights=weights.reshape(texture, texture, 3).astype(np.float32), texel_valid=valid,
        materials=[dict(m) for m in MATERIALS],
    )


# ============================================================================ rig layout


def look_at(centre: F64, target: F64 = np.zeros(3)) -> F64:
    """cam_from_world (3×4) of a camera at ``centre`` looking at ``target``, image-up ≈ +z."""
    z = target - centre
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    y = -(up - np.dot(up, z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    r = np.stack([x, y, z])
    return np.concatenate([r, (-r @ centre)[:, None]], axis=1)


def _sph(radius: float, elev_deg: float, az_deg: float) -> F64:
    e, a = math.radians(elev_deg), math.radians(az_deg)
    return radius * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def _ring_centres(n: int, radius: float, elevations: Sequence[float], step_deg: float) -> list[F64]:
    per = math.ceil(n / len(elevations))
    step = min(step_deg, 360.0 / per)
    out = []
    for r, e in enumerate(elevations):
        for k in range(per):
            out.append(_sph(radius, e, k * step + (step / 2 if r % 2 else 0.0)))
    return out[:n]


def _light_positions(n: int, radius: float, e_min: float, e_max: float) -> list[F64]:
    golden = 180.0 * (3.0 - math.sqrt(5.0))
    return [_sph(radius, e_min + (e_max - e_min) * (k + 0.5) / n, 20.0 + k * golden) for k in range(n)]


# ============================================================================ rendering


def _perturb(pose: F64, rng: np.random.Generator, angle_deg: float, shift: float) -> F64:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rot, _ = cv2.Rodrigues(axis * math.radians(angle_deg))
    r = rot @ pose[:, :3]
    c = -pose[:, :3].T @ pose[:, 3] + rng.normal(size=3) * shift
    return np.concatenate([r, (-r @ c)[:, None]], axis=1)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _write_ply(path: Path, verts: F64, normals: F64, tris: NDArray[np.int64]) -> None:
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment matacq synthetic ground truth\n"
        f"element vertex {verts.shape[0]}\nproperty float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        f"element face {tris.shape[0]}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    v = np.concatenate([verts, normals], axis=1).astype("<f4")
    f = np.zeros(tris.shape[0], dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"] = 3
    f["i"] = tris
    with path.open("wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())


def _shade(gt: GroundTruth, surf: dict[str, F64], cam_centre: F64, light_pos: F64,
           intensity: F64) -> F64:
    """Radiance (N,3) of hit points toward the camera under one point light."""
    p = surf["point"]
    to_l = light_pos[None, :] - p
    d2 = np.sum(to_l**2, axis=1)
    wi_w = to_l / np.sqrt(d2)[:, None]
    wo_w = cam_centre[None, :] - p
    wo_w /= np.linalg.norm(wo_w, axis=1, keepdims=True)
    wi, wo = gt.to_local(surf, wi_w), gt.to_local(surf, wo_w)
    f = gt.brdf(surf["texel"], wi, wo)
    lit = ~gt.occluded(p, surf["face_normal"], light_pos)
    cos_i = np.maximum(wi[:, 2], 0.0)
    return f * (intensity[None, :] * (cos_i * lit / d2)[:, None])


#: what the manifest says of the views' poses (``render_capture(poses=…)``)
PoseMode = Literal["known", "approximate", "unknown"]
#: whether and how the mesh is uploaded with the capture (``render_capture(geometry=…)``)
GeometryMode = Literal["none", "rig", "unknown"]


def render_capture(
    rig: RigKind | str,
    out_dir: str | Path,
    size: str = "tiny",
    seed: int = 0,
    hdr: bool = True,
    brackets: Sequence[float] | None = None,
    noise: float = 0.0,
    *,
    n_views: int | None = None,
    n_lights: int | None = None,
    image_size: int | None = None,
    texture_size: int | None = None,
    poses: PoseMode = "known",
    geometry: GeometryMode = "none",
    registration: bool = True,
    distortion: Sequence[float] | None = None,
    view_step_deg: float = 18.0,
    half: bool = False,
    albedo: Literal["textured", "uniform"] = "textured",
) -> Path:
    """Render a synthetic capture into ``out_dir``; returns the path of ``manifest.json``.

    ``brackets``: exposure times (s) of LDR 8-bit PNGs through a known response curve
    (``response.csv``), e.g. ``(1/16, 1/4, 1)``; with ``hdr`` the EXRs are written too.
    ``noise``: Gaussian pixel noise, std = noise · (value + 0.01), seeded.
    ``poses``: what the manifest says about view poses (the ground truth is always exact);
    ``'approximate'`` perturbs them by ~0.5° / 3 mm; ``'unknown'`` (only for rig kinds
    that do not need view poses: coaxial) omits them and adds a baseline scale reference. ``geometry``: also upload the mesh as
    ``scan.ply``, in the rig frame or moved by a known rigid transform (``'unknown'``).
    ``distortion``: OPENCV (k1, k2, p1, p2) lens distortion of the sensor.
    ``albedo='uniform'``: a constant grey albedo (a weakly textured object for SfM failure
    tests); the material weights still vary.
    """
    kind = rig_kind(rig)
    prof, scene = profile(kind), SCENES[kind]
    if size not in SIZES:
        raise ValueError(f"unknown size {size!r} ({', '.join(SIZES)})")
    if not hdr and not brackets:
        raise ValueError("hdr=False needs brackets (exposure times of the LDR images)")
    if poses == "unknown" and prof.needs_view_poses:
        raise ValueError("poses='unknown' is only valid for "
                         f"{names(kinds_where(lambda p: not p.needs_view_poses))} rigs")
    preset = SIZES[size]
    width = height = image_size or preset.image
    texture = texture_size or preset.texture
    nv = n_views or preset.n_views
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ground_truth").mkdir(exist_ok=True)

    gt = _build_ground_truth(kind, preset, texture, seed)
    if albedo == "uniform":
        gt.albedo[...] = np.float32(0.5)
    elif albedo != "textured":
        raise ValueError(f"unknown albedo {albedo!r} (textured, uniform)")

    # ---- cameras and lights
    centres = scene.view_centres(nv, view_step_deg)
    focal = scene.focal(width)
    k_mat = np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
    dist_coeffs = list(distortion) if distortion is not None else None
    rng = np.random.default_rng([seed, 11])
    view_ids = [f"v{i:03d}" for i in range(nv)]
    for vid, c in zip(view_ids, centres, strict=True):
        gt.cameras[vid] = {"K": k_mat.tolist(), "cam_from_world": look_at(c).tolist(),
                           "width": width, "height": height, "sensor": "cam",
                           "distortion": dist_coeffs}
    if prof.light_frame == "camera":
        gt.lights["coax"] = {"offset": list(scene.light_offset), "intensity": [0.62, 0.6, 0.57]}
    else:
        nl = n_lights or preset.n_lights
        for k, pos in enumerate(scene.light_positions(nl)):
            tint = 1.0 + 0.05 * rng.uniform(-1, 1, size=3)
            gt.lights[f"l{k:03d}"] = {"position": pos.tolist(), "intensity": (2.2 * tint).tolist()}

    response = ResponseCurve.synthetic() if brackets else None
    noise_rng = np.random.default_rng([seed, 13])
    files: list[FileEntry] = []
    images: list[Image] = []
    regs: list[RegistrationImage] = []

    def add_file(rel: str, role: str, media: str) -> None:
        p = out / rel
        files.append(FileEntry(path=rel, size=p.stat().st_size, sha256=_sha256(p),
                               media_type=media, role=role))  # type: ignore[arg-type]

    def noisy(x: F64) -> F64:
        if noise <= 0:
            return x
        return np.maximum(x + noise * (x + 0.01) * noise_rng.normal(size=x.shape), 0.0)

    def emit(rel_stem: str, radiance: F64, view: str, light: str | None, role: str) -> None:
        if hdr or role != "image":
            rel = f"{rel_stem}.exr"
            write_exr(out / rel, noisy(radiance).astype(np.float32), half=half)
            add_file(rel, role, "image/x-exr")
            if role == "image":
                images.append(Image(file=rel, view=view, light=light or "", exposure_s=1.0))
            else:
                regs.append(RegistrationImage(file=rel, view=view, exposure_s=1.0))
        for b, t in enumerate(brackets or []):
            if role != "image":
                break
            assert response is not None
            rel = f"{rel_stem}_b{b}.png"
            codes = response.encode(np.clip(noisy(radiance) * t, 0.0, 1.0))
            write_ldr(out / rel, codes, bits=8)
            add_file(rel, role, "image/png")
            images.append(Image(file=rel, view=view, light=light or "", exposure_s=float(t),
                                bracket=f"{view}/{light}"))

    (out / "images").mkdir(exist_ok=True)
    # an all-lights registration image per view, where there are several lights to switch on
    all_lights = registration and prof.light_frame == "rig"
    if all_lights:
        (out / "registration").mkdir(exist_ok=True)
    for vid in view_ids:
        cam = gt.cameras[vid]
        surf = gt.cast(vid)
        hit = surf["hit"].ravel()
        pose = np.asarray(cam["cam_from_world"])
        centre = -pose[:, :3].T @ pose[:, 3]
        total = np.zeros((height * width, 3))
        for lid, light in gt.lights.items():
            if "offset" in light:
                lpos = pose[:, :3].T @ (np.asarray(light["offset"]) - pose[:, 3])
            else:
                lpos = np.asarray(light["position"])
            img = np.zeros((height * width, 3))
            img[hit] = _shade(gt, surf, centre, lpos, np.asarray(light["intensity"]))
            total += img
            emit(f"images/{vid}_{lid}", img.reshape(height, width, 3), vid, lid, "image")
        if all_lights:
            emit(f"registration/{vid}_all", total.reshape(height, width, 3), vid, None,
                 "registration")

    # ---- optional uploaded scan
    geo_entry = None
    if geometry != "none":
        verts = gt.vertices
        if geometry == "unknown":
            move = _perturb(np.concatenate([np.eye(3), np.zeros((3, 1))], axis=1),
                            np.random.default_rng([seed, 17]), 25.0, 0.05)
            verts = verts @ move[:, :3].T + move[:, 3]
            gt.meta["scan_from_world"] = move.tolist()
            normals = gt.vertex_normals @ move[:, :3].T
        else:
            normals = gt.vertex_normals
        _write_ply(out / "scan.ply", verts, normals, gt.triangles)
        add_file("scan.ply", "geometry", "application/x-ply")
        geo_entry = Geometry(file="scan.ply", format="ply", frame=geometry)
    colour = ColourEncoding()
    if response is not None:
        response.to_file(out / "response.csv")
        add_file("response.csv", "response_curve", "text/csv")
        colour = ColourEncoding(encoding="response_curve", response_curve="response.csv")

    # ---- manifest
    pose_rng = np.random.default_rng([seed, 19])
    views = []
    for vid in view_ids:
        exact = np.asarray(gt.cameras[vid]["cam_from_world"])
        if poses == "unknown":
            views.append(View(id=vid, sensor="cam", pose="unknown"))
            continue
        m = _perturb(exact, pose_rng, 0.5, 0.003) if poses == "approximate" else exact
        views.append(View(id=vid, sensor="cam", pose=poses, cam_from_world=m.tolist()))
    if dist_coeffs is None:
        sensor = Sensor(id="cam", model="PINHOLE", width=width, height=height,
                        params=[focal, focal, width / 2, height / 2])
    else:
        dc = (dist_coeffs + [0.0] * 4)[:4]
        sensor = Sensor(id="cam", model="OPENCV", width=width, height=height,
                        params=[focal, focal, width / 2, height / 2, *dc])
    lights = []
    for lid, light in gt.lights.items():
        if "offset" in light:
            lights.append(Light(id=lid, offset=light["offset"], intensity=light["intensity"]))
        else:
            lights.append(Light(id=lid, position=light["position"], intensity=light["intensity"]))
    scale_ref = None
    if poses == "unknown":
        c0 = -np.asarray(gt.cameras[view_ids[0]]["cam_from_world"])[:, :3].T @ np.asarray(
            gt.cameras[view_ids[0]]["cam_from_world"])[:, 3]
        c1 = -np.asarray(gt.cameras[view_ids[1]]["cam_from_world"])[:, :3].T @ np.asarray(
            gt.cameras[view_ids[1]]["cam_from_world"])[:, 3]
        scale_ref = BaselineReference(view_a=view_ids[0], view_b=view_ids[1],
                                      distance=float(np.linalg.norm(c1 - c0)))
    manifest = CaptureManifest(
        format_version=FORMAT_VERSION, name=f"synthetic {kind} {size} seed {seed}",
        rig=Rig(kind=kind),
        sensors=[sensor], views=views, lights=lights, files=files, images=images,
        registration_images=regs, geometry=geo_entry, colour=colour, scale_reference=scale_ref,
        metadata={"generator": "acquisition.synthetic", "seed": seed, "size": size},
    )
    mpath = out / "manifest.json"
    mpath.write_text(to_json(manifest))

    # ---- ground truth
    g = out / "ground_truth"
    _write_ply(g / "mesh.ply", gt.vertices, gt.vertex_normals, gt.triangles)
    np.savez_compressed(g / "geometry.npz", vertices=gt.vertices, triangles=gt.triangles,
                        vertex_normals=gt.vertex_normals, triangle_uvs=gt.triangle_uvs,
                        triangle_tangents=gt.triangle_tangents)
    np.savez_compressed(g / "maps.npz", albedo=gt.albedo, weights=gt.weights,
                        texel_valid=gt.texel_valid)
    gt.meta.update({
        "rig": kind.value, "seed": seed, "size": size, "texture_size": texture,
        "materials": gt.materials, "material_names": [m["name"] for m in gt.materials],
        "object": scene.object_meta(int(gt.triangles.shape[0])),
        "brdf": "sum_m w_m * (kd_m * albedo / pi + GGX_m), GGX = D*G*F/(4 cos_i cos_o), "
                "height-correlated Smith G, Schlick F on dot(h, wi); alpha_x along the tangent",
        "frames": "local: n=+z interpolated vertex normal, t=+x dp/du orthogonalised, b=n x t; "
                  "uv v-up: row=floor((1-v)T), col=floor(uT), texel=row*T+col",
        "radiometry": "pixel = exposure_s * brdf * I * cos_i / d^2; cast shadows by "
                      "test_occlusions from p + 1e-5 m * face normal to the light",
        "noise": noise, "brackets": list(brackets) if brackets else None,
        "response_curve": "response.csv" if response is not None else None,
        "manifest_poses": poses,
    })
    (g / "brdf.json").write_text(json.dumps(gt.meta, indent=2) + "\n")
    (g / "cameras.json").write_text(json.dumps({"views": gt.cameras, "lights": gt.lights},
                                               indent=2) + "\n")
    return mpath


# ============================================================================ public helpers
# The geometry, texture and rig-layout builders, for other renderers of the same scenes
# (tests.support.pbr renders them with Mitsuba 3). Same functions, public names.

bumpy_sphere = _bumpy_sphere
swatch = _swatch
vertex_normals = _vertex_normals
triangle_tangents = _triangle_tangents
rasterise_uv = _rasterise_uv
sinusoids = _sinusoids
make_maps = _make_maps
ring_centres = _ring_centres
light_positions = _light_positions
write_ply = _write_ply
sha256_file = _sha256
