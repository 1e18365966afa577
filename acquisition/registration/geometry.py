"""Surface geometry on the CPU: visual hull (from silhouettes, refined with SfM points),
Poisson from SfM points, an uploaded scan aligned with FPFH + RANSAC + point-to-plane ICP,
the plane of a planar rig; simplification, per-view coverage and data support.

The visual hull is a signed-distance-like field on a voxel grid: per view, the silhouette's
signed pixel distance (negative inside the mask) times depth / focal length; the hull field
is the maximum over views, or the second largest (``outvoted = 1``, the default) so that
one view whose thresholded mask misses a dark part of the object cannot carve it away. Its
zero crossings along grid edges (sub-voxel, linear) with the field's gradient as normals
are meshed with Open3D's Poisson reconstruction. Where the SfM points lie inside the hull
(concavities) the mesh is pulled onto them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict

import cv2
import numba
import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from acquisition.camera import PIXEL_CENTRE, Camera, index_from_pixel
from acquisition.manifest import ResolvedCapture
from acquisition.o3dtensor import tensor
from acquisition.registration.errors import RegistrationError
from acquisition.registration.images import ViewImage
from acquisition.registration.model import SparseModel
from acquisition.registration.timing import Timer

F64 = NDArray[np.float64]


# ============================================================================ kernels


@numba.njit(cache=True, nogil=True, inline="always")
def _pixel(xc: float, yc: float, zc: float, k: F64, d: F64) -> tuple[float, float, bool]:
    """Camera-frame point → COLMAP pixel coordinates, OpenCV model (see :func:`_project`)."""
    if zc <= 1e-9:
        return 0.0, 0.0, False
    iz = 1.0 / zc
    a = xc * iz
    b = yc * iz
    if d[8] == 0.0:
        return k[0] * a + k[2], k[1] * b + k[3], True
    r2 = a * a + b * b
    radial = (1.0 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]))) / (
        1.0 + r2 * (d[5] + r2 * (d[6] + r2 * d[7])))
    ad = a * radial + 2.0 * d[2] * a * b + d[3] * (r2 + 2.0 * a * a)
    bd = b * radial + d[2] * (r2 + 2.0 * b * b) + 2.0 * d[3] * a * b
    return k[0] * ad + k[2], k[1] * bd + k[3], True


@numba.njit(cache=True, nogil=True, inline="always")
def _project(x: float, y: float, z: float, r: F64, t: F64, k: F64, d: F64
             ) -> tuple[float, float, bool]:
    """World point → pixel (COLMAP convention), OpenCV model (k1, k2, p1, p2, k3..k6;
    ``d[8]`` = 0 marks a camera without distortion): the numba twin of
    :meth:`acquisition.camera.Camera.project`, ``k, d`` from its ``kernel_intrinsics``."""
    return _pixel(r[0, 0] * x + r[0, 1] * y + r[0, 2] * z + t[0],
                  r[1, 0] * x + r[1, 1] * y + r[1, 2] * z + t[1],
                  r[2, 0] * x + r[2, 1] * y + r[2, 2] * z + t[2], k, d)



@dataclass
class Mesh:
    vertices: F64  # (V,3) rig frame, metres
    triangles: NDArray[np.int32]  # (F,3)
    vertex_normals: F64  # (V,3) unit, outward
    triangle_uvs: F64 | None = None  # (F,3,2), v up

    @property
    def triangle_areas(self) -> F64:
        v = self.vertices[self.triangles]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    @property
    def size(self) -> float:
        """Object size: the largest side of the axis-aligned bounding box (m)."""
        return float(np.max(self.vertices.max(axis=0) - self.vertices.min(axis=0)))

    def to_legacy(self) -> o3d.geometry.TriangleMesh:
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                      o3d.utility.Vector3iVector(self.triangles.astype(np.int32)))
        m.vertex_normals = o3d.utility.Vector3dVector(self.vertex_normals)
        return m

    @classmethod
    def from_legacy(cls, m: o3d.geometry.TriangleMesh) -> Mesh:
        m.compute_vertex_normals()
        return cls(np.asarray(m.vertices, dtype=np.float64).copy(),
                   np.asarray(m.triangles, dtype=np.int32).copy(),
                   np.asarray(m.vertex_normals, dtype=np.float64).copy())

    def scene(self) -> o3d.t.geometry.RaycastingScene:
        t = o3d.t.geometry.TriangleMesh()
        t.vertex.positions = tensor(self.vertices.astype(np.float32))
        t.triangle.indices = tensor(self.triangles.astype(np.uint32))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(t)
        return scene


def cameras_for(capture: ResolvedCapture, model: SparseModel) -> dict[str, Camera]:
    out = {}
    for v, pose in model.cam_from_world.items():
        s = capture.sensor_of(v)
        out[v] = Camera.from_sensor(s.model, s.params, s.width, s.height, pose, name=s.id)
    return out


# ============================================================================ visual hull


def _signed_pixel_distance(mask: NDArray[np.bool_]) -> NDArray[np.float32]:
    # scipy's exact EDT, not OpenCV's (3–4× faster, but it made two runs of one capture in
    # two processes give different meshes: tests/integration/test_determinism.py)
    outside = ndimage.distance_transform_edt(~mask)
    # inside distances within the mask's bounding box and a one-pixel background frame
    # (clipped at the image border): the nearest background pixel of an inside pixel is
    # never farther than that frame, so the values are exactly those of the whole image
    inside = np.zeros(mask.shape)
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size:
        cols = np.flatnonzero(mask.any(axis=0))
        r0, r1 = max(rows[0] - 1, 0), min(rows[-1] + 2, mask.shape[0])
        c0, c1 = max(cols[0] - 1, 0), min(cols[-1] + 2, mask.shape[1])
        inside[r0:r1, c0:c1] = ndimage.distance_transform_edt(mask[r0:r1, c0:c1])
    return np.where(mask, -(inside - 0.5), outside - 0.5).astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _hull_votes(points: F64, rot: F64, trans: F64, kmat: F64, dist: F64,
                sdfs: NDArray[np.float32], sizes: NDArray[np.int64], outvoted: int
                ) -> tuple[F64, NDArray[np.int64]]:
    """Per point the ``outvoted`` + 1 largest silhouette distances over the views (metres,
    −inf where fewer views frame it; sorted, largest first) and how many views frame it.
    A view's distance: its signed pixel distance at the point's projection (bilinear, edge
    values beyond the outermost pixel centres: ``map_coordinates(order=1, mode="nearest")``)
    times depth / fx. One pass over points per view, no temporaries."""
    n = points.shape[0]
    top = np.full((outvoted + 1, n), -np.inf)
    count = np.zeros(n, dtype=np.int64)
    for c in range(rot.shape[0]):
        h, w, sh, sw = sizes[c, 0], sizes[c, 1], sizes[c, 2], sizes[c, 3]
        r, t, k, d = rot[c], trans[c], kmat[c], dist[c]
        for i in range(n):
            x, y, z = points[i, 0], points[i, 1], points[i, 2]
            zc = r[2, 0] * x + r[2, 1] * y + r[2, 2] * z + t[2]
            if not zc > 1e-6:
                continue
            u, v, good = _pixel(r[0, 0] * x + r[0, 1] * y + r[0, 2] * z + t[0],
                                r[1, 0] * x + r[1, 1] * y + r[1, 2] * z + t[1], zc, k, d)
            if not (good and u >= 0.0 and u < w and v >= 0.0 and v < h):
                continue
            fx = min(max(u - PIXEL_CENTRE, 0.0), sw - 1.0)
            fy = min(max(v - PIXEL_CENTRE, 0.0), sh - 1.0)
            ix = min(int(fx), sw - 2)
            iy = min(int(fy), sh - 2)
            ax = fx - ix
            ay = fy - iy
            top_ = sdfs[c, iy, ix] * (1.0 - ax) + sdfs[c, iy, ix + 1] * ax
            bot = sdfs[c, iy + 1, ix] * (1.0 - ax) + sdfs[c, iy + 1, ix + 1] * ax
            val = (top_ * (1.0 - ay) + bot * ay) * zc / k[0]
            count[i] += 1
            for j in range(outvoted + 1):  # insert into the sorted list
                if val > top[j, i]:
                    val, top[j, i] = top[j, i], val
    return top, count


def _hull_field(points: F64, cams: Sequence[Camera], sdfs: Sequence[NDArray[np.float32]],
                outvoted: int = 1) -> F64:
    """Signed distance-like hull field (negative inside): per point the (``outvoted`` + 1)-th
    largest of the views' silhouette distances, so that up to ``outvoted`` views whose mask
    misses part of the object (a dark or shadowed region under the threshold) cannot carve
    it away on their own. ``outvoted = 0`` is the classic intersection of all views."""
    hmax = max(s.shape[0] for s in sdfs)
    wmax = max(s.shape[1] for s in sdfs)
    stack = np.zeros((len(sdfs), hmax, wmax), dtype=np.float32)
    sizes = np.zeros((len(sdfs), 4), dtype=np.int64)  # frame and distance map (h, w)
    for i, (cam, sd) in enumerate(zip(cams, sdfs, strict=True)):
        stack[i, :sd.shape[0], :sd.shape[1]] = sd
        sizes[i] = (cam.height, cam.width, *sd.shape)
    kernel = [c.kernel_intrinsics() for c in cams]
    top, count = _hull_votes(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(np.stack([c.cam_from_world[:, :3] for c in cams]), np.float64),
        np.ascontiguousarray(np.stack([c.cam_from_world[:, 3] for c in cams]), np.float64),
        np.array([k for k, _ in kernel]), np.array([d for _, d in kernel]), stack, sizes,
        outvoted)
    # a point in few views' frames keeps the strict test (else the box's corners leak in)
    field = np.where(count > 2 * outvoted + 1, top[-1], top[0])
    field[count == 0] = np.inf
    return field


def object_box(model: SparseModel, cams: dict[str, Camera]) -> tuple[F64, F64]:
    """A box around the object: the SfM points' 1–99 % extent, grown by 25 % per side."""
    pts = model.points
    if pts.shape[0] >= 30:
        lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
    else:
        a = np.zeros((3, 3))
        b = np.zeros(3)
        for c in cams.values():
            d = c.cam_from_world[2, :3]
            p = np.eye(3) - np.outer(d, d)
            a += p
            b += p @ c.centre
        centre = np.linalg.solve(a, b)
        r = np.mean([np.linalg.norm(c.centre - centre) * 0.5 * c.width / c.K[0, 0]
                     for c in cams.values()])
        lo, hi = centre - r, centre + r
    ext = float(np.max(hi - lo))
    return lo - 0.25 * ext, hi + 0.25 * ext


