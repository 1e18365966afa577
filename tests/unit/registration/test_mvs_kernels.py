"""The compiled registration kernels against independent references: the visual-hull field
against the numpy/scipy projection and lookup it replaced, fusion's and carving's depth-map
lookups against the numpy versions they replaced, the coarse step from the baselines, and
the plane sweep (branch and bound, hill-climbed fine steps) on a textured plane rendered
here by exact ray casting."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from acquisition.camera import index_from_pixel, pixel_centres
from acquisition.registration import geometry as geo
from acquisition.registration import mvs
from acquisition.registration.images import ViewImage


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world (3×4) of a camera at ``centre`` looking at ``target`` (y down)."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    return np.concatenate([r, (-r @ centre)[:, None]], axis=1)


def _reference_field(points: np.ndarray, cams: list[geo.Camera], sdfs: list[np.ndarray],
                     outvoted: int) -> np.ndarray:
    """The hull field as numpy/scipy computed it before the kernel (Camera.project,
    map_coordinates with edge values, a sorted insert per view)."""
    top = np.full((outvoted + 1, len(points)), -np.inf)
    count = np.zeros(len(points), dtype=np.int64)
    for cam, sd in zip(cams, sdfs, strict=True):
        uv, z = cam.project(points)
        inside = (z > 1e-6) & cam.in_image(uv)
        d = np.full(len(points), -np.inf)
        px = ndimage.map_coordinates(sd.astype(np.float64), index_from_pixel(uv[inside]).T[::-1],
                                     order=1, mode="nearest")
        d[inside] = px * z[inside] / cam.K[0, 0]
        for k in range(outvoted + 1):
            hi = np.maximum(top[k], d)
            d = np.minimum(top[k], d)
            top[k] = hi
        count += inside
    field = np.where(count > 2 * outvoted + 1, top[-1], top[0])
    field[count == 0] = np.inf
    return field


def test_hull_field_kernel_matches_the_numpy_reference() -> None:
    """Distorted and undistorted cameras, points behind some cameras and off some frames."""
    rng = np.random.default_rng(3)
    k = np.array([[300.0, 0.0, 128.3], [0.0, 310.0, 119.6], [0.0, 0.0, 1.0]])
    dists = [np.zeros(4), np.array([-0.1, 0.02, 0.001, -0.002]), np.zeros(4),
             np.array([0.05, 0.0, 0.0, 0.0, 0.01]), np.zeros(4), np.zeros(4)]
    cams, sdfs = [], []
    yy, xx = np.mgrid[:240, :256]
    for i, d in enumerate(dists):
        a = 2 * np.pi * i / len(dists)
        pose = _look_at(np.array([0.5 * np.sin(a), 0.1 * np.cos(3 * a), 0.5 * np.cos(a)]),
                        np.zeros(3))
        cams.append(geo.Camera(k, d, pose, 256, 240))
        mask = np.hypot(yy - 120 + rng.normal(0, 5), xx - 128) < 60 + rng.uniform(-10, 10)
        sdfs.append(geo._signed_pixel_distance(mask))
    pts = rng.uniform(-0.3, 0.3, (30000, 3))
    pts[:200] *= 4.0  # beyond some cameras
    for outvoted in (0, 1, 2):
        want = _reference_field(pts, cams, sdfs, outvoted)
        got = geo._hull_field(pts, cams, sdfs, outvoted)
        assert np.array_equal(np.isposinf(got), np.isposinf(want))
        assert np.array_equal(np.isneginf(got), np.isneginf(want))
        fin = np.isfinite(want)
        assert fin.mean() > 0.5
        np.testing.assert_allclose(got[fin], want[fin], rtol=0, atol=1e-7)  # metres


def _texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A band-limited pattern on the plane (wavelengths 6–15 mm: 3–8 px here)."""
    rng = np.random.default_rng(7)
    out = np.full(x.shape, 0.5)
    for _ in range(10):
        th = rng.uniform(0, np.pi)
        lam = rng.uniform(0.006, 0.015)
        out += 0.06 * np.sin(2 * np.pi * (np.cos(th) * x + np.sin(th) * y) / lam
                             + rng.uniform(0, 2 * np.pi))
    return out


