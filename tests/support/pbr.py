"""Captures rendered by an independent physically based renderer (Mitsuba 3), for tests and benches.

The project's own renderer (:mod:`acquisition.synthetic`) shades with the project's BRDF,
conventions and (no) noise. This module renders the same scenes — the bumpy blob and the
planar swatch, the dome / coaxial / planar rig layouts — with Mitsuba 3's ``path`` tracer
(``scalar_rgb`` variant): the ``principled`` (Disney) BSDF with bitmap base colour, roughness
and metallic maps, GGX highlights, a gold-like metal, ``max_depth`` 3 = direct light plus one
indirect bounce, Monte Carlo noise at ``spp`` samples per pixel. The capture folder looks
exactly like :func:`acquisition.synthetic.render_capture`'s output (manifest, linear EXRs,
registration images, PINHOLE sensor with COLMAP cx = W/2, OpenCV ``cam_from_world``).

Material regions (texel label map ``region``, crisp boundaries, nearest-texel lookups):

====== ========= ================================ ================= ========
label  name      base colour                      roughness         metallic
====== ========= ================================ ================= ========
0      matte     Voronoi cells + stripes          0.9 ± 0.05        0
1      glossy    cells + stripes, cooler tint     0.25 ± 0.04       0
2      metal     gold (1.0, 0.78, 0.34) · stripes 0.3 ± 0.04        1
====== ========= ================================ ================= ========

Everything else is Mitsuba's principled default (specular 0.5 → dielectric F0 = 0.04,
no sheen, clearcoat, transmission or anisotropy).

Mitsuba's conventions, checked by ``tests/unit/acquisition/test_pbr.py`` (not assumed):

* camera frame: Mitsuba's camera has x to the LEFT of the image and y UP, z forward, so
  ``to_world = cam_to_world_OpenCV · diag(−1, −1, 1)``;
* film pixel (c, r) covers [c, c+1) × [r, r+1) with the box filter, so COLMAP cx = W/2
  (OpenCV cx = W/2 − 0.5); fov = 2·atan(W / (2·fx)) on the x axis;
* bitmap textures are sampled at row floor(v·H) (v down) while the project's texels are
  v-up (row = floor((1 − v)·T)): the maps are flipped upside down when handed to Mitsuba;
* ``bsdf.eval(ctx, si, wo)`` takes ``si.wi`` = the direction toward the CAMERA and ``wo``
  toward the LIGHT and includes the cosine of the light direction, so the BRDF is
  ``eval / cos θ_light`` (:meth:`PBRGroundTruth.brdf`, checked against a Lambertian).

Ground truth in ``ground_truth/`` (beside the capture, not in the manifest): ``mesh.ply``,
``geometry.npz`` (as synthetic's), ``maps.npz`` (base_color, roughness, metallic, region,
texel_valid; v-up rows like every project map), ``cameras.json`` (as synthetic's),
``scene.json`` (everything to rebuild the Mitsuba scene and BSDF), ``aov/<view>.npz``
(per pixel, float32: ``position``, ``normal`` (shading), ``uv``, ``depth`` (distance from
the camera centre along the ray, not the camera z) of the surface Mitsuba's own ray through
the pixel CENTRE hits (``sensor.sample_ray`` at film position ((c+½)/W, (r+½)/H),
``scene.ray_intersect``), 0 where it misses; ``hit`` bool) and, with
``holdout_every``, ``heldout.json`` listing images rendered to ``ground_truth/heldout/``
but not put in the manifest.

:func:`load_pbr_ground_truth` returns a :class:`PBRGroundTruth` (an
:class:`acquisition.synthetic.GroundTruth`) whose ``brdf`` and ``value`` are Mitsuba's own
``bsdf.eval``. :func:`render_image` renders the same scene from a view under any point
light (held-out lights). :func:`cached_pbr_capture` renders once per machine into a cache
keyed by a content hash (``$MATACQ_PBR_CACHE`` or ``<repo>/.cache/pbr``).
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from acquisition import rig as rigs
from acquisition import synthetic as syn
from acquisition.imageio import write_exr
from acquisition.manifest import (
    FORMAT_VERSION,
    BaselineReference,
    CaptureManifest,
    FileEntry,
    Image,
    Light,
    RegistrationImage,
    Rig,
    Sensor,
    View,
    to_json,
)

F64 = NDArray[np.float64]
RigKind = rigs.RigKind

VARIANT = "scalar_rgb"
REPO_ROOT = Path(__file__).resolve().parents[2]
STAMP = "ground_truth/pbr_stamp"
AOV_SPP = 16
AOVS = "pos:position,nn:sh_normal,uv:uv,dd:depth"
SUBDIV = 24  # blob: 20·24² = 11 520 triangles
TEXTURE = 256

REGIONS: list[dict[str, Any]] = [
    {"name": "matte", "kind": "principled", "roughness": 0.9, "roughness_var": 0.05,
     "metallic": 0.0},
    {"name": "glossy", "kind": "principled", "roughness": 0.25, "roughness_var": 0.04,
     "metallic": 0.0, "tint": [0.85, 0.95, 1.1]},
    {"name": "metal", "kind": "principled", "roughness": 0.3, "roughness_var": 0.04,
     "metallic": 1.0, "base_color": [1.0, 0.78, 0.34]},
]
REGION_FRACTIONS = (0.4, 0.3, 0.3)  # of the valid texels
LIGHT_TINT = 0.10  # per-light RGB tint: intensity · (1 ± 0.10), seeded


# ============================================================================ mitsuba


def mitsuba() -> Any:
    """The ``mitsuba`` module with the ``scalar_rgb`` variant set."""
    import mitsuba as mi

    if mi.variant() != VARIANT:
        mi.set_variant(VARIANT)
    return mi


def opencv_to_mitsuba(cam_from_world: F64) -> F64:
    """Mitsuba sensor ``to_world`` (4×4) of an OpenCV ``cam_from_world`` (3×4)."""
    pose = np.asarray(cam_from_world, dtype=np.float64)
    r, t = pose[:, :3], pose[:, 3]
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3] = r.T
    cam_to_world[:3, 3] = -r.T @ t
    return cam_to_world @ np.diag([-1.0, -1.0, 1.0, 1.0])


def sensor_dict(K: F64, cam_from_world: F64, width: int, height: int, spp: int,
                sampler: str = "independent") -> dict[str, Any]:
    """Mitsuba ``perspective`` sensor of a PINHOLE camera (COLMAP K, cx = W/2, fx = fy).
    ``sampler``: ``independent`` for the images, ``stratified`` for the AOVs (a jittered
    grid: pixel averages of smooth quantities with little noise)."""
    mi = mitsuba()
    k = np.asarray(K, dtype=np.float64)
    if abs(k[0, 0] - k[1, 1]) > 1e-9 * k[0, 0]:
        raise ValueError("Mitsuba's perspective sensor needs square pixels (fx = fy)")
    if abs(k[0, 2] - width / 2) > 1e-9 or abs(k[1, 2] - height / 2) > 1e-9:
        raise ValueError("only a centred principal point (COLMAP cx = W/2, cy = H/2) is supported")
    fov = math.degrees(2.0 * math.atan(width / (2.0 * k[0, 0])))
    return {
        "type": "perspective", "fov": fov, "fov_axis": "x",
        "near_clip": 1e-5, "far_clip": 100.0,
        "to_world": mi.ScalarTransform4f(opencv_to_mitsuba(cam_from_world).tolist()),
        "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                 "pixel_format": "rgb", "component_format": "float32",
                 "rfilter": {"type": "box"}},
        "sampler": {"type": sampler, "sample_count": int(spp)},
    }


def bitmap_texture(values: NDArray[Any]) -> dict[str, Any]:
    """A nearest-texel, raw (linear) Mitsuba ``bitmap`` of a project map (rows v-up)."""
    mi = mitsuba()
    a = np.asarray(values, dtype=np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    # Mitsuba samples row floor(v·H) (v down); the project's row is floor((1 − v)·T)
    a = np.ascontiguousarray(a[::-1])
    return {"type": "bitmap", "bitmap": mi.Bitmap(a), "filter_type": "nearest", "raw": True,
            "wrap_mode": "clamp"}


def principled_dict(base_color: NDArray[Any], roughness: NDArray[Any],
                    metallic: NDArray[Any]) -> dict[str, Any]:
    return {"type": "principled", "base_color": bitmap_texture(base_color),
            "roughness": bitmap_texture(roughness), "metallic": bitmap_texture(metallic)}


def mitsuba_mesh(verts: F64, tris: NDArray[np.int64], normals: F64, corner_uvs: F64,
                 bsdf: Any, name: str = "object", emitter: Any = None) -> Any:
    """A Mitsuba mesh with every triangle corner its own vertex (per-corner UVs survive the
    chart seams); positions and smooth normals are those of the welded mesh."""
    mi = mitsuba()
    tris = np.asarray(tris, dtype=np.int64)
    nf = tris.shape[0]
    props = mi.Properties()
    props["bsdf"] = bsdf
    if emitter is not None:
        props["emitter"] = emitter
    mesh = mi.Mesh(name, 3 * nf, nf, props=props, has_vertex_normals=True,
                   has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = np.asarray(verts)[tris].reshape(-1).astype(np.float32)
    params["vertex_normals"] = np.asarray(normals)[tris].reshape(-1).astype(np.float32)
    params["vertex_texcoords"] = np.asarray(corner_uvs).reshape(-1).astype(np.float32)
    params["faces"] = np.arange(3 * nf, dtype=np.uint32)
    params.update()
    return mesh


# ============================================================================ scene


def _region_labels(fields: F64, valid: NDArray[np.bool_], fractions: tuple[float, ...]) -> NDArray[np.int8]:
    """argmax(fields + bias), the biases tuned so the valid texels split as ``fractions``."""
    bias = np.zeros(fields.shape[1])
    target = np.asarray(fractions)
    for _ in range(60):
        lab = np.argmax(fields + bias, axis=1)
        got = np.bincount(lab[valid], minlength=fields.shape[1]) / max(1, int(valid.sum()))
        bias += 0.5 * (target - got)
    return np.argmax(fields + bias, axis=1).astype(np.int8)


def build_maps(points: F64, valid: NDArray[np.bool_], cell_size: float, region_scale: float,
               seed: int) -> dict[str, NDArray[Any]]:
    """Texel maps (flat, N = T·T): base_color (N,3), roughness (N,), metallic (N,), region (N,)."""
    albedo, _ = syn.make_maps(points, valid, cell_size, region_scale, seed)
    rng = np.random.default_rng([seed, 23])
    fields = np.stack([syn.sinusoids(rng, 5, 0.8 * region_scale, 2.0 * region_scale)(points)
                       for _ in range(3)], axis=1)
    region = _region_labels(fields, valid, REGION_FRACTIONS)
    stripes = np.tanh(2.0 * syn.sinusoids(rng, 8, 2.0 * cell_size, 6.0 * cell_size)(points))
    base = np.clip(albedo, 0.03, 0.9)
    m_gloss = region == 1
    base[m_gloss] = np.clip(base[m_gloss] * np.asarray(REGIONS[1]["tint"]), 0.03, 0.9)
    m_metal = region == 2
    gold = np.asarray(REGIONS[2]["base_color"])
    base[m_metal] = gold[None, :] * (0.92 + 0.08 * stripes[m_metal])[:, None]
    rough = np.zeros(points.shape[0])
    for k, reg in enumerate(REGIONS):
        var = np.tanh(syn.sinusoids(rng, 5, 0.5 * region_scale, 1.5 * region_scale)(points))
        m = region == k
        rough[m] = reg["roughness"] + reg["roughness_var"] * var[m]
    metallic = (region == 2).astype(np.float64)
    return {"base_color": base, "roughness": rough, "metallic": metallic, "region": region}


@dataclass
class _Scene:
    """The scene's geometry and texel maps (v-up rows), before any camera or light."""

    rig: str
    seed: int
    vertices: F64
    triangles: NDArray[np.int64]
    vertex_normals: F64
    triangle_uvs: F64
    triangle_tangents: F64
    base_color: NDArray[np.float32]  # (T,T,3)
    roughness: NDArray[np.float32]  # (T,T)
    metallic: NDArray[np.float32]  # (T,T)
    region: NDArray[np.int8]  # (T,T)
    texel_valid: NDArray[np.bool_]  # (T,T)