def visual_hull(cams: dict[str, Camera], images: dict[str, ViewImage], box: tuple[F64, F64],
                resolution: int, outvoted: int = 1) -> tuple[F64, F64, float, dict[str, Any]]:
    """Hull surface samples (N,3), normals (N,3), the voxel size, and stats."""
    views = [v for v in cams if v in images]
    cam_list = [cams[v] for v in views]
    sdfs = [_signed_pixel_distance(images[v].mask) for v in views]
    lo, hi = box
    ext = float(np.max(hi - lo))
    h = ext / resolution
    dims = np.maximum(2, np.ceil((hi - lo) / h).astype(int) + 1)
    # coarse pass (4× coarser), then exact values in a band around the surface
    hc = 4 * h
    dims_c = np.maximum(2, np.ceil((hi - lo) / hc).astype(int) + 1)
    gc = np.stack(np.meshgrid(*[lo[k] + hc * np.arange(dims_c[k]) for k in range(3)],
                              indexing="ij"), axis=-1).reshape(-1, 3)
    coarse = _hull_field(gc, cam_list, sdfs, outvoted).reshape(tuple(dims_c))
    coarse = np.clip(coarse, -10 * hc, 10 * hc)
    fine_idx = np.stack(np.meshgrid(*[np.arange(dims[k]) * (h / hc) for k in range(3)],
                                    indexing="ij"), axis=0)
    field = ndimage.map_coordinates(coarse, fine_idx.reshape(3, -1), order=1, mode="nearest")
    band = np.abs(field) < 2.0 * hc
    pts = lo + h * np.stack(np.unravel_index(np.flatnonzero(band), tuple(dims)), axis=1)
    field[band] = np.clip(_hull_field(pts, cam_list, sdfs, outvoted), -10 * hc, 10 * hc)
    field = field.reshape(tuple(dims))
    # an outside layer on the box faces closes the surface where the hull is unbounded
    field = np.pad(field, 1, mode="constant", constant_values=hc)
    lo_p = lo - h
    grad = np.stack(np.gradient(field, h), axis=0)
    out_p, out_n = [], []
    for axis in range(3):
        a = np.moveaxis(field, axis, 0)
        s0, s1 = a[:-1], a[1:]
        cross = (s0 <= 0) != (s1 <= 0)
        idx = np.stack(np.nonzero(cross), axis=1).astype(np.float64)
        t = s0[cross] / (s0[cross] - s1[cross])
        idx[:, 0] += t
        ijk = np.empty_like(idx)
        order = [axis] + [k for k in range(3) if k != axis]
        for src, dst in enumerate(order):
            ijk[:, dst] = idx[:, src]
        out_p.append(lo_p + h * ijk)
        g = np.stack([ndimage.map_coordinates(grad[k], ijk.T, order=1) for k in range(3)], 1)
        out_n.append(g)
    p = np.concatenate(out_p)
    n = np.concatenate(out_n)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12
    stats = {"voxel_m": h, "grid": [int(x) for x in dims], "band_voxels": int(band.sum()),
             "surface_samples": int(ok.sum()), "views": len(views)}
    return p[ok], n[ok] / norm[ok, None], h, stats