def test_plane_sweep_finds_a_tilted_textured_plane() -> None:
    """Five cameras 0.5 m from a plane tilted 30° about the y axis, images rendered by
    intersecting each pixel's ray with the plane; the hull is a 20 mm slab around it (its
    normal is the plane's, so the slanted hypothesis is exact). Every kept depth is checked
    against the plane."""
    n = np.array([np.sin(np.radians(30)), 0.0, -np.cos(np.radians(30))])  # toward −z
    u_axis = np.array([np.cos(np.radians(30)), 0.0, np.sin(np.radians(30))])
    v_axis = np.array([0.0, 1.0, 0.0])
    k = np.array([[300.0, 0.0, 80.0], [0.0, 300.0, 80.0], [0.0, 0.0, 1.0]])
    cams, images = {}, {}
    for i, (ax, ay) in enumerate([(0, 0), (14, 0), (-14, 0), (0, 14), (0, -14)]):
        c = 0.5 * np.array([np.sin(np.radians(ax)), np.sin(np.radians(ay)), -1.0])
        c *= 0.5 / np.linalg.norm(c)
        cam = geo.Camera(k, np.zeros(4), _look_at(c, np.zeros(3)), 160, 160)
        rows, cols = np.mgrid[:160, :160]
        xy = cam.cam_from_img(pixel_centres(rows.ravel(), cols.ravel()))
        d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ cam.cam_from_world[:, :3]
        t = -(cam.centre @ n) / (d @ n)  # the plane passes through the origin
        p = cam.centre + t[:, None] * d
        lum = _texture(p @ u_axis, p @ v_axis).reshape(160, 160).astype(np.float32)
        view = f"v{i}"
        cams[view] = cam
        images[view] = ViewImage(view, f"{view}.exr",
                                 np.clip(np.round(255 * lum), 0, 255).astype(np.uint8),
                                 np.ones((160, 160), dtype=bool), lum)
    # the hull: a slab ±10 mm about the plane, 0.2 m across (the sweep reaches 24 mm in)
    corners = np.array([[a, b] for a in (-0.1, 0.1) for b in (-0.1, 0.1)])
    base = corners[:, :1] * u_axis + corners[:, 1:] * v_axis
    verts = np.concatenate([base - 0.01 * n, base + 0.01 * n])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], dtype=np.int32)
    v = verts[tris]
    inward = np.sum(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]) * v.mean(axis=1), 1) < 0
    tris[inward] = tris[inward][:, ::-1]  # outward normals, as a hull has
    hull = geo.Mesh(verts, tris, np.zeros_like(verts))
    maps, stats = mvs.depth_maps(hull, cams, images, 0.2, mvs.MvsOptions(stride=4))
    assert stats["views"] == 5
    for m in maps:
        cam = cams[m.view]
        ray = np.linalg.norm(m.points - cam.centre, axis=1)
        cos = np.abs((m.points - cam.centre) @ n) / ray
        # the depth error along the ray to the plane, in camera z, in pixel footprints
        err = np.abs(m.points @ n) / cos / ray * m.depth / (m.depth / cam.K[0, 0])
        # measured per view (this kernel / the one before branch and bound and the hill
        # climb): kept 0.85–1.08 of the mean, median 0.025–0.045 footprints (both), beyond
        # one footprint 1.2–3.4 % (1.4–4.1 %); the outliers are what fuse's consistency
        # test is for
        assert len(m.depth) > 0.75 * stats["rays"] / 5, (m.view, len(m.depth))
        assert np.median(err) < 0.1, (m.view, np.median(err))
        assert np.mean(err > 1.0) < 0.08, (m.view, np.mean(err > 1.0))
    pts, _ = mvs.fuse(maps, cams, mvs.MvsOptions())
    assert len(pts) > 0.9 * sum(len(m.depth) for m in maps)
    # fused: within 1.5 mm (one footprint at 0.45 m) of the plane but for a few (measured
    # 1.6 %, and 2.2 % with the kernel before)
    assert np.mean(np.abs(pts @ n) > 0.0015) < 0.04, np.mean(np.abs(pts @ n) > 0.0015)


