"""Relighting: a fitted material shown on a mesh, as a viewer would show it.

A material evaluated per pixel on a mesh under a point light: rays through
``supersample²`` stratified points of every pixel (a photo integrates its pixel; a sharp
highlight sampled at the centre alone does not), the surface's texel found through the
mesh's triangle UVs (bilinear taps of the texel atlas, renormalised over real texels, as a
renderer filters a texture; or the nearest texel), the light's cast shadows on the same
mesh, and ``value · I / d²`` with ``value = predict(texel, ωi, ωo)`` (reflectance · cos θi,
directions in each texel's own frame, what the fit models predict). Used by the ``fit``
job's held-out report and by the fidelity harness (``tests/support/fidelity.py``).

Also: the error of a relit image against its photograph, and a side-by-side PNG
(photo | prediction | error map) for the report.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from acquisition.camera import Camera, subpixel_offsets
from acquisition.o3dtensor import tensor
from acquisition.synthetic import pixel_rays
from acquisition.texels import TexelMap

F64 = NDArray[np.float64]
#: ``predict(texel (N,), wi (N, 3), wo (N, 3)) -> value (N, 3)``, local directions.
Predict = Callable[[NDArray[np.int64], NDArray[np.floating], NDArray[np.floating]], Any]
Filter = Literal["bilinear", "nearest"]


@dataclass
class Surface:
    """A mesh with its atlas (triangle UVs, v up) and the texel map rasterised on it."""

    vertices: F64  # (V, 3)
    triangles: NDArray[np.integer]  # (F, 3)
    triangle_uvs: F64  # (F, 3, 2), v up
    texels: TexelMap
    _scene: Any = field(default=None, repr=False)
    _index: Any = field(default=None, repr=False)
    _kdtree: Any = field(default=None, repr=False)
    _frames: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.triangles = np.asarray(self.triangles, dtype=np.int64)
        self.triangle_uvs = np.asarray(self.triangle_uvs, dtype=np.float64)
        if self.triangle_uvs.shape != (len(self.triangles), 3, 2):
            raise ValueError(f"triangle_uvs must have shape ({len(self.triangles)}, 3, 2), got "
                             f"{self.triangle_uvs.shape}")

    def scene(self) -> o3d.t.geometry.RaycastingScene:
        if self._scene is None:
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = tensor(self.vertices.astype(np.float32))
            mesh.triangle.indices = tensor(self.triangles.astype(np.uint32))
            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(mesh)
        return self._scene

    @property
    def size(self) -> float:
        """The bounding box's largest side."""
        return float(np.max(self.vertices.max(axis=0) - self.vertices.min(axis=0)))

    def frames(self) -> F64:
        if self._frames is None:
            self._frames = self.texels.frames().astype(np.float64)
        return self._frames

    def texel_taps(self, prim: NDArray[np.int64], bary: F64, filter: Filter = "bilinear"
                   ) -> tuple[NDArray[np.int64], F64]:
        """Taps of the atlas at surface points (triangle, Open3D barycentrics): the (N, 4)
        texel indices (−1 = no texel) and weights, renormalised over real texels
        (``nearest``: one tap, the texel the point's UV falls in). A point with no texel
        among its taps takes the texel nearest by position."""
        h, w = self.texels.resolution
        if self._index is None:
            index = np.full((h + 2, w + 2), -1, dtype=np.int64)  # 1-texel border of −1
            index[self.texels.ij[:, 0] + 1, self.texels.ij[:, 1] + 1] = np.arange(len(self.texels))
            self._index = index
        index = self._index
        prim = np.asarray(prim, dtype=np.int64)
        bary = np.asarray(bary, dtype=np.float64)
        b = np.stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1)
        uv = np.einsum("nk,nkd->nd", b, self.triangle_uvs[prim])
        if filter == "nearest":
            col = np.clip(np.floor(uv[:, 0] * w), 0, w - 1).astype(np.int64)
            row = np.clip(np.floor((1.0 - uv[:, 1]) * h), 0, h - 1).astype(np.int64)
            taps = np.full((len(prim), 4), -1, dtype=np.int64)
            taps[:, 0] = index[row + 1, col + 1]
            wts = (taps >= 0).astype(np.float64)
        elif filter == "bilinear":
            x = np.clip(uv[:, 0] * w - 0.5, -1.0, w)
            y = np.clip((1.0 - uv[:, 1]) * h - 0.5, -1.0, h)
            x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
            fx, fy = x - x0, y - y0
            taps = np.stack([index[y0 + 1, x0 + 1], index[y0 + 1, x0 + 2], index[y0 + 2, x0 + 1],
                             index[y0 + 2, x0 + 2]], axis=1)
            wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
            wts = np.where(taps >= 0, wts, 0.0)
        else:
            raise ValueError(f"unknown filter {filter!r} (bilinear, nearest)")
        tot = wts.sum(axis=1, keepdims=True)
        lone = tot[:, 0] <= 0  # no texel among the taps: the nearest by position
        if lone.any():
            if self._kdtree is None:
                self._kdtree = cKDTree(self.texels.position.astype(np.float64))
            p = np.einsum("nk,nkd->nd", b[lone], self.vertices[self.triangles[prim[lone]]])
            near = self._kdtree.query(p, k=1)[1]
            taps[lone, 0], wts[lone, 0], tot[lone, 0] = near, 1.0, 1.0
        return taps, wts / tot