def rim_samples(cams: dict[str, Camera], images: dict[str, ViewImage], model: SparseModel,
                resolution: int, rim_px: float = 1.0) -> F64:
    """Visual-hull surface samples that lie on a silhouette rim of some view (data, not
    interpolation): they project within ``rim_px`` of a mask contour. Rims touch every
    view's silhouette, so this is the strict hull (no view outvoted: an outvoted hull's rims
    can lie off the object where one mask runs wide)."""
    box = object_box(model, cams)
    p, n, _, _ = visual_hull(cams, images, box, resolution, outvoted=0)
    lo, hi = box
    inner = np.all((p > lo) & (p < hi), axis=1)
    p, n = p[inner], n[inner]
    keep = np.zeros(p.shape[0], dtype=bool)
    for view, cam in cams.items():
        if view not in images:
            continue
        sd = np.abs(_signed_pixel_distance(images[view].mask))
        uv, z = cam.project(p)
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (
            uv[:, 1] < cam.height) & (np.sum(n * (cam.centre - p), axis=1) >= 0)
        if ok.any():
            px = ndimage.map_coordinates(sd, index_from_pixel(uv[ok]).T[::-1], order=1)
            keep[np.flatnonzero(ok)[px <= rim_px]] = True
    return p[keep]


class _Try(TypedDict):
    """One ICP start of :func:`align_scan` (reported with a failed alignment)."""

    start: str
    fitness: float
    rmse_m: float


