"""Texel size from the capture: the atlas resolution that matches the images' detail.

A texel gets one sample per image that sees it lit, whatever its size, so the number of
samples per texel is set by the rig (views × lights × visibility), not by the atlas. What
the atlas decides is how much of the images' spatial detail survives: texels larger than
a pixel's footprint on the surface blur the texture, texels smaller than it add unknowns
that no pixel separates (neighbouring texels then share the same pixels and a fit has
several times the unknowns for the same data). So the default texel side is the surface
footprint of one pixel, seen frontally at the typical distance of the views:

    footprint = median over the views' surface hits of z² / (fx · fy)     (m² per pixel)
    texels    = surface area / (texel_footprint² · footprint)
    atlas     = sqrt(texels / fill)      (fill: the share of the atlas that charts cover)

The same pass estimates the samples each texel will get (area-weighted surface points:
in frame, unoccluded and facing the camera, facing the light and not in its cast shadow),
which the registration report states and which decides how much a fit must regularise.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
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


def texel_budget(vertices: F64, triangles: NDArray[np.integer],
                 cameras: Mapping[str, Camera], images: Sequence[tuple[str, F64]], *,
                 texel_footprint: float = 1.0, fill: float = DEFAULT_FILL,
                 n_points: int = 4000, seed: int = 0) -> dict[str, Any]:
    """The texel count and atlas side for a mesh seen by ``cameras`` (view id →
    :class:`~acquisition.camera.Camera`), and the samples per texel expected from ``images`` (one
    ``(view id, light position)`` per image)."""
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
    texels = total_area / (texel_footprint**2 * footprint)
    side = int(np.clip(math.ceil(math.sqrt(texels / fill) / 8) * 8, MIN_ATLAS, MAX_ATLAS))

    # ---- samples per texel: how many images see each surface point lit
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
    observed = count[count > 0]
    return {
        "texels": int(round(texels)), "atlas_resolution": side,
        "pixel_footprint_m": math.sqrt(footprint), "texel_footprint": texel_footprint,
        "surface_area_m2": total_area, "fill_assumed": fill,
        "expected_samples_per_texel": {
            "median": float(np.median(observed)) if observed.size else 0.0,
            "p10": float(np.percentile(observed, 10)) if observed.size else 0.0,
            "unobserved_fraction": float(np.mean(count == 0)),
        },
    }


def refit_side(target_texels: int, got_texels: int, side: int) -> int:
    """The atlas side that gives ``target_texels`` when ``side`` gave ``got_texels``."""
    if got_texels <= 0:
        return side
    new = side * math.sqrt(target_texels / got_texels)
    return int(np.clip(math.ceil(new / 8) * 8, MIN_ATLAS, MAX_ATLAS))