def _build_scene(rig: RigKind, texture: int, subdiv: int, seed: int) -> _Scene:
    layout = syn.SCENES[rig]
    verts, tris, uvs = layout.mesh(subdiv, texture, seed)
    cell, region_scale = layout.cell_size, layout.region_size
    vn = syn.vertex_normals(verts, tris)
    tan = syn.triangle_tangents(verts, tris, uvs)
    pts, valid = syn.texel_points(verts, tris, uvs, texture)
    maps = build_maps(pts, valid.ravel(), cell, region_scale, seed)
    t = texture
    return _Scene(
        rig=rig.value, seed=seed, vertices=verts, triangles=tris, vertex_normals=vn,
        triangle_uvs=uvs, triangle_tangents=tan,
        base_color=maps["base_color"].reshape(t, t, 3).astype(np.float32),
        roughness=maps["roughness"].reshape(t, t).astype(np.float32),
        metallic=maps["metallic"].reshape(t, t).astype(np.float32),
        region=maps["region"].reshape(t, t).astype(np.int8), texel_valid=valid,
    )


class MitsubaScene:
    """A loaded Mitsuba scene of a ground truth: the object, one movable point light."""

    def __init__(self, geometry: Any, base_color: NDArray[Any], roughness: NDArray[Any],
                 metallic: NDArray[Any], max_depth: int):
        mi = mitsuba()
        self.bsdf = mi.load_dict(principled_dict(base_color, roughness, metallic))
        mesh = mitsuba_mesh(geometry.vertices, geometry.triangles, geometry.vertex_normals,
                            geometry.triangle_uvs, self.bsdf)
        self.scene = mi.load_dict({
            "type": "scene", "object": mesh,
            "light": {"type": "point", "position": [0.0, 0.0, 1.0],
                      "intensity": {"type": "rgb", "value": [1.0, 1.0, 1.0]}},
            "integrator": {"type": "path", "max_depth": int(max_depth)},
        })
        self.params = mi.traverse(self.scene)
        self._aov = mi.load_dict({"type": "aov", "aovs": AOVS})

    def render(self, sensor: dict[str, Any], light_position: F64, intensity: F64, spp: int,
               seed: int) -> NDArray[np.float32]:
        """Linear RGB radiance (H, W, 3) under one point light."""
        mi = mitsuba()
        p = np.asarray(light_position, dtype=np.float64)
        c = np.asarray(intensity, dtype=np.float64)
        self.params["light.position"] = mi.ScalarPoint3f(float(p[0]), float(p[1]), float(p[2]))
        self.params["light.intensity.value"] = mi.Color3f(float(c[0]), float(c[1]), float(c[2]))
        self.params.update()
        img = mi.render(self.scene, sensor=mi.load_dict(sensor), seed=int(seed), spp=int(spp))
        return np.array(img, dtype=np.float32)[:, :, :3]

    def pixel_centres(self, sensor: dict[str, Any]) -> dict[str, NDArray[Any]]:
        """What Mitsuba's camera ray through each pixel centre hits: position (H,W,3),
        shading normal (H,W,3), uv (H,W,2), depth = ray distance (H,W), 0 on a miss; hit."""
        mi = mitsuba()
        s = mi.load_dict(sensor)
        w, h = (int(x) for x in s.film().size())
        out = np.zeros((h, w, 9))
        p2, scene = mi.Point2f, self.scene
        centre = p2(0.5, 0.5)
        for r in range(h):
            y = (r + 0.5) / h
            for c in range(w):
                ray, _ = s.sample_ray(0.0, 0.5, p2((c + 0.5) / w, y), centre)
                si = scene.ray_intersect(ray)
                if si.is_valid():
                    p, n, uv = si.p, si.sh_frame.n, si.uv
                    out[r, c] = (p[0], p[1], p[2], n[0], n[1], n[2], uv[0], uv[1], si.t)
        f32 = np.float32
        return {"position": out[..., :3].astype(f32), "normal": out[..., 3:6].astype(f32),
                "uv": out[..., 6:8].astype(f32), "depth": out[..., 8].astype(f32),
                "hit": out[..., 8] > 0}

    def aovs(self, sensor: dict[str, Any], spp: int = AOV_SPP, seed: int = 0) -> dict[str, NDArray[np.float32]]:
        """Mitsuba's ``aov`` integrator: pixel averages (box filter) of position (H,W,3),
        shading normal (H,W,3), uv (H,W,2), depth (H,W); mixed with 0 at silhouettes."""
        mi = mitsuba()
        s = mi.load_dict(sensor)
        mi.render(self.scene, sensor=s, integrator=self._aov, seed=int(seed), spp=int(spp))
        channels = {name: np.array(bmp, dtype=np.float32) for name, bmp in s.film().bitmap().split()}
        return {"position": channels["pos"], "normal": channels["nn"], "uv": channels["uv"],
                "depth": channels["dd"].reshape(channels["dd"].shape[:2])}


