"""Texel size from the capture: the atlas resolution that matches the images' detail and
gives every texel enough data.

**How a pixel becomes a sample** (:mod:`acquisition.extract`): every image that sees a
texel lit gives that texel *one* sample, whatever the texel's size: the bilinear read at
its centre, or, where the texel covers pixels, the mean of the pixels whose rays hit the
surface inside its cell. So the samples per texel are set by the rig (views × lights ×
visibility) and do not change with the texel size; what the texel size changes is the
number of texels (hence of samples: total samples ≈ texels × samples per texel) and the
pixels averaged into each sample (≈ texel area / pixel footprint area). Measured on the
tiny synthetic dome (32 images, 256 px, hull + MVS mesh) at texels of 1, 2 and 4 pixel
footprints: 291 647 / 73 869 / 18 447 texels, 1.51 M / 383 k / 95.6 k samples, and the
same samples per texel at every size (mean 5.18, median 2, 47 % of texels with none); the
estimate below said 47 % unobserved before any texel existed.

**The default texel size.** A texel's BRDF is fitted from the pixels of its samples: its
*pixel observations* are (samples per texel) × (pixels per sample). With few images a
texel one pixel wide rests on a handful of single pixels, each carrying the
misregistration and aliasing of its view, and the fit generalises worse (tiny dome, a
median of 9 images per observed point: microfacet held-out SER 0.415 at 1 footprint, 0.367
at 2, 0.351 at 3, 0.33–0.34 at 4, 0.31–0.34 at 6–8; its time falls with the samples, 93 →
23 → 10 s from 1 to 4; tiny coaxial, 4 images per point: 0.335 at 1 footprint, 0.285 at ~5,
0.254 at ~12, the fit 375 → 4 s). With many images per point the size hardly matters (tiny
planar, 32 images: 0.467–0.470 from 2 to 13 footprints). So the default side is chosen so that a
texel gets ``target_observations_per_texel`` pixel observations from the median observed
surface point, and never smaller than one pixel's footprint:

    footprint = median over the views' surface hits of z² / (fx · fy)     (m² per pixel)
    n         = median, over the surface points some image sees lit, of those images
    k         = clip(sqrt(target / n), 1, MAX_TEXEL_FOOTPRINT)   (texel side in footprints)
    texels    = surface area / (k² · footprint)
    atlas     = sqrt(texels / fill)      (fill: the share of the atlas that charts cover)

A rig with many images per surface point (a full dome) keeps texels one pixel wide; one
with few (coaxial, a sparse dome) gets larger texels. A given ``texel_footprint`` is ``k``
as given (and ``atlas_resolution`` bypasses all this).

**Memory cap.** Texels one pixel wide on a large capture can make more data than the fits
queued on it can hold: a medium dome (576 images of 0.26 MP) gave 573 725 texels and 71.1 M
samples, for which the default ``microfacet`` fit needed an estimated 19.6 GiB and ``pca``
107.9 GiB against a worker admitting 9.4 GiB. The caller may pass ``texel_cap``: given the
mean samples per texel expected, the most texels its fits can hold (:class:`TexelCap`,
computed by the service from each queued fit's own memory estimate and the workers'
memory). An automatic texel size larger than that grows its texels to
``k = sqrt(area / (cap · footprint))`` footprints (beyond ``MAX_TEXEL_FOOTPRINT`` if need
be) and the report says so (``texel_cap``). A cap below :data:`MIN_CAPPED_TEXELS` is not
applied (a material that coarse helps nobody): the fit that set it is refused at admission
with its estimate, and the report warns.

The samples each texel will get come from area-weighted surface points (in frame,
unoccluded and facing the camera, facing the light and not in its cast shadow); the
registration report states them (``expected_samples_per_texel``: median and p10 over the
observed points, median and mean over all, unobserved fraction), to compare with the
extraction's ``samples_per_texel`` (whose median counts every texel, unobserved ones too).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from acquisition.camera import Camera
from acquisition.o3dtensor import tensor

F64 = NDArray[np.float64]

#: Smallest and largest automatic atlas side (texels).
MIN_ATLAS, MAX_ATLAS = 32, 4096
#: Share of the atlas covered by charts, before the first atlas is measured.
DEFAULT_FILL = 0.65
#: Pixel observations per texel the automatic texel size aims at (see the module docstring).
DEFAULT_TARGET_OBSERVATIONS = 144.0
#: Largest automatic texel side, in pixel footprints (a memory cap may exceed it).
MAX_TEXEL_FOOTPRINT = 16.0
#: A memory cap below this many texels is not applied (see the module docstring).
MIN_CAPPED_TEXELS = 4096
#: The share of a cap the automatic texel count aims at: the atlas's real fill is known
#: only once its charts are packed, and the count it gives may overshoot by a few percent.
CAP_MARGIN = 0.9


@dataclass(frozen=True)
class TexelCap:
    """The most texels the fits queued on a capture can hold, and why (shown in the report)."""

    texels: int
    reason: str


#: Given the mean samples per texel the capture will give, its :class:`TexelCap` (None: no cap).
TexelCapFn = Callable[[float], TexelCap | None]


def _surface_points(vertices: F64, triangles: NDArray[np.integer], n: int,
                    rng: np.random.Generator) -> tuple[F64, F64]:
    """``n`` area-weighted random surface points and their face normals."""
    p = vertices[triangles]
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    tri = rng.choice(len(triangles), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    pts = np.einsum("nk,nkd->nd", w, p[tri])
    nrm = cross[tri] / np.maximum(2 * area[tri, None], 1e-30)
    return pts, nrm


def texel_footprint_for(samples_median: float, target: float) -> float:
    """The texel side, in pixel footprints, that gives ``target`` pixel observations to a
    texel seen by ``samples_median`` images: ``sqrt(target / samples_median)``, at least one
    footprint (a texel is never smaller than a pixel) and at most ``MAX_TEXEL_FOOTPRINT``."""
    if samples_median <= 0:
        return MAX_TEXEL_FOOTPRINT
    return float(np.clip(math.sqrt(target / samples_median), 1.0, MAX_TEXEL_FOOTPRINT))


def texel_budget(vertices: F64, triangles: NDArray[np.integer],
                 cameras: Mapping[str, Camera], images: Sequence[tuple[str, F64]], *,
                 texel_footprint: float | None = None,
                 target_observations: float = DEFAULT_TARGET_OBSERVATIONS,
                 fill: float = DEFAULT_FILL, n_points: int = 4000,
                 texel_cap: TexelCapFn | None = None, seed: int = 0) -> dict[str, Any]:
    """The texel count and atlas side for a mesh seen by ``cameras`` (view id →
    :class:`~acquisition.camera.Camera`), and the samples per texel expected from ``images`` (one
    ``(view id, light position)`` per image). ``texel_footprint`` (the texel side in pixel
    footprints) is chosen from ``target_observations`` when None or 0, then grown to what
    ``texel_cap`` allows (see the module docstring)."""
    verts = np.asarray(vertices, dtype=np.float64)
    tris = np.asarray(triangles, dtype=np.int64)
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = tensor(verts.astype(np.float32))
    mesh.triangle.indices = tensor(tris.astype(np.uint32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    p = verts[tris]
    total_area = float(0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]),
                                            axis=1).sum())
    size = float(np.max(verts.max(axis=0) - verts.min(axis=0)))

    # ---- pixel footprint: every few pixels of every view, cast at the mesh
    foot: list[F64] = []
    for cam in cameras.values():
        k = np.asarray(cam.K, dtype=np.float64)
        step = max(1, int(math.sqrt(cam.width * cam.height / 4096)))
        d_cam = cam.cam_rays(cam.pixel_grid(step))
        d_cam /= d_cam[:, 2:3]  # unit z in the camera frame: the hit's t is its depth
        d = d_cam @ cam.cam_from_world[:, :3]
        o = np.broadcast_to(cam.centre, d.shape)
        hit = scene.cast_rays(tensor(np.concatenate([o, d], 1).astype(np.float32)))
        z = hit["t_hit"].numpy().astype(np.float64)
        z = z[np.isfinite(z)]
        if z.size:
            foot.append(z**2 / (k[0, 0] * k[1, 1]))
    if not foot:
        return {"texels": None, "reason": "no view sees the mesh"}
    footprint = float(np.median(np.concatenate(foot)))

    # ---- samples per texel: how many images see each surface point lit (not a function
    # of the texel size: one sample per image and texel)
    count = _lit_views(scene, verts, tris, size, cameras, images, n_points, seed)
    observed = count[count > 0]
    median_obs = float(np.median(observed)) if observed.size else 0.0
    expected = {
        "median": median_obs,
        "p10": float(np.percentile(observed, 10)) if observed.size else 0.0,
        "median_all": float(np.median(count)),
        "mean": float(count.mean()),
        "unobserved_fraction": float(np.mean(count == 0)),
    }

    # ---- the texel side
    automatic = not texel_footprint
    kf = (float(texel_footprint) if texel_footprint
          else texel_footprint_for(median_obs, target_observations))
    texels = total_area / (kf**2 * footprint)
    capped: dict[str, Any] | None = None
    cap = texel_cap(expected["mean"]) if automatic and texel_cap is not None else None
    if cap is not None and texels > CAP_MARGIN * cap.texels:
        capped = {"texels": cap.texels, "reason": cap.reason, "uncapped_texels": int(texels),
                  "uncapped_texel_footprint": kf,
                  "applied": cap.texels >= MIN_CAPPED_TEXELS}
        if capped["applied"]:
            texels = CAP_MARGIN * cap.texels
            kf = math.sqrt(total_area / (texels * footprint))
    side = int(np.clip(math.ceil(math.sqrt(texels / fill) / 8) * 8, MIN_ATLAS, MAX_ATLAS))
    return {
        "texels": int(round(texels)), "atlas_resolution": side,
        "pixel_footprint_m": math.sqrt(footprint), "texel_footprint": kf,
        "texel_footprint_automatic": automatic,
        "target_observations_per_texel": target_observations if automatic else None,
        "expected_observations_per_texel": median_obs * kf**2,
        "texel_side_m": kf * math.sqrt(footprint),
        "surface_area_m2": total_area, "fill_assumed": fill,
        "expected_samples_per_texel": expected,
        "expected_samples": int(round(texels * expected["mean"])),
        "texel_cap": capped,
    }


def _lit_views(scene: o3d.t.geometry.RaycastingScene, verts: F64, tris: NDArray[np.int64],
               size: float, cameras: Mapping[str, Camera], images: Sequence[tuple[str, F64]],
               n_points: int, seed: int) -> NDArray[np.int64]:
    """For ``n_points`` area-weighted surface points, the number of ``images`` that see each
    lit: in frame, unoccluded and facing the camera, facing the light, not in its shadow."""
    rng = np.random.default_rng(seed)
    pts, nrm = _surface_points(verts, tris, n_points, rng)
    origin = pts + 1e-4 * size * nrm
    seen: dict[str, NDArray[np.bool_]] = {}
    for vid, cam in cameras.items():
        uv, z = cam.project(pts)
        to_c = cam.centre[None, :] - origin
        ok = (z > 0) & cam.in_image(uv)
        ok &= np.sum(to_c * nrm, axis=1) > 0
        occ = scene.test_occlusions(tensor(np.concatenate([origin, to_c], 1)
                                                    .astype(np.float32)), tnear=0.0,
                                    tfar=1.0).numpy()
        seen[vid] = ok & ~occ
    lit_cache: dict[bytes, NDArray[np.bool_]] = {}
    count = np.zeros(n_points, dtype=np.int64)
    for vid, light in images:
        if vid not in seen:
            continue
        lp = np.asarray(light, dtype=np.float64)
        key = np.round(lp, 6).tobytes()
        if key not in lit_cache:
            to_l = lp[None, :] - origin
            lit = np.sum(to_l * nrm, axis=1) > 0
            occ = scene.test_occlusions(tensor(np.concatenate([origin, to_l], 1)
                                                        .astype(np.float32)), tnear=0.0,
                                        tfar=1.0).numpy()
            lit_cache[key] = lit & ~occ
        count += seen[vid] & lit_cache[key]
    return count


def refit_side(target_texels: int, got_texels: int, side: int) -> int:
    """The atlas side that gives ``target_texels`` when ``side`` gave ``got_texels``."""
    if got_texels <= 0:
        return side
    new = side * math.sqrt(target_texels / got_texels)
    return int(np.clip(math.ceil(new / 8) * 8, MIN_ATLAS, MAX_ATLAS))
