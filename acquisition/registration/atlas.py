"""UV atlas and the texel map: every atlas texel whose centre
falls inside a triangle's UV image gets the surface point, interpolated normal, tangent frame
(tangent = ∂p/∂u orthogonalised against the normal, bitangent = normal × tangent) and the
surface area it covers. UV v is up: texel row = floor((1 − v)·H), column = floor(u·W).

Two atlases (``RegistrationOptions.atlas_method``):

* ``charts`` (the default, deterministic): charts grown over edge-adjacent triangles whose
  normals lie within ``CHART_MAX_ANGLE_DEG`` of the chart's first triangle, each projected
  orthographically onto the plane of that normal (so no triangle flips, stretch at most
  1/cos of the angle), turned to its principal axes, all at one texel density, and shelf-packed
  with the largest density that fits. The same mesh always gives the same UVs, bit for bit.
* ``uvatlas``: Open3D's ``compute_uvatlas`` (Microsoft UVAtlas, isocharts): lower stretch
  and a denser packing, but UVAtlas draws its random choices from ``std::random_device``
  (microsoft/UVAtlas#84, isl-org/Open3D#6348), so two runs on one mesh give other charts and
  another texel count whatever the threads, partitions or seeds.

The rasterisation is a ray cast against the mesh laid out in UV space (Open3D's
``RaycastingScene``): one vectorised query for all texel centres.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from acquisition.o3dtensor import tensor
from acquisition.registration.errors import RegistrationError
from acquisition.registration.geometry import Mesh
from acquisition.texels import TexelMap, texel_centre_uv

F64 = NDArray[np.float64]


#: Largest angle between a triangle's normal and its chart's projection direction.
CHART_MAX_ANGLE_DEG = 45.0
#: Charts of fewer triangles join a neighbour whose axis is within this angle of all of them.
CHART_MIN_FACES = 16
CHART_MERGE_ANGLE_DEG = 70.0


def uv_atlas(mesh: Mesh, resolution: int, partitions: int, gutter: float,
             threads: int, method: str = "charts") -> tuple[Mesh, dict[str, Any]]:
    """``mesh`` with ``triangle_uvs``: :func:`chart_atlas` (``method='charts'``) or Open3D's
    UV atlas (``'uvatlas'``; the mesh must be manifold, not reproducible)."""
    if method == "charts":
        return chart_atlas(mesh, resolution, gutter)
    t = o3d.t.geometry.TriangleMesh()
    t.vertex.positions = tensor(mesh.vertices.astype(np.float32))
    t.triangle.indices = tensor(mesh.triangles.astype(np.int64))
    try:
        stretch, charts, _ = t.compute_uvatlas(size=resolution, gutter=gutter,
                                               parallel_partitions=max(1, partitions),
                                               nthreads=threads)
    except RuntimeError as exc:
        raise RegistrationError(f"UV atlas failed on the reconstructed mesh: {exc}",
                                reason="geometry_failed", stage="atlas") from None
    uvs = t.triangle.texture_uvs.numpy().astype(np.float64).reshape(-1, 3, 2)
    out = Mesh(mesh.vertices, mesh.triangles, mesh.vertex_normals, uvs)
    return out, {"method": "uvatlas", "max_stretch": float(stretch), "charts": int(charts)}


def _face_adjacency(triangles: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """CSR (offsets, neighbours) of the triangles sharing an edge, in a fixed order."""
    f = triangles.shape[0]
    a = triangles[:, [0, 1, 2]].reshape(-1)
    b = triangles[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    face = np.repeat(np.arange(f, dtype=np.int64), 3)
    order = np.lexsort((face, hi, lo))
    lo, hi, face = lo[order], hi[order], face[order]
    same = (lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1])  # consecutive faces on one edge
    pa, pb = face[:-1][same], face[1:][same]
    src = np.concatenate([pa, pb])
    dst = np.concatenate([pb, pa])
    order = np.lexsort((dst, src))
    src, dst = src[order], dst[order]
    offsets = np.zeros(f + 1, dtype=np.int64)
    np.add.at(offsets, src + 1, 1)
    return np.cumsum(offsets), dst


def _grow_charts(normals: F64, offsets: NDArray[np.int64], nbrs: NDArray[np.int64],
                 cos_max: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Chart id per triangle and each chart's seed triangle: breadth-first from the lowest
    unassigned triangle, through edge neighbours whose normal is within ``cos_max`` of the
    seed's."""
    f = normals.shape[0]
    chart = np.full(f, -1, dtype=np.int64)
    n_charts = 0
    seeds: list[int] = []
    for seed in range(f):
        if chart[seed] >= 0:
            continue
        axis = normals[seed]
        chart[seed] = n_charts
        seeds.append(seed)
        queue = [seed]
        while queue:
            nxt: list[int] = []
            for t in queue:
                cand = nbrs[offsets[t]:offsets[t + 1]]
                cand = cand[chart[cand] < 0]
                cand = cand[normals[cand] @ axis >= cos_max]
                chart[cand] = n_charts
                nxt.extend(cand.tolist())
            queue = nxt
        n_charts += 1
    return chart, np.asarray(seeds, dtype=np.int64)