def poisson(points: F64, normals: F64, depth: int, threads: int,
            density_quantile: float = 0.0, max_distance: float | None = None) -> Mesh:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=depth, n_threads=threads)
    density = np.asarray(dens, dtype=np.float64)
    drop = np.zeros(density.shape[0], dtype=np.bool_)
    if density_quantile > 0:
        drop = drop | (density < np.quantile(density, density_quantile))
    if max_distance is not None:
        d, _ = cKDTree(points).query(np.asarray(mesh.vertices))
        drop = drop | (d > max_distance)
    if drop.any():
        mesh.remove_vertices_by_mask(drop.tolist())
    mesh = largest_component(mesh)
    if len(mesh.triangles) == 0:
        raise RegistrationError("surface reconstruction produced an empty mesh",
                                reason="geometry_failed", stage="meshing")
    return Mesh.from_legacy(mesh)


def largest_component(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    if len(mesh.triangles) == 0:
        return mesh
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        clusters, counts, _ = mesh.cluster_connected_triangles()
    cluster_of = np.asarray(clusters)
    sizes = np.asarray(counts)
    if sizes.size > 1:
        mesh.remove_triangles_by_mask((cluster_of != int(np.argmax(sizes))).tolist())
        mesh.remove_unreferenced_vertices()
    return mesh


def good_points(model: SparseModel, max_error_px: float = 2.0, min_track: int = 3) -> F64:
    keep = (model.point_errors <= max_error_px) & (model.track_lengths >= min_track)
    return model.points[keep]


def refine_with_points(mesh: Mesh, points: F64, radius: float, max_inward: float,
                       max_outward: float) -> tuple[Mesh, int]:
    """Pull vertices along their normals onto nearby SfM points (Gaussian-weighted mean of
    the points' signed offsets; ≥ 3 points within ``radius``). Returns the mesh and how many
    vertices moved."""
    if points.shape[0] < 3:
        return mesh, 0
    tree = cKDTree(points)
    v, n = mesh.vertices, mesh.vertex_normals
    dist, idx = tree.query(v, k=16, distance_upper_bound=radius)
    valid = np.isfinite(dist)
    # only the vertices with ≥ 3 points in reach can move: the weights for those alone
    # (about half of a Poisson mesh's vertices; row by row the same arithmetic)
    some = np.flatnonzero(valid.sum(axis=1) >= 3)
    dist, valid = dist[some], valid[some]
    idx = np.where(valid, idx[some], 0)
    off = np.einsum("vkd,vd->vk", points[idx] - v[some, None, :], n[some])
    lateral2 = np.maximum(dist**2 - off**2, 0.0)
    w = np.where(valid, np.exp(-lateral2 / (0.5 * radius) ** 2), 0.0)
    wsum = w.sum(axis=1)
    move = np.zeros(v.shape[0])
    move[some] = np.where(wsum > 1e-6, (w * off).sum(axis=1) / np.maximum(wsum, 1e-12), 0.0)
    move = np.clip(move, -max_inward, max_outward)
    legacy = mesh.to_legacy()
    legacy.vertices = o3d.utility.Vector3dVector(v + move[:, None] * n)
    return Mesh.from_legacy(legacy), int(np.count_nonzero(move))


def hull_samples(cams: dict[str, Camera], images: dict[str, ViewImage], model: SparseModel,
                 resolution: int, outvoted: int
                 ) -> tuple[tuple[F64, F64], F64, F64, float, dict[str, Any]]:
    """The object's box and its visual hull's samples, normals, voxel size and stats; fails
    with a reason when the silhouettes do not intersect."""
    box = object_box(model, cams)
    p, n, h, stats = visual_hull(cams, images, box, resolution, outvoted)
    if p.shape[0] < 100:
        raise RegistrationError(
            "the object's silhouettes do not intersect: check that the background is dark "
            "(or supply masks) and that the object is inside every view",
            reason="geometry_failed", stage="meshing")
    return box, p, n, h, stats


def box_object_size(box: tuple[F64, F64]) -> float:
    """The object's size from its :func:`object_box` (which grows the extent by 1.5×)."""
    lo, hi = box
    return float(np.max(hi - lo)) / 1.5


def refine_on_sfm(mesh: Mesh, model: SparseModel, size: float, voxel: float
                  ) -> tuple[Mesh, dict[str, Any]]:
    """A hull-based mesh pulled onto the reliable SfM points (inward up to 10 % of the
    object size, outward one hull voxel), and its stats."""
    pts = good_points(model)
    mesh, moved = refine_with_points(mesh, pts, radius=0.03 * size, max_inward=0.1 * size,
                                     max_outward=1.0 * voxel)
    return mesh, {"refined_vertices": moved, "sfm_points_used": int(pts.shape[0])}


def hull_mesh(cams: dict[str, Camera], images: dict[str, ViewImage], model: SparseModel,
              resolution: int, depth: int, threads: int, timer: Timer,
              outvoted: int = 1) -> tuple[Mesh, dict[str, Any]]:
    box, p, n, h, stats = hull_samples(cams, images, model, resolution, outvoted)
    with timer.lib():
        mesh = poisson(p, n, depth, threads)
    mesh, refined = refine_on_sfm(mesh, model, box_object_size(box), h)
    stats.update(refined)
    return mesh, stats


def points_mesh(model: SparseModel, cams: dict[str, Camera], depth: int, threads: int,
                density_quantile: float) -> tuple[Mesh, dict[str, Any]]:
    """Poisson from SfM points; normals by PCA, oriented toward the nearest camera."""
    pts = good_points(model)
    if pts.shape[0] < 100:
        raise RegistrationError(
            f"only {pts.shape[0]} reliable 3D points: too few for a Poisson surface; use the "
            "visual hull (geometry='hull') or upload a scan", reason="geometry_failed",
            stage="meshing")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    nrm = np.asarray(pcd.normals)
    centres = np.array([c.centre for c in cams.values()])
    _, near = cKDTree(centres).query(pts)
    flip = np.sum(nrm * (centres[near] - pts), axis=1) < 0
    nrm[flip] *= -1
    spacing = float(np.median(cKDTree(pts).query(pts, k=2)[0][:, 1]))
    mesh = poisson(pts, nrm, depth, threads, density_quantile, max_distance=4.0 * spacing)
    return mesh, {"points": int(pts.shape[0]), "spacing_m": spacing}


# ============================================================================ uploaded scan


def load_scan(path: Path) -> o3d.geometry.TriangleMesh:
    mesh = o3d.io.read_triangle_mesh(path)
    if len(mesh.triangles) == 0:
        raise RegistrationError(f"the uploaded scan {path.name!r} has no triangles",
                                reason="bad_input", stage="meshing")
    mesh.compute_vertex_normals()
    return mesh


def align_scan(scan: o3d.geometry.TriangleMesh, points: F64, seed: int, threads: int,
               tries: int = 3, hull_points: F64 | None = None,
               min_fitness: float = 0.35, n_rotations: int = 48) -> tuple[F64, dict[str, Any]]:
    """rig_from_scan (4×4) that puts the scan on the SfM points: FPFH + RANSAC, then
    point-to-plane ICP; the best of ``tries`` RANSAC seeds by ICP fitness.

    ``hull_points``: visual-hull surface samples (rig frame) on the silhouette rims; they
    make the FPFH features and the coarse ICP dense where SfM points are sparse, and the
    last ICP step uses the SfM points alone."""
    reg = o3d.pipelines.registration
    verts = np.asarray(scan.vertices)
    size = float(np.linalg.norm(verts.max(axis=0) - verts.min(axis=0)))
    voxel = size / 40.0
    if points.shape[0] < 30:
        raise RegistrationError(
            f"only {points.shape[0]} reliable 3D points: too few to align the uploaded scan; "
            "declare its frame as 'rig' if it already is in the rig frame",
            reason="alignment_failed", stage="alignment")
    tgt = o3d.geometry.PointCloud(scan.vertices)
    tgt.normals = scan.vertex_normals
    sfm = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    sfm, _ = sfm.remove_statistical_outlier(nb_neighbors=16, std_ratio=2.5)
    both = points if hull_points is None else np.concatenate([np.asarray(sfm.points),
                                                              hull_points])
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(both))

    def features(pcd: o3d.geometry.PointCloud, v: float) -> tuple[Any, Any]:
        down = pcd.voxel_down_sample(v)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * v, max_nn=30))
        f = reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(
            radius=6 * v, max_nn=100), range(len(down.points)))
        return down, f

    src_d, src_f = features(src, voxel)
    tgt_d, tgt_f = features(tgt, voxel)
    point_to_plane = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=voxel))
    # candidates: FPFH + RANSAC with several seeds, and rotations sampled over SO(3) about
    # the centroids (a fallback where sparse features are ambiguous)
    starts: list[tuple[str, F64]] = []
    for k in range(tries):
        o3d.utility.random.seed(seed + k)
        ransac = reg.registration_ransac_based_on_feature_matching(
            src_d, tgt_d, src_f, tgt_f, True, 2.0 * voxel,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
             reg.CorrespondenceCheckerBasedOnDistance(2.0 * voxel)],
            reg.RANSACConvergenceCriteria(100000, 0.999))
        starts.append((f"ransac{k}", np.asarray(ransac.transformation).copy()))
    c_src = np.asarray(src_d.points).mean(axis=0)
    c_tgt = np.asarray(tgt_d.points).mean(axis=0)
    for k, rot in enumerate(Rotation.random(n_rotations, random_state=seed).as_matrix()):
        m = np.eye(4)
        m[:3, :3] = rot
        m[:3, 3] = c_tgt - rot @ c_src
        starts.append((f"rotation{k}", m))
    best: tuple[float, str, F64] | None = None
    records: list[_Try] = []
    for name, t in starts:
        for dist in (0.15 * size, 2.0 * voxel, 0.75 * voxel):
            icp = reg.registration_icp(src_d, tgt, dist, t, point_to_plane,
                                       reg.ICPConvergenceCriteria(max_iteration=40))
            t = np.asarray(icp.transformation)
        records.append({"start": name, "fitness": float(icp.fitness),
                        "rmse_m": float(icp.inlier_rmse)})
        if best is None or icp.fitness > best[0]:
            best = (float(icp.fitness), name, t.copy())
    assert best is not None
    t = best[2]
    fine = sfm if len(sfm.points) >= 100 else src
    for dist in (0.75 * voxel, 0.3 * voxel):
        icp = reg.registration_icp(fine, tgt, dist, t, reg.TransformationEstimationPointToPlane(
            reg.TukeyLoss(k=0.3 * voxel)), reg.ICPConvergenceCriteria(max_iteration=60))
        t = np.asarray(icp.transformation)
    best = (best[0], best[1], t)
    scan_from_rig = best[2]
    if best[0] < min_fitness:
        raise RegistrationError(
            f"could not align the uploaded scan to the SfM points (best overlap "
            f"{best[0]:.0%}); check that the scan is of this object and in metres, or declare "
            "its frame 'rig'", reason="alignment_failed", stage="alignment",
            details={"tries": records})
    return np.asarray(np.linalg.inv(scan_from_rig), dtype=np.float64), {
        "voxel_m": voxel, "start": best[1], "fitness": best[0],
        "fine_fitness": float(icp.fitness), "fine_inlier_rmse_m": float(icp.inlier_rmse),
        "candidates": sorted(records, key=lambda r: -r["fitness"])[:5]}