# ============================================================================ ground truth


@dataclass
class PBRGroundTruth(syn.GroundTruth):
    """Ground truth of a Mitsuba capture. ``albedo`` is the base colour; ``weights`` the
    one-hot region labels (matte, glossy, metal); ``brdf`` is Mitsuba's ``bsdf.eval``."""

    roughness: NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    metallic: NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    region: NDArray[np.int8] = field(default_factory=lambda: np.zeros((0, 0), np.int8))
    root: Path | None = None
    scene_spec: dict[str, Any] = field(default_factory=dict)
    _mitsuba: Any = field(default=None, repr=False)

    @property
    def base_color(self) -> NDArray[np.float32]:
        return self.albedo

    @property
    def region_names(self) -> list[str]:
        return [r["name"] for r in self.materials]

    def region_of_texel(self, texel_or_uv: NDArray[Any]) -> NDArray[np.int8]:
        """Region label (0 matte, 1 glossy, 2 metal) of texels (int (N,)) or UVs (float (N,2))."""
        return self.region.reshape(-1)[self._texels(texel_or_uv)]

    def _texels(self, texel_or_uv: NDArray[Any]) -> NDArray[np.int64]:
        x = np.asarray(texel_or_uv)
        return self.texel_of_uv(x) if x.dtype.kind == "f" else x.astype(np.int64).reshape(-1)

    def _uvs(self, texel_or_uv: NDArray[Any]) -> F64:
        x = np.asarray(texel_or_uv)
        if x.dtype.kind == "f":
            return x.astype(np.float64).reshape(-1, 2)
        return self.uv_of_texel(x)

    def mitsuba_scene(self) -> MitsubaScene:
        if self._mitsuba is None:
            self._mitsuba = MitsubaScene(self, self.albedo, self.roughness, self.metallic,
                                         int(self.scene_spec.get("max_depth", 3)))
        return self._mitsuba

    def value(self, texel_or_uv: NDArray[Any], wi: NDArray[np.floating],
              wo: NDArray[np.floating]) -> F64:
        """BRDF · cos θi (N,3): Mitsuba's ``bsdf.eval`` as is, ``wi`` toward the light, ``wo``
        toward the camera, local frame (n = +z). 0 where either is below the horizon."""
        uv = self._uvs(texel_or_uv)
        n = uv.shape[0]
        wi_a = np.broadcast_to(np.asarray(wi, dtype=np.float64).reshape(-1, 3), (n, 3))
        wo_a = np.broadcast_to(np.asarray(wo, dtype=np.float64).reshape(-1, 3), (n, 3))
        wi_a = wi_a / np.linalg.norm(wi_a, axis=1, keepdims=True)
        wo_a = wo_a / np.linalg.norm(wo_a, axis=1, keepdims=True)
        return eval_bsdf(self.mitsuba_scene().bsdf, uv, wi_a, wo_a)

    def brdf(self, texel_or_uv: NDArray[Any], wi: NDArray[np.floating],
             wo: NDArray[np.floating]) -> F64:
        """BRDF (N,3) = ``bsdf.eval`` / cos θi (see :meth:`value`)."""
        v = self.value(texel_or_uv, wi, wo)
        wi_a = np.asarray(wi, dtype=np.float64).reshape(-1, 3)
        cos_i = wi_a[:, 2] / np.linalg.norm(wi_a, axis=1)
        cos_i = np.broadcast_to(cos_i, (v.shape[0],))
        out = np.zeros_like(v)
        ok = cos_i > 1e-9
        out[ok] = v[ok] / cos_i[ok, None]
        return out

    def light_position(self, view: str, light: str) -> F64:
        """Rig-frame position of ``light`` for an image of ``view`` (coaxial: its offset in
        that camera's OpenCV frame, placed with the true pose)."""
        lt = self.lights[light]
        if "position" in lt:
            return np.asarray(lt["position"], dtype=np.float64)
        pose = np.asarray(self.cameras[view]["cam_from_world"], dtype=np.float64)
        return pose[:, :3].T @ (np.asarray(lt["offset"], dtype=np.float64) - pose[:, 3])

    def render_image(self, view: str, light_position: F64, intensity: F64, spp: int = 16,
                     seed: int = 0) -> NDArray[np.float32]:
        cam = self.cameras[view]
        sensor = sensor_dict(np.asarray(cam["K"]), np.asarray(cam["cam_from_world"]),
                             cam["width"], cam["height"], spp)
        return self.mitsuba_scene().render(sensor, light_position, intensity, spp, seed)

    def pixel_centres(self, view: str) -> dict[str, NDArray[Any]]:
        """:meth:`MitsubaScene.pixel_centres` of a view (what ``aov/<view>.npz`` holds)."""
        cam = self.cameras[view]
        return self.mitsuba_scene().pixel_centres(sensor_dict(
            np.asarray(cam["K"]), np.asarray(cam["cam_from_world"]), cam["width"],
            cam["height"], 1))

    def aovs(self, view: str, spp: int = AOV_SPP) -> dict[str, NDArray[np.float32]]:
        cam = self.cameras[view]
        sensor = sensor_dict(np.asarray(cam["K"]), np.asarray(cam["cam_from_world"]),
                             cam["width"], cam["height"], spp, "stratified")
        return self.mitsuba_scene().aovs(sensor, spp)

    def load_aovs(self, view: str) -> dict[str, NDArray[np.float32]]:
        """The AOVs saved with the capture (``ground_truth/aov/<view>.npz``)."""
        assert self.root is not None
        with np.load(self.root / "aov" / f"{view}.npz") as z:
            return {k: z[k] for k in z.files}


