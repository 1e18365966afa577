"""The default UV atlas (``chart_atlas``) is a pure function of the mesh: the same mesh gives
the same UVs bit for bit (Open3D's UVAtlas does not: it seeds from std::random_device), and
it is a valid atlas: charts in the unit square, not overlapping, covering the surface."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from acquisition.registration.atlas import CHART_MERGE_ANGLE_DEG, chart_atlas, texel_map
from acquisition.registration.geometry import Mesh


def blob() -> Mesh:
    """A bumpy sphere (a hull-like closed surface)."""
    m = o3d.geometry.TriangleMesh.create_sphere(radius=0.1, resolution=30)
    v = np.asarray(m.vertices)
    r = 1.0 + 0.15 * np.sin(5 * v[:, 0] / 0.1) * np.cos(3 * v[:, 2] / 0.1)
    m.vertices = o3d.utility.Vector3dVector(v * r[:, None])
    return Mesh.from_legacy(m)


def test_the_same_mesh_gives_the_same_atlas() -> None:
    mesh = blob()
    a, info_a = chart_atlas(mesh, 128, 2.0)
    b, info_b = chart_atlas(Mesh(mesh.vertices.copy(), mesh.triangles.copy(),
                                 mesh.vertex_normals.copy()), 128, 2.0)
    assert a.triangle_uvs is not None and b.triangle_uvs is not None
    assert a.triangle_uvs.tobytes() == b.triangle_uvs.tobytes()
    assert info_a == info_b
    ta, tb = texel_map(a, 128), texel_map(b, 128)
    assert len(ta) == len(tb) and ta.position.tobytes() == tb.position.tobytes()


@pytest.mark.parametrize("side", [64, 200])
def test_charts_fit_the_square_do_not_overlap_and_cover_the_surface(side: int) -> None:
    mesh = blob()
    out, info = chart_atlas(mesh, side, 2.0)
    uv = out.triangle_uvs
    assert uv is not None and uv.shape == (mesh.triangles.shape[0], 3, 2)
    assert uv.min() >= 0.0 and uv.max() <= 1.0
    assert info["method"] == "charts" and 1 <= info["charts"] < mesh.triangles.shape[0] // 8
    assert info["max_stretch"] <= 1.0 / np.cos(np.radians(CHART_MERGE_ANGLE_DEG)) + 1e-9
    # no triangle is flipped or degenerate in UV (orthographic projection within the cone)
    d1, d2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    assert np.all(np.abs(d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]) > 0)
    # the charts' texels cover the surface once: overlapping charts would lose area
    texels = texel_map(out, side)
    assert abs(texels.area.sum() / mesh.triangle_areas.sum() - 1.0) < 0.1
    assert 0.25 < len(texels) / side**2 < 1.0