def transform_mesh(mesh: o3d.geometry.TriangleMesh, m: F64) -> o3d.geometry.TriangleMesh:
    out = o3d.geometry.TriangleMesh(mesh)
    out.transform(m)
    out.compute_vertex_normals()
    return out


# ============================================================================ plane


def plane_mesh(model: SparseModel, cams: dict[str, Camera], images: dict[str, ViewImage],
               seed: int) -> tuple[Mesh, dict[str, Any]]:
    """RANSAC plane through the SfM points and the sample's rectangle on it (from the
    silhouettes); two triangles with the plane's own UV (u along the long side)."""
    pts = good_points(model)
    if pts.shape[0] < 20:
        raise RegistrationError(f"only {pts.shape[0]} reliable 3D points: too few for the "
                                "sample's plane", reason="geometry_failed", stage="meshing")
    ext = float(np.max(np.percentile(pts, 99, axis=0) - np.percentile(pts, 1, axis=0)))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.utility.random.seed(seed)
    plane, inliers = pcd.segment_plane(0.005 * ext, 3, 2000)
    n = np.asarray(plane[:3], dtype=np.float64)
    n /= np.linalg.norm(n)
    centres = np.array([c.centre for c in cams.values()])
    inl = pts[np.asarray(inliers)]
    origin = inl.mean(axis=0)
    if np.dot(centres.mean(axis=0) - origin, n) < 0:
        n = -n
    origin = origin - np.dot(origin - inl.mean(axis=0), n) * n
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    # silhouettes on the plane: a cell is sample if every view that sees it has it in the mask
    g = 256
    half = 1.0 * ext
    s = np.linspace(-half, half, g)
    uu, vv = np.meshgrid(s, s, indexing="ij")
    grid = origin + uu.reshape(-1, 1) * a + vv.reshape(-1, 1) * b
    inside = np.ones(grid.shape[0], dtype=bool)
    seen = np.zeros(grid.shape[0], dtype=bool)
    for v, cam in cams.items():
        if v not in images:
            continue
        uv, z = cam.project(grid)
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (
            uv[:, 1] < cam.height)
        m = np.zeros(grid.shape[0], dtype=bool)
        col = np.clip(uv[ok, 0].astype(int), 0, cam.width - 1)
        row = np.clip(uv[ok, 1].astype(int), 0, cam.height - 1)
        m[ok] = images[v].mask[row, col]
        inside &= m | ~ok
        seen |= ok
    cells = np.stack([uu.ravel(), vv.ravel()], axis=1)[inside & seen]
    if cells.shape[0] < 16:
        raise RegistrationError("the sample's outline was not found on the plane: check the "
                                "masks (dark background) of the registration images",
                                reason="geometry_failed", stage="meshing")
    (cx, cy), (w, h), ang = cv2.minAreaRect(cells.astype(np.float32))
    th = np.deg2rad(ang)
    e1 = np.array([np.cos(th), np.sin(th)])
    e2 = np.array([-np.sin(th), np.cos(th)])
    if h > w:
        w, h, e1, e2 = h, w, e2, -e1
    c2 = np.array([cx, cy])
    corners2 = np.array([c2 - e1 * w / 2 - e2 * h / 2, c2 + e1 * w / 2 - e2 * h / 2,
                         c2 + e1 * w / 2 + e2 * h / 2, c2 - e1 * w / 2 + e2 * h / 2])
    corners = origin + corners2[:, :1] * a + corners2[:, 1:] * b
    # right-handed: (u, v, n) — flip v if needed
    du, dv = corners[1] - corners[0], corners[3] - corners[0]
    if np.dot(np.cross(du, dv), n) < 0:
        corners = corners[[3, 2, 1, 0]]
    tris = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    uv4 = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    mesh = Mesh(corners, tris, np.tile(n, (4, 1)), uv4[tris])
    return mesh, {"plane": [*n.tolist(), float(-np.dot(n, origin))], "inliers": len(inliers),
                  "rectangle_m": [float(w), float(h)]}