def eval_bsdf(bsdf: Any, uv: F64, wi: F64, wo: F64) -> F64:
    """Mitsuba ``bsdf.eval`` (cosine included) at UVs (N,2), light directions ``wi`` and
    camera directions ``wo`` (N,3, unit, local frame n = +z). → (N,3)."""
    mi = mitsuba()
    n = uv.shape[0]
    out = np.zeros((n, 3))
    ok = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    idx = np.flatnonzero(ok)
    si = mi.SurfaceInteraction3f()
    si.sh_frame = mi.Frame3f(mi.Vector3f(1.0, 0.0, 0.0), mi.Vector3f(0.0, 1.0, 0.0),
                             mi.Vector3f(0.0, 0.0, 1.0))
    si.n = mi.Normal3f(0.0, 0.0, 1.0)
    ctx = mi.BSDFContext()
    uvl, wil, wol = uv[idx].tolist(), wi[idx].tolist(), wo[idx].tolist()
    P2, V3 = mi.Point2f, mi.Vector3f
    res = []
    for k in range(idx.size):
        u, v = uvl[k]
        a, b, c = wol[k]
        si.uv = P2(u, v)
        si.wi = V3(a, b, c)  # Mitsuba's wi: toward the camera
        x, y, z = wil[k]
        col = bsdf.eval(ctx, si, V3(x, y, z))  # evaluated toward the light
        res.append((col[0], col[1], col[2]))
    if res:
        out[idx] = np.asarray(res)
    return out