def _reference_lookup(dm: mvs.DepthMap, cam: geo.Camera, x: np.ndarray) -> np.ndarray:
    """A depth map's depth at the projections of ``x`` (NaN where none) and the points' own
    depths, (N,2), as numpy computed it before the kernels (Camera.project)."""
    uv, z = cam.project(x)
    r = np.floor(uv[:, 1] / dm.stride + 0.5).astype(np.int64) * dm.stride
    c = np.floor(uv[:, 0] / dm.stride + 0.5).astype(np.int64) * dm.stride
    ok = (r >= 0) & (c >= 0) & (r < cam.height) & (c < cam.width) & (z > 0)
    out = np.full(len(x), np.nan)
    out[ok] = dm.grid[r[ok] // dm.stride, c[ok] // dm.stride]
    return np.stack([out, z], axis=1)


def test_fuse_and_carve_kernels_match_the_numpy_lookups() -> None:
    """Depth maps of a sphere (depths with noise, holes, two strides, one distorted lens):
    the fused points and the carved samples equal those of the per-view numpy lookups."""
    rng = np.random.default_rng(5)
    k = np.array([[280.0, 0.0, 96.4], [0.0, 285.0, 88.2], [0.0, 0.0, 1.0]])
    cams: dict[str, geo.Camera] = {}
    maps: list[mvs.DepthMap] = []
    for i in range(6):
        a = 2 * np.pi * i / 6
        d = np.array([-0.08, 0.01, 0.0, 0.0]) if i == 2 else np.zeros(4)
        cam = geo.Camera(k, d, _look_at(0.6 * np.array([np.sin(a), 0.3, np.cos(a)]),
                                        np.zeros(3)), 192, 176)
        view = f"v{i}"
        cams[view] = cam
        stride = 3 if i % 2 else 4
        rr, cc = np.mgrid[0:176:stride, 0:192:stride]
        rr, cc = rr.ravel(), cc.ravel()
        xy = cam.cam_from_img(pixel_centres(rr, cc))
        dirs = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ cam.cam_from_world[:, :3]
        # the ray's first hit on a sphere of radius 0.15 at the origin, in camera z
        o = cam.centre
        b = dirs @ o
        disc = b**2 - np.sum(dirs**2, 1) * (o @ o - 0.15**2)
        hit = disc > 0
        t = (-b[hit] - np.sqrt(disc[hit])) / np.sum(dirs[hit] ** 2, 1)
        depth = t * (1.0 + rng.normal(0.0, 0.004, t.size))  # z = t: dirs have unit camera z
        keep = rng.uniform(size=t.size) > 0.15  # holes
        rr, cc, depth = rr[hit][keep], cc[hit][keep], depth[keep]
        pts = o + depth[:, None] * dirs[hit][keep]
        grid = np.full((176 // stride + 2, 192 // stride + 2), np.nan)
        grid[rr // stride, cc // stride] = depth
        maps.append(mvs.DepthMap(view, rr, cc, depth, rng.uniform(0.6, 1.0, depth.size), pts,
                                 depth / k[0, 0], stride, grid))
    opts = mvs.MvsOptions()
    want_pts, want_scores = [], []
    for m in maps:
        agree = np.zeros(len(m.depth), dtype=bool)
        for other in maps:
            if other.view != m.view:
                zz = _reference_lookup(other, cams[other.view], m.points)
                tol = opts.consistency * m.footprint * zz[:, 1] / m.depth
                agree |= np.abs(zz[:, 0] - zz[:, 1]) <= tol
        want_pts.append(m.points[agree])
        want_scores.append(m.score[agree])
    got_pts, got_scores = mvs.fuse(maps, cams, opts)
    want = np.concatenate(want_pts)
    assert 0.2 * sum(len(m.depth) for m in maps) < len(want) < sum(len(m.depth) for m in maps)
    np.testing.assert_array_equal(got_pts, want)
    np.testing.assert_array_equal(got_scores, np.concatenate(want_scores))
    samples = rng.uniform(-0.2, 0.2, (20000, 3))
    margin = rng.uniform(0.0, 0.01, len(samples))
    for mg in (margin, 0.004):
        carved = np.zeros(len(samples), dtype=bool)
        for m in maps:
            zz = _reference_lookup(m, cams[m.view], samples)
            carved |= np.isfinite(zz[:, 0]) & (zz[:, 1] < zz[:, 0] - mg)
        assert 0.05 < carved.mean() < 0.95
        np.testing.assert_array_equal(mvs.carve(samples, maps, cams, mg), carved)


def test_coarse_step_is_a_fixed_disparity_in_the_widest_neighbour() -> None:
    """1.4 px of disparity in the widest-baseline neighbour, bounded to 3–6 footprints."""
    for deg in (14.0, 20.0, 27.0):
        step = mvs.coarse_step(deg)
        assert mvs.COARSE_STEP_MIN <= step <= mvs.COARSE_STEP_MAX
        if mvs.COARSE_STEP_MIN < step < mvs.COARSE_STEP_MAX:
            assert abs(step * np.sin(np.radians(deg)) - mvs.COARSE_DISPARITY) < 1e-12
    assert mvs.coarse_step(45.0) == mvs.COARSE_STEP_MIN  # wide baselines: never finer…
    assert mvs.coarse_step(0.0) == mvs.COARSE_STEP_MAX  # … narrow ones: bounded