# ============================================================================ finishing


def simplify(mesh: Mesh, target: int) -> Mesh:
    if mesh.triangles.shape[0] <= target:
        return mesh
    legacy = mesh.to_legacy()
    out = legacy.simplify_quadric_decimation(target_number_of_triangles=target)
    out.remove_degenerate_triangles()
    out.remove_duplicated_triangles()
    out.remove_duplicated_vertices()
    out.remove_non_manifold_edges()
    out.remove_unreferenced_vertices()
    return Mesh.from_legacy(largest_component(out))


def view_coverage(mesh: Mesh, cams: dict[str, Camera]) -> dict[str, float]:
    """Per view: the fraction of the mesh's area it sees (front-facing, unoccluded, in frame)."""
    scene = mesh.scene()
    v = mesh.vertices[mesh.triangles]
    cen = v.mean(axis=1)
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    area = 0.5 * np.linalg.norm(fn, axis=1)
    total = float(area.sum())
    out = {}
    for view, cam in cams.items():
        c = cam.centre
        d = cen - c
        front = np.sum(fn * d, axis=1) < 0
        uv, z = cam.project(cen)
        inframe = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (
            uv[:, 1] < cam.height)
        rays = np.concatenate([np.broadcast_to(c, d.shape), d], axis=1).astype(np.float32)
        ans = scene.cast_rays(tensor(rays))
        hit = ans["primitive_ids"].numpy().astype(np.int64) == np.arange(len(cen))
        seen = front & inframe & hit
        out[view] = float(area[seen].sum() / total) if total > 0 else 0.0
    return out