def load_pbr_ground_truth(capture_dir: str | Path) -> PBRGroundTruth:
    """Load ``ground_truth/`` of a Mitsuba capture (the capture folder, its manifest, or
    ``ground_truth/`` itself)."""
    root = Path(capture_dir)
    if root.is_file():
        root = root.parent
    if (root / "ground_truth").is_dir():
        root = root / "ground_truth"
    with np.load(root / "geometry.npz") as geo, np.load(root / "maps.npz") as maps:
        g = {k: geo[k] for k in geo.files}
        m = {k: maps[k] for k in maps.files}
    spec = json.loads((root / "scene.json").read_text())
    cams = json.loads((root / "cameras.json").read_text())
    region = m["region"]
    weights = np.zeros((*region.shape, len(REGIONS)), dtype=np.float32)
    for k in range(len(REGIONS)):
        weights[..., k] = region == k
    return PBRGroundTruth(
        rig=spec["rig"], vertices=g["vertices"], triangles=g["triangles"],
        vertex_normals=g["vertex_normals"], triangle_uvs=g["triangle_uvs"],
        triangle_tangents=g["triangle_tangents"], albedo=m["base_color"], weights=weights,
        texel_valid=m["texel_valid"], materials=[dict(r) for r in spec["regions"]],
        cameras=cams["views"], lights=cams["lights"], meta=spec, roughness=m["roughness"],
        metallic=m["metallic"], region=region, root=root, scene_spec=spec,
    )


_LOADED: dict[tuple[str, float], PBRGroundTruth] = {}