def subpixel_rays(k: F64, pose: F64, width: int, height: int, distortion: Any,
                  supersample: int) -> list[tuple[F64, F64]]:
    """Ray bundles (world origins and unit directions, pixels row-major) through the
    ``supersample²`` stratified points of every pixel (:func:`subpixel_offsets`)."""
    dist = np.zeros(4) if distortion is None else np.asarray(distortion, dtype=np.float64)
    cam = Camera(np.asarray(k, dtype=np.float64), dist, np.asarray(pose, dtype=np.float64),
                 width, height)
    offsets = subpixel_offsets(supersample)
    return [cam.rays(cam.pixel_grid(offset=(float(dx), float(dy))))
            for dy in offsets for dx in offsets]


def cast(surface: Surface, o: F64, d: F64) -> tuple[Any, NDArray[np.bool_]]:
    """Open3D's ray-cast answer for rays ``o + t d`` and which of them hit."""
    ans = surface.scene().cast_rays(
        tensor(np.concatenate([o, d], 1).astype(np.float32)))
    return ans, np.isfinite(ans["t_hit"].numpy())


def relight_rays(surface: Surface, o: F64, d: F64, light_position: F64, intensity: F64,
                 predict: Predict, filter: Filter = "bilinear") -> F64:
    """Radiance (N, 3) along rays ``o + t d`` (d unit) of the material on ``surface``."""
    light_position = np.asarray(light_position, dtype=np.float64)
    intensity = np.asarray(intensity, dtype=np.float64)
    ans, hit = cast(surface, o, d)
    t = ans["t_hit"].numpy().astype(np.float64)
    p = o[hit] + d[hit] * t[hit, None]
    prim = ans["primitive_ids"].numpy()[hit].astype(np.int64)
    taps, wts = surface.texel_taps(prim, ans["primitive_uvs"].numpy()[hit].astype(np.float64),
                                   filter)
    to_l = light_position[None, :] - p
    d2 = np.sum(to_l**2, axis=1)
    wi_w = to_l / np.sqrt(d2)[:, None]
    wo_w = -d[hit]
    v0, v1, v2 = (surface.vertices[surface.triangles[prim, k]] for k in range(3))
    face_n = np.cross(v1 - v0, v2 - v0)
    face_n /= np.maximum(np.linalg.norm(face_n, axis=1, keepdims=True), 1e-30)
    face_n *= np.sign(np.sum(face_n * wo_w, axis=1, keepdims=True))  # towards the camera
    so = p + 1e-4 * surface.size * face_n
    rays = np.concatenate([so, light_position[None, :] - so], 1).astype(np.float32)
    lit = ~surface.scene().test_occlusions(tensor(rays), tnear=0.0, tfar=1.0).numpy()
    frames = surface.frames()
    val = np.zeros((p.shape[0], 3))
    for k in range(taps.shape[1]):
        use = (wts[:, k] > 0) & lit
        if not use.any():
            continue
        fr = frames[taps[use, k]]
        wi = np.einsum("nij,nj->ni", fr, wi_w[use])
        wo = np.einsum("nij,nj->ni", fr, wo_w[use])
        ok = (wi[:, 2] > 0) & (wo[:, 2] > 0)
        idx = np.nonzero(use)[0][ok]
        if idx.size:
            val[idx] += wts[idx, k, None] * np.asarray(
                predict(taps[idx, k], wi[ok], wo[ok]), dtype=np.float64)
    out = np.zeros((o.shape[0], 3))
    out[hit] = val * (intensity[None, :] / d2[:, None])
    return out


