"""A :class:`~acquisition.texels.TexelMap` built from a synthetic capture's ground truth.

Lets the extraction be tested independently of registration: the renderer's analytic UV
charts (v up: row = floor((1 − v)·S), column = floor(u·S)) are rasterised at ``size`` and
every texel whose centre lies inside a triangle becomes a texel, with the exact surface
point, interpolated vertex normal and ∂p/∂u tangent that the renderer shades with
(:meth:`GroundTruth.surface`). ``size`` defaults to the ground truth's texture size, in
which case texel ``k`` of the map is ground-truth texel ``ij[k, 0]·S + ij[k, 1]``.
"""

from __future__ import annotations

import numpy as np

from acquisition.synthetic import GroundTruth, _rasterise_uv
from acquisition.texels import TexelMap, texel_centre_uv


def texel_map_from_ground_truth(gt: GroundTruth, size: int | None = None) -> TexelMap:
    """TexelMap of the ground-truth UV charts rasterised at ``size`` × ``size``."""
    s = int(size or gt.texture_size)
    tri_id, bary = _rasterise_uv(gt.triangle_uvs, s)
    rows, cols = np.nonzero(tri_id >= 0)
    prim = tri_id[rows, cols]
    b = bary[rows, cols]
    surf = gt.surface(prim, b[:, 1:3])
    tri = gt.triangles[prim]
    p = gt.vertices
    area3 = 0.5 * np.linalg.norm(np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]),
                                 axis=1)
    uvt = gt.triangle_uvs[prim]
    e1, e2 = uvt[:, 1] - uvt[:, 0], uvt[:, 2] - uvt[:, 0]
    area_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    area = area3 / area_uv / (s * s)
    uv = texel_centre_uv(rows, cols, (s, s))
    f32 = np.float32
    return TexelMap(
        position=surf["point"].astype(f32), normal=surf["normal"].astype(f32),
        tangent=surf["tangent"].astype(f32), bitangent=surf["bitangent"].astype(f32),
        uv=uv.astype(f32), ij=np.stack([rows, cols], axis=1).astype(np.int32),
        area=area.astype(f32), resolution=(s, s),
        attrs={"source": "synthetic ground truth", "ground_truth_texture_size": gt.texture_size},
    )