def visible_triangles(mesh: Mesh, cams: dict[str, Camera]) -> NDArray[np.bool_]:
    scene = mesh.scene()
    v = mesh.vertices[mesh.triangles]
    cen = v.mean(axis=1)
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    any_seen = np.zeros(len(cen), dtype=bool)
    for cam in cams.values():
        d = cen - cam.centre
        rays = np.concatenate([np.broadcast_to(cam.centre, d.shape), d], 1).astype(np.float32)
        hit = scene.cast_rays(tensor(rays))["primitive_ids"].numpy().astype(
            np.int64) == np.arange(len(cen))
        any_seen |= hit & (np.sum(fn * d, axis=1) < 0)
    return any_seen


def supported_fraction(mesh: Mesh, cams: dict[str, Camera], images: dict[str, ViewImage],
                       points: F64, radius: float, rim_px: float = 1.5,
                       use_rims: bool = True, stereo: F64 | None = None,
                       stereo_radius: float = 0.0) -> dict[str, float]:
    """Area fractions of the mesh supported by data: near an SfM point (within ``radius``),
    on a silhouette rim (projects within ``rim_px`` of a mask contour in a view that sees
    it), near a multi-view stereo point (within ``stereo_radius``) — and the union."""
    near, rim = support_masks(mesh, cams, images, points, radius, rim_px, use_rims)
    mvs = np.zeros_like(near)
    if stereo is not None and stereo.shape[0]:
        d, _ = cKDTree(stereo).query(mesh.vertices[mesh.triangles].mean(axis=1))
        mvs = d <= stereo_radius
    area = mesh.triangle_areas
    total = float(area.sum())
    if total <= 0:
        return {"points": 0.0, "silhouettes": 0.0, "stereo": 0.0, "total": 0.0}
    return {"points": float(area[near].sum() / total),
            "silhouettes": float(area[rim].sum() / total),
            "stereo": float(area[mvs].sum() / total),
            "total": float(area[near | rim | mvs].sum() / total)}


def support_masks(mesh: Mesh, cams: dict[str, Camera], images: dict[str, ViewImage],
                  points: F64, radius: float, rim_px: float = 1.5,
                  use_rims: bool = True) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Per triangle: near an SfM point; on a silhouette rim (see :func:`supported_fraction`)."""
    cen = mesh.vertices[mesh.triangles].mean(axis=1)
    near = np.zeros(len(cen), dtype=bool)
    if points.shape[0]:
        d, _ = cKDTree(points).query(cen)
        near = d <= radius
    rim = np.zeros(len(cen), dtype=bool)
    if use_rims:
        seen = visible_triangles(mesh, cams)
        for view, cam in cams.items():
            if view not in images:
                continue
            sd = np.abs(_signed_pixel_distance(images[view].mask))
            uv, z = cam.project(cen)
            ok = seen & (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (
                uv[:, 1] < cam.height)
            if ok.any():
                px = ndimage.map_coordinates(sd, index_from_pixel(uv[ok]).T[::-1], order=1)
                rim[np.flatnonzero(ok)[px <= rim_px]] = True
    return near, rim