def relight(surface: Surface, camera: Mapping[str, Any], light_position: F64, intensity: F64,
            predict: Predict, exposure: float = 1.0, supersample: int = 3,
            filter: Filter = "bilinear") -> tuple[F64, NDArray[np.bool_]]:
    """Predicted image (H, W, 3) seen by ``camera`` (``K`` COLMAP convention,
    ``cam_from_world`` 3×4, ``width``, ``height``, optional ``distortion``) under a point
    light (the mean over ``supersample²`` rays per pixel, times ``exposure``), and the
    mesh's hit mask through the pixel centres."""
    if supersample < 1:
        raise ValueError("supersample must be at least 1")
    k = np.asarray(camera["K"], dtype=np.float64)
    pose = np.asarray(camera["cam_from_world"], dtype=np.float64)
    w, h = int(camera["width"]), int(camera["height"])
    dist = camera.get("distortion")
    img = np.zeros((h, w, 3))
    bundles = subpixel_rays(k, pose, w, h, dist, supersample)
    for o, d in bundles:
        img += relight_rays(surface, o, d, light_position, intensity, predict,
                            filter).reshape(img.shape)
    _, hit = cast(surface, *pixel_rays(k, pose, w, h, dist))
    return img * (exposure / len(bundles)), hit.reshape(h, w)


def reduce_camera(camera: Mapping[str, Any], factor: int) -> dict[str, Any]:
    """The camera of an image reduced ``factor``× by block means (pixel (c, r) of the
    result covers pixels [c·f, (c+1)·f) of the original): K's first two rows divided by
    ``factor`` (COLMAP convention, continuous coordinates), width/height floored."""
    out = dict(camera)
    if factor > 1:
        k = np.array(camera["K"], dtype=np.float64)
        k[:2] /= factor
        out.update(K=k.tolist(), width=int(camera["width"]) // factor,
                   height=int(camera["height"]) // factor)
    return out


def reduce_image(image: F64, factor: int) -> F64:
    """Block means of ``factor`` × ``factor`` pixels (the rest cropped), as :func:`reduce_camera`."""
    if factor <= 1:
        return image
    h, w = image.shape[0] // factor, image.shape[1] // factor
    x = np.asarray(image, dtype=np.float64)[:h * factor, :w * factor]
    return x.reshape(h, factor, w, factor, *x.shape[2:]).mean(axis=(1, 3))


def image_error(pred: F64, photo: F64, mask: NDArray[np.bool_]) -> dict[str, float]:
    """Relative RMS ``sqrt(Σ(p − y)² / Σ y²)`` and relative L1 over the ``mask`` pixels."""
    p = np.asarray(pred, dtype=np.float64)[mask]
    y = np.asarray(photo, dtype=np.float64)[mask]
    den2 = float(np.sum(y**2))
    den1 = float(np.sum(np.abs(y)))
    return {"rel_rms": math.sqrt(float(np.sum((p - y) ** 2)) / den2) if den2 > 0 else math.nan,
            "rel_l1": float(np.sum(np.abs(p - y))) / den1 if den1 > 0 else math.nan}


# ============================================================================ pictures


def _srgb8(x: F64) -> NDArray[np.uint8]:
    x = np.clip(x, 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(s * 255.0).astype(np.uint8)


def error_map(pred: F64, photo: F64, mask: NDArray[np.bool_] | None = None,
              eps: float | None = None) -> F64:
    """Per pixel ``|pred − photo| / (photo + ε)`` on the channel mean, clipped to [0, 1]
    (ε: 1 % of the photo's 99th percentile); 0 outside ``mask``."""
    p = np.asarray(pred, dtype=np.float64).mean(axis=2)
    y = np.asarray(photo, dtype=np.float64).mean(axis=2)
    if eps is None:
        ref = y[mask] if mask is not None and mask.any() else y.ravel()
        eps = max(0.01 * float(np.percentile(ref, 99)) if ref.size else 0.0, 1e-12)
    e = np.clip(np.abs(p - y) / (np.abs(y) + eps), 0.0, 1.0)
    if mask is not None:
        e = np.where(mask, e, 0.0)
    return e


def side_by_side(photo: F64, pred: F64, mask: NDArray[np.bool_] | None = None
                 ) -> NDArray[np.uint8]:
    """An (H, 3W, 3) RGB picture: photo | prediction | error map. Both images share one
    exposure (the photo's 99th percentile over ``mask`` maps to 1) and are sRGB-encoded;
    the error map (:func:`error_map`) goes through the inferno colour ramp."""
    import cv2

    photo = np.nan_to_num(np.asarray(photo, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    pred = np.nan_to_num(np.asarray(pred, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    ref = photo[mask] if mask is not None and mask.any() else photo.reshape(-1, 3)
    scale = float(np.percentile(ref, 99)) if ref.size else 0.0
    scale = scale if scale > 0 else 1.0
    e = error_map(pred, photo, mask)
    ramp = cv2.applyColorMap(np.round(e * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1]
    return np.concatenate([_srgb8(photo / scale), _srgb8(pred / scale), ramp], axis=1)


def encode_png(rgb: NDArray[np.uint8]) -> bytes:
    """PNG bytes of an (H, W, 3) RGB uint8 image (deterministic)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise ValueError("PNG encoding failed")
    return bytes(buf.tobytes())