def _absorb_small(chart: NDArray[np.int64], seeds: NDArray[np.int64], normals: F64,
                  offsets: NDArray[np.int64], nbrs: NDArray[np.int64], min_faces: int,
                  cos_merge: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Charts of fewer than ``min_faces`` triangles (slivers the growth left) joined, in
    chart order, to the neighbouring chart they share most edges with when every one of
    their normals is within ``cos_merge`` of its axis (the seed's normal); the charts
    renumbered in order, and their seeds."""
    chart = chart.copy()
    n = seeds.size
    axis = normals[seeds]
    counts = np.bincount(chart, minlength=n)
    src = np.repeat(np.arange(chart.size), np.diff(offsets))
    for c in np.flatnonzero(counts < min_faces):
        faces = np.flatnonzero(chart == c)
        edge = chart[nbrs[np.isin(src, faces)]]
        edge = edge[edge != c]
        if edge.size == 0:
            continue
        cands, hits = np.unique(edge, return_counts=True)
        for k in np.argsort(-hits, kind="stable"):
            target = int(cands[k])
            if np.all(normals[faces] @ axis[target] >= cos_merge):
                chart[faces] = target
                counts[target] += faces.size
                counts[c] = 0
                break
    kept, renum = np.unique(chart, return_inverse=True)
    return renum.astype(np.int64), seeds[kept]


def _shelf_pack(sizes: F64, scale: float, gutter: float, width: int
                ) -> tuple[NDArray[np.float64], float] | None:
    """Shelf packing of charts ``sizes`` (C,2) metres at ``scale`` texels/m in rows of
    ``width`` texels, tallest first: (C,2) texel offsets and the height used, or None if
    a chart is wider than the atlas."""
    cells = np.ceil(sizes * scale + gutter)
    if cells[:, 0].max(initial=0) > width:
        return None
    order = np.lexsort((np.arange(len(cells)), -cells[:, 1]))
    offs = np.zeros((len(cells), 2))
    x = y = shelf = 0.0
    for c in order:
        w, h = cells[c]
        if x + w > width:
            x, y, shelf = 0.0, y + shelf, 0.0
        offs[c] = (x, y)
        x += w
        shelf = max(shelf, h)
    return offs, y + shelf


def chart_atlas(mesh: Mesh, resolution: int, gutter: float,
                max_angle_deg: float = CHART_MAX_ANGLE_DEG) -> tuple[Mesh, dict[str, Any]]:
    """A deterministic atlas of ``resolution``² texels (see the module docstring)."""
    tri = mesh.triangles.astype(np.int64)
    p = mesh.vertices[tri]  # (F,3,3)
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    norm = np.linalg.norm(cross, axis=1, keepdims=True)
    normals = np.where(norm > 0, cross / np.maximum(norm, 1e-300), [[0.0, 0.0, 1.0]])
    offsets, nbrs = _face_adjacency(tri)
    chart, seeds = _grow_charts(normals, offsets, nbrs,
                                float(np.cos(np.radians(max_angle_deg))))
    chart, seeds = _absorb_small(chart, seeds, normals, offsets, nbrs, CHART_MIN_FACES,
                          float(np.cos(np.radians(CHART_MERGE_ANGLE_DEG))))
    n_charts = int(chart.max()) + 1 if chart.size else 0
    uv = np.zeros((tri.shape[0], 3, 2))
    order = np.argsort(chart, kind="stable")
    bounds = np.searchsorted(chart[order], np.arange(n_charts + 1))
    stretch = 1.0
    for c in range(n_charts):
        faces = order[bounds[c]:bounds[c + 1]]
        axis = normals[seeds[c]]
        helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
        e1 = np.cross(axis, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        q = p[faces] @ np.stack([e1, e2], axis=1)  # (n,3,2) metres in the chart's plane
        flat = q.reshape(-1, 2)
        centred = flat - flat.mean(axis=0)
        _, vecs = np.linalg.eigh(centred.T @ centred)
        vecs = vecs[:, ::-1]  # major axis along u
        vecs = vecs * np.where(vecs[np.argmax(np.abs(vecs), axis=0), [0, 1]] < 0, -1.0, 1.0)
        q = (q - flat.mean(axis=0)) @ vecs
        uv[faces] = q - q.reshape(-1, 2).min(axis=0)
        stretch = max(stretch, float(1.0 / np.min(normals[faces] @ axis)))
    sizes = np.zeros((n_charts, 2))
    np.maximum.at(sizes, chart, uv.max(axis=1))
    # the largest texel density at which the packed charts fit the square
    lo, hi = 0.0, resolution / max(float(sizes.max(initial=0.0)), 1e-12)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        packed = _shelf_pack(sizes, mid, gutter, resolution)
        if packed is not None and packed[1] <= resolution:
            lo = mid
        else:
            hi = mid
    if lo <= 0:
        raise RegistrationError("UV atlas failed: the charts do not fit the atlas",
                                reason="geometry_failed", stage="atlas")
    packed = _shelf_pack(sizes, lo, gutter, resolution)
    assert packed is not None
    offs = packed[0] + 0.5 * gutter
    texel = uv * lo + offs[chart][:, None, :]  # texel units, y down
    out_uv = np.stack([texel[..., 0] / resolution, 1.0 - texel[..., 1] / resolution], axis=-1)
    out = Mesh(mesh.vertices, mesh.triangles, mesh.vertex_normals, out_uv)
    return out, {"method": "charts", "max_stretch": stretch, "charts": n_charts,
                 "texels_per_m": lo}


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
    tm.vertex.positions = tensor(flat.astype(np.float32))
    tm.triangle.indices = tensor(np.arange(3 * f, dtype=np.uint32).reshape(f, 3))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(tm)
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    u, v = texel_centre_uv(rows.ravel(), cols.ravel(), (h, w)).T
    rays = np.zeros((u.size, 6), dtype=np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = u, v, 1.0, -1.0
    ans = scene.cast_rays(tensor(rays))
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
