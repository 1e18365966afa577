"""UV atlas (Open3D ``compute_uvatlas``) and the texel map: every atlas texel whose centre
falls inside a triangle's UV image gets the surface point, interpolated normal, tangent frame
(tangent = ∂p/∂u orthogonalised against the normal, bitangent = normal × tangent) and the
surface area it covers. UV v is up: texel row = floor((1 − v)·H), column = floor(u·W).

The rasterisation is a ray cast against the mesh laid out in UV space (Open3D's
``RaycastingScene``): one vectorised query for all texel centres.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from acquisition.registration.errors import RegistrationError
from acquisition.registration.geometry import Mesh
from acquisition.texels import TexelMap, texel_centre_uv

F64 = NDArray[np.float64]


def uv_atlas(mesh: Mesh, resolution: int, partitions: int, gutter: float,
             threads: int) -> tuple[Mesh, dict[str, float]]:
    """``mesh`` with ``triangle_uvs`` from Open3D's UV atlas (the mesh must be manifold)."""
    t = o3d.t.geometry.TriangleMesh()
    t.vertex.positions = o3d.core.Tensor(mesh.vertices.astype(np.float32))
    t.triangle.indices = o3d.core.Tensor(mesh.triangles.astype(np.int64))
    try:
        stretch, charts, _ = t.compute_uvatlas(size=resolution, gutter=gutter,
                                               parallel_partitions=max(1, partitions),
                                               nthreads=threads)
    except RuntimeError as exc:
        raise RegistrationError(f"UV atlas failed on the reconstructed mesh: {exc}",
                                reason="geometry_failed", stage="atlas") from None
    uvs = t.triangle.texture_uvs.numpy().astype(np.float64).reshape(-1, 3, 2)
    out = Mesh(mesh.vertices, mesh.triangles, mesh.vertex_normals, uvs)
    return out, {"max_stretch": float(stretch), "charts": int(charts)}


def triangle_tangents(mesh: Mesh) -> F64:
    """∂p/∂u per triangle (F,3), unit; falls back to an edge where the UV map is degenerate."""
    assert mesh.triangle_uvs is not None
    p = mesh.vertices[mesh.triangles]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    d1 = mesh.triangle_uvs[:, 1] - mesh.triangle_uvs[:, 0]
    d2 = mesh.triangle_uvs[:, 2] - mesh.triangle_uvs[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    safe = np.where(np.abs(det) > 1e-20, det, 1.0)
    t = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / safe[:, None]
    bad = (np.abs(det) <= 1e-20) | (np.linalg.norm(t, axis=1) < 1e-20)
    t[bad] = e1[bad]
    return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-30)


def texel_map(mesh: Mesh, resolution: int | tuple[int, int]) -> TexelMap:
    """Rasterise the atlas at ``resolution`` (H, W) into a :class:`TexelMap`."""
    assert mesh.triangle_uvs is not None
    h, w = (resolution, resolution) if isinstance(resolution, int) else resolution
    uvs = mesh.triangle_uvs
    f = uvs.shape[0]
    flat = np.concatenate([uvs.reshape(-1, 2), np.zeros((3 * f, 1))], axis=1)
    tm = o3d.t.geometry.TriangleMesh()
    tm.vertex.positions = o3d.core.Tensor(flat.astype(np.float32))
    tm.triangle.indices = o3d.core.Tensor(np.arange(3 * f, dtype=np.uint32).reshape(f, 3))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(tm)
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    u, v = texel_centre_uv(rows.ravel(), cols.ravel(), (h, w)).T
    rays = np.zeros((u.size, 6), dtype=np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = u, v, 1.0, -1.0
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    hit = np.isfinite(ans["t_hit"].numpy())
    prim = ans["primitive_ids"].numpy()[hit].astype(np.int64)
    buv = ans["primitive_uvs"].numpy()[hit].astype(np.float64)
    bary = np.stack([1.0 - buv[:, 0] - buv[:, 1], buv[:, 0], buv[:, 1]], axis=1)
    tri = mesh.triangles[prim]
    pos = np.einsum("nk,nkd->nd", bary, mesh.vertices[tri])
    nrm = np.einsum("nk,nkd->nd", bary, mesh.vertex_normals[tri])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
    tan = triangle_tangents(mesh)[prim]
    tan = tan - np.sum(tan * nrm, axis=1, keepdims=True) * nrm
    tn = np.linalg.norm(tan, axis=1, keepdims=True)
    # tangent parallel to the normal (degenerate): any perpendicular direction
    alt = np.cross(nrm, np.where(np.abs(nrm[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    tan = np.where(tn > 1e-9, tan / np.maximum(tn, 1e-30), alt / np.linalg.norm(alt, axis=1,
                                                                               keepdims=True))
    bit = np.cross(nrm, tan)
    p = mesh.vertices[mesh.triangles]
    a3 = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    d1, d2 = uvs[:, 1] - uvs[:, 0], uvs[:, 2] - uvs[:, 0]
    auv = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1])
    texel_uv_area = 1.0 / (h * w)
    area = np.where(auv[prim] > 0, a3[prim] / np.maximum(auv[prim], 1e-30) * texel_uv_area, 0.0)
    ij = np.stack([rows.ravel()[hit], cols.ravel()[hit]], axis=1).astype(np.int32)
    tuv = np.stack([u[hit], v[hit]], axis=1)
    return TexelMap(position=pos.astype(np.float32), normal=nrm.astype(np.float32),
                    tangent=tan.astype(np.float32), bitangent=bit.astype(np.float32),
                    uv=tuv.astype(np.float32), ij=ij, area=area.astype(np.float32),
                    resolution=(h, w),
                    attrs={"frame": "rig", "units": "m",
                           "generator": "acquisition.registration"})


def atlas_coverage(mesh: Mesh, texels: TexelMap) -> float:
    """Texel area over mesh area: how much of the surface the atlas covers."""
    total = float(mesh.triangle_areas.sum())
    return float(texels.area.astype(np.float64).sum() / total) if total > 0 else 0.0