def _gt(gt_dir: str | Path | PBRGroundTruth) -> PBRGroundTruth:
    if isinstance(gt_dir, PBRGroundTruth):
        return gt_dir
    root = Path(gt_dir)
    if root.is_file():
        root = root.parent
    if (root / "ground_truth").is_dir():
        root = root / "ground_truth"
    key = (str(root.resolve()), (root / "scene.json").stat().st_mtime)
    if key not in _LOADED:
        _LOADED.clear()
        _LOADED[key] = load_pbr_ground_truth(root)
    return _LOADED[key]


def render_image(gt_dir: str | Path | PBRGroundTruth, view_id: str, light_position: F64,
                 intensity: F64, spp: int = 16, seed: int = 0) -> NDArray[np.float32]:
    """Render view ``view_id`` of a capture's scene under one point light at
    ``light_position`` (rig frame, m) with RGB radiant ``intensity``: linear (H, W, 3), the
    same scale as the capture's images (exposure 1 s)."""
    return _gt(gt_dir).render_image(view_id, light_position, intensity, spp, seed)


# ============================================================================ capture


def _image_seed(seed: int, view: int, light: int) -> int:
    h = hashlib.sha256(f"pbr {seed} {view} {light}".encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


def _held_out(rig: RigKind, every: int | None, view: int, light: int) -> bool:
    """Image (view, light) is held out: (view + light + 1) % every == 0; never on the first
    two views of a rig that needs a scale reference (coaxial: the baseline's views)."""
    if not every or (rigs.profile(rig).needs_scale_reference and view < 2):
        return False
    return (view + light + 1) % every == 0


def _params_hash(params: dict[str, Any]) -> str:
    mi = mitsuba()
    h = hashlib.sha256()
    h.update(json.dumps(params, sort_keys=True).encode())
    h.update(Path(__file__).read_bytes())
    h.update(Path(syn.__file__).read_bytes())
    h.update(str(mi.__version__).encode())
    return h.hexdigest()


def render_pbr_capture(
    rig: RigKind, out_dir: str | Path, *, n_views: int, n_lights: int = 8, image_size: int = 128,
    spp: int = 16, max_depth: int = 3, poses: Literal["known", "unknown"] = "known",
    holdout_every: int | None = None, seed: int = 0, texture_size: int = TEXTURE,
    subdiv: int = SUBDIV, holdout_spp: int | None = None,
) -> Path:
    """Render a Mitsuba capture into ``out_dir``; returns the path of ``manifest.json``.

    ``max_depth`` 3 = direct light + one indirect bounce (Mitsuba's path depth). Each
    image has its own sampler seed; a view's registration image (dome, planar) is the sum
    of its per-light images (held-out ones included: all lights on).
    ``poses='unknown'`` (coaxial only): views without poses, plus a baseline scale
    reference between the first two views' centres. ``holdout_every`` k: image (view i,
    light j) with (i + j + 1) % k == 0 is rendered to ``ground_truth/heldout/`` and left out
    of the manifest (coaxial: whole views, never the first two; the view leaves the manifest
    too; listed, with its light, in ``ground_truth/heldout.json``, paths relative to the
    capture folder). ``holdout_spp``: samples per pixel of the held-out images (default
    ``spp``; at 16 spp one image carries ~5–9 % relative RMS of Monte Carlo noise, so a
    reference for a < 5 % relighting goal wants a few hundred). An existing render with the same parameters and
    source (content hash in ``ground_truth/pbr_stamp``) is reused. Everything that is not
    in the manifest lives under ``ground_truth/``.
    """
    rig = rigs.rig_kind(rig)
    prof, layout = rigs.profile(rig), syn.SCENES[rig]
    if poses not in ("known", "unknown"):
        raise ValueError(f"unknown poses {poses!r} (known, unknown)")
    if poses == "unknown" and prof.needs_view_poses:
        raise ValueError("poses='unknown' is only valid for "
                         f"{rigs.names(rigs.kinds_where(lambda p: not p.needs_view_poses))} rigs")
    if n_views < (2 if poses == "unknown" else 1) or n_lights < 1 or image_size < 8 or spp < 1:
        raise ValueError("need n_views ≥ 1 (2 with unknown poses), n_lights ≥ 1, "
                         "image_size ≥ 8, spp ≥ 1")
    if holdout_every is not None and holdout_every < 2:
        raise ValueError("holdout_every must be ≥ 2 (or None)")
    params = {"rig": rig.value, "n_views": n_views,
              "n_lights": n_lights if prof.light_frame == "rig" else 1,
              "image_size": image_size, "spp": spp, "max_depth": max_depth, "poses": poses,
              "holdout_every": holdout_every, "seed": seed, "texture_size": texture_size,
              "subdiv": subdiv, "holdout_spp": holdout_spp}
    digest = _params_hash(params)
    out = Path(out_dir)
    mpath = out / "manifest.json"
    stamp = out / STAMP
    if mpath.is_file() and stamp.is_file() and stamp.read_text().strip() == digest:
        return mpath
    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    stamp.unlink(missing_ok=True)
    g = out / "ground_truth"
    for sub in ("images", "registration", "ground_truth"):
        if (out / sub).is_dir():
            shutil.rmtree(out / sub)
    g.mkdir()
    (g / "aov").mkdir()

    scene = _build_scene(rig, texture_size, subdiv, seed)
    t_built = time.perf_counter()
    width = height = int(image_size)

    # ---- cameras and lights, the layout of acquisition.synthetic
    centres = layout.view_centres(n_views, 18.0)
    focal = layout.focal(width)
    k_mat = np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
    view_ids = [f"v{i:03d}" for i in range(n_views)]
    cameras: dict[str, dict[str, Any]] = {}
    for vid, c in zip(view_ids, centres, strict=True):
        cameras[vid] = {"K": k_mat.tolist(), "cam_from_world": syn.look_at(c).tolist(),
                        "width": width, "height": height, "sensor": "cam", "distortion": None}
    rng = np.random.default_rng([seed, 29])
    lights: dict[str, dict[str, Any]] = {}
    if prof.light_frame == "camera":
        tint = 1.0 + LIGHT_TINT * rng.uniform(-1, 1, size=3)
        lights["coax"] = {"offset": list(layout.light_offset), "intensity": (0.6 * tint).tolist()}
    else:
        for k, pos in enumerate(layout.light_positions(n_lights)):
            tint = 1.0 + LIGHT_TINT * rng.uniform(-1, 1, size=3)
            lights[f"l{k:03d}"] = {"position": pos.tolist(), "intensity": (2.2 * tint).tolist()}

    spec: dict[str, Any] = {
        "generator": "tests.support.pbr", "renderer": "mitsuba", "variant": VARIANT,
        "mitsuba_version": str(mitsuba().__version__), "rig": rig.value, "params": params,
        "content_hash": digest, "max_depth": max_depth, "spp": spp,
        "aov": "per pixel: Mitsuba's ray through the pixel centre (sensor.sample_ray, "
               "scene.ray_intersect); position, shading normal, uv, depth = ray distance, hit",
        "integrator": {"type": "path", "max_depth": max_depth},
        "bsdf": {"type": "principled", "maps": {"base_color": "maps.npz:base_color",
                                                "roughness": "maps.npz:roughness",
                                                "metallic": "maps.npz:metallic"},
                 "texture": {"type": "bitmap", "filter_type": "nearest", "raw": True,
                             "wrap_mode": "clamp", "rows": "flipped (maps are v-up)"},
                 "other_parameters": "Mitsuba defaults (specular 0.5, no sheen, clearcoat, "
                                     "transmission or anisotropy)"},
        "regions": REGIONS, "region_fractions": list(REGION_FRACTIONS),
        "texture_size": texture_size, "subdiv": subdiv,
        "object": layout.object_meta(int(scene.triangles.shape[0])),
        "sensor": "perspective, to_world = cam_to_world(OpenCV) @ diag(-1,-1,1), fov_axis x, "
                  "fov = 2 atan(W / (2 fx)), hdrfilm rgb float32, box rfilter, independent "
                  "sampler, seed per image",
        "lights": "point, intensity = RGB radiant intensity (W/sr)",
        "frames": "local: n=+z interpolated vertex normal, t=+x dp/du orthogonalised, b=n x t; "
                  "uv v-up: row=floor((1-v)T), col=floor(uT), texel=row*T+col",
        "brdf": "mitsuba principled bsdf.eval(si.wi=toward camera, wo=toward light) / cos_light",
        "manifest_poses": poses,
    }
    gt = PBRGroundTruth(
        rig=rig.value, vertices=scene.vertices, triangles=scene.triangles,
        vertex_normals=scene.vertex_normals, triangle_uvs=scene.triangle_uvs,
        triangle_tangents=scene.triangle_tangents, albedo=scene.base_color,
        weights=np.stack([scene.region == k for k in range(len(REGIONS))], axis=2).astype(np.float32),
        texel_valid=scene.texel_valid, materials=[dict(r) for r in REGIONS], cameras=cameras,
        lights=lights, meta=spec, roughness=scene.roughness, metallic=scene.metallic,
        region=scene.region, root=g, scene_spec=spec,
    )
    ms = gt.mitsuba_scene()

    # ---- images
    files: list[FileEntry] = []
    images: list[Image] = []
    regs: list[RegistrationImage] = []
    heldout: list[dict[str, Any]] = []

    def add_file(rel: str, role: str) -> None:
        p = out / rel
        files.append(FileEntry(path=rel, size=p.stat().st_size, sha256=syn.sha256_file(p),
                               media_type="image/x-exr", role=role))  # type: ignore[arg-type]

    (out / "images").mkdir()
    all_lights = prof.light_frame == "rig"  # a registration image: the sum of the lights
    if all_lights:
        (out / "registration").mkdir()
    if holdout_every:
        (g / "heldout").mkdir()
    n_images = 0
    t_render = t_aov = 0.0
    for i, vid in enumerate(view_ids):
        cam = cameras[vid]
        pose = np.asarray(cam["cam_from_world"])
        sensor = sensor_dict(k_mat, pose, width, height, spp)
        total = np.zeros((height, width, 3), dtype=np.float64)
        for j, (lid, light) in enumerate(lights.items()):
            if "offset" in light:
                lpos = pose[:, :3].T @ (np.asarray(light["offset"]) - pose[:, 3])
            else:
                lpos = np.asarray(light["position"])
            held = _held_out(rig, holdout_every, i, j)
            n_spp = (holdout_spp or spp) if held else spp
            t0 = time.perf_counter()
            img = ms.render(sensor, lpos, np.asarray(light["intensity"]), n_spp,
                            _image_seed(seed, i, j))
            t_render += time.perf_counter() - t0
            n_images += 1
            total += img
            if held:
                rel = f"ground_truth/heldout/{vid}_{lid}.exr"
                write_exr(out / rel, img)
                heldout.append({"file": rel, "view": vid, "light": lid,
                                "light_position": lpos.tolist(),
                                "intensity": list(light["intensity"]), "exposure_s": 1.0,
                                "spp": n_spp})
                continue
            rel = f"images/{vid}_{lid}.exr"
            write_exr(out / rel, img)
            add_file(rel, "image")
            images.append(Image(file=rel, view=vid, light=lid, exposure_s=1.0))
        if all_lights:
            rel = f"registration/{vid}_all.exr"
            write_exr(out / rel, total.astype(np.float32))
            add_file(rel, "registration")
            regs.append(RegistrationImage(file=rel, view=vid, exposure_s=1.0))
        t0 = time.perf_counter()
        aov = ms.pixel_centres(sensor_dict(k_mat, pose, width, height, 1))
        t_aov += time.perf_counter() - t0
        np.savez_compressed(g / "aov" / f"{vid}.npz", **aov)

    # ---- manifest
    seen = {im.view for im in images} | {r.view for r in regs}
    views = [View(id=vid, sensor="cam", pose="unknown") if poses == "unknown" else
             View(id=vid, sensor="cam", pose="known", cam_from_world=cameras[vid]["cam_from_world"])
             for vid in view_ids if vid in seen]  # a held-out coaxial view is not in the manifest
    sensor_m = Sensor(id="cam", model="PINHOLE", width=width, height=height,
                      params=[focal, focal, width / 2, height / 2])
    mlights = [Light(id=lid, offset=lt["offset"], intensity=lt["intensity"]) if "offset" in lt
               else Light(id=lid, position=lt["position"], intensity=lt["intensity"])
               for lid, lt in lights.items()]
    scale_ref = None
    if poses == "unknown":
        c0, c1 = (np.asarray(centres[0]), np.asarray(centres[1]))
        scale_ref = BaselineReference(view_a=view_ids[0], view_b=view_ids[1],
                                      distance=float(np.linalg.norm(c1 - c0)))
    manifest = CaptureManifest(
        format_version=FORMAT_VERSION, name=f"mitsuba {rig} seed {seed}", rig=Rig(kind=rig),
        sensors=[sensor_m], views=views, lights=mlights, files=files, images=images,
        registration_images=regs, scale_reference=scale_ref,
        metadata={"generator": "tests.support.pbr", "renderer": f"mitsuba {spec['mitsuba_version']}",
                  "seed": seed, "spp": spp, "max_depth": max_depth},
    )
    mpath.write_text(to_json(manifest))

    # ---- ground truth
    syn.write_ply(g / "mesh.ply", gt.vertices, gt.vertex_normals, gt.triangles)
    np.savez_compressed(g / "geometry.npz", vertices=gt.vertices, triangles=gt.triangles,
                        vertex_normals=gt.vertex_normals, triangle_uvs=gt.triangle_uvs,
                        triangle_tangents=gt.triangle_tangents)
    np.savez_compressed(g / "maps.npz", base_color=gt.albedo, roughness=gt.roughness,
                        metallic=gt.metallic, region=gt.region, texel_valid=gt.texel_valid)
    spec["render_seconds"] = round(time.perf_counter() - t_start, 3)
    spec["seconds"] = {"scene": round(t_built - t_start, 3), "images": round(t_render, 3),
                       "aovs": round(t_aov, 3), "total": spec["render_seconds"]}
    spec["n_images_rendered"] = n_images
    (g / "scene.json").write_text(json.dumps(spec, indent=2) + "\n")
    (g / "cameras.json").write_text(json.dumps({"views": cameras, "lights": lights}, indent=2) + "\n")
    if holdout_every:
        (g / "heldout.json").write_text(json.dumps({"every": holdout_every, "rule":
                                                    "(view_index + light_index + 1) % every == 0"
                                                    " (coaxial: not views 0 and 1)",
                                                    "images": heldout}, indent=2) + "\n")
    stamp.write_text(digest + "\n")
    return mpath


def cache_root() -> Path:
    env = os.environ.get("MATACQ_PBR_CACHE")
    return Path(env) if env else REPO_ROOT / ".cache" / "pbr"


def cached_pbr_capture(rig: RigKind, **params: Any) -> Path:
    """:func:`render_pbr_capture` into a per-machine cache folder keyed by the content hash
    of the parameters and this module's source; rendered once, then reused. Returns the
    manifest path. Safe against concurrent callers (renders to a temporary folder, renames)."""
    bound = inspect.signature(render_pbr_capture).bind(rig, Path("."), **params)
    bound.apply_defaults()  # the same render under explicit or default parameters
    key = {k: v for k, v in bound.arguments.items() if k != "out_dir"}
    digest = _params_hash(key)
    final = cache_root() / f"{rig}-{digest[:16]}"
    mpath = final / "manifest.json"
    if mpath.is_file() and (final / STAMP).is_file():
        return mpath
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".{final.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    render_pbr_capture(rig, tmp, **params)
    try:
        tmp.rename(final)
    except OSError:  # another process got there first
        shutil.rmtree(tmp, ignore_errors=True)
        if not mpath.is_file():
            raise
    return mpath
