"""Multi-view stereo on the CPU: plane-sweep depth maps bounded by the visual hull, fused
with the hull by free-space carving.

A visual hull is an outer bound of the object: right on the silhouette rims, too far out
in concavities and, with a dome's wedge of views, on the faces the cameras look at. Each
registered view becomes a reference once: rays through a grid of its mask pixels (every
``stride``-th pixel) are swept in depth from where they enter the hull to where they leave
it (at most ``max_depth_range`` of the object size further), and at each depth a 7×7
fronto-parallel patch of the reference image is compared with its projection into the
nearest neighbouring views by normalised cross-correlation (NCC, blind to gain and offset,
so the dome's view-dependent shading and a coaxial light that moves with the camera do
not matter); with ``slanted`` the patch is also tried on the plane of the hull's normal
where the ray enters (the hull is right near the rims, where surfaces are oblique). A
coarse sweep (steps of about 1.4 px of disparity in the widest-baseline neighbour, 3–6
pixel footprints; 16 of the patch's pixels; branch and bound over the neighbours: a depth
stops being scored as soon as its mean NCC cannot beat the best so far) is followed by a
fine one around its best depth
(the whole patch; a hill climb over quarter steps within ±1 step, parabolic peak). The
projection of a patch pixel into a neighbour is linear in the depth up to the division
(the ray and the reference centre are rotated into each neighbour's frame once per ray).

A depth is kept when its mean NCC is at least ``min_ncc`` and at least one neighbour's
depth map agrees with it (within ``consistency`` footprints), which drops specular
highlights and repeated texture. The kept points (normals from their neighbourhoods,
oriented toward their reference camera) replace the hull where the cameras saw the
surface: a hull sample is carved away when some view's depth map sees a surface behind
it (it lies in observed free space). Poisson reconstruction of the MVS points plus the
hull samples that survive gives one closed surface: measured where seen, bounded by the
silhouettes where not.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numba
import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from acquisition.camera import PIXEL_CENTRE, Camera, pixel_centres
from acquisition.o3dtensor import tensor
from acquisition.registration.geometry import (
    Mesh,
    _pixel,
    _project,  # (the sweep's projection, tested here as mvs._project)
    box_object_size,
    hull_samples,
    poisson,
    refine_on_sfm,
)
from acquisition.registration.images import ViewImage
from acquisition.registration.model import SparseModel
from acquisition.registration.timing import Timer

F64 = NDArray[np.float64]

PATCH_HALF = 3  # 7×7 patches
CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
NEIGHBOURS = 4
MIN_BASELINE_DEG, MAX_BASELINE_DEG = 5.0, 45.0
#: Coarse depth step: pixels of disparity in the widest-baseline neighbour
#: (:func:`coarse_step`), and its bound in pixel footprints.
COARSE_DISPARITY = 1.4
COARSE_STEP_MIN, COARSE_STEP_MAX = 3.0, 6.0


@dataclass(frozen=True)
class MvsOptions:
    #: Sweep every ``stride``-th pixel of each view's mask (0: about 64 rays across).
    stride: int = 0
    #: Depth range past the hull entry, as a fraction of the object size.
    max_depth_range: float = 0.12
    #: Mean NCC a depth needs to count.
    min_ncc: float = 0.6
    #: Depth agreement with a neighbour's depth map, in pixel footprints.
    consistency: float = 3.0
    #: Also try the plane of the hull's normal at the ray's entry (oblique surfaces near
    #: the silhouette rims; about 40 % more sweep time).
    slanted: bool = True
    #: Threads of the sweep.
    threads: int = 1


@dataclass
class DepthMap:
    view: str
    rows: NDArray[np.int64]  # (N,) pixel rows of the kept rays
    cols: NDArray[np.int64]
    depth: F64  # (N,) camera z (m)
    score: F64  # (N,) mean NCC
    points: F64  # (N,3) rig frame
    footprint: F64  # (N,) metres per pixel at that depth
    stride: int
    grid: F64  # (H/stride + 2, W/stride + 2) depth by grid cell, NaN where none


# ============================================================================ kernel


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _score(z: float, a: F64, b: F64, ref: F64, ref_norm: float, nb: NDArray[np.int64],
           kmat: F64, dist: F64, images: NDArray[np.float32], sizes: NDArray[np.int64],
           beat: float, us: F64, vs: F64) -> float:
    """Mean NCC over the neighbours ``nb`` of the patch pixels at camera depth ``z`` of the
    patch centre. In neighbour ``k``'s camera frame patch pixel ``j`` lies at
    ``a[k] + z · b[k, :, j]`` (``a``: the reference centre, ``b``: the pixel's ray scaled by
    its plane's slant, both rotated into that frame: the projection is linear in ``z`` up
    to the division). ``ref``: the pixels' reference values, mean-free. Per neighbour two
    passes: the projections of all pixels (branch-free, so the compiler vectorises it over
    the pixels; a neighbour where any pixel falls off the image or behind the camera is
    skipped), then the bilinear lookups with the sums of values, squares and products with
    ``ref``. NaN: no valid neighbour. −inf as soon as the mean cannot exceed ``beat`` any
    more (each NCC is at most 1): branch and bound for the coarse sweep, exact. ``us, vs``:
    work space."""
    npatch = ref.shape[0]
    total = 0.0
    count = 0
    for kk in range(nb.shape[0]):
        c = nb[kk]
        xmax = sizes[c, 1] - 1.001
        ymax = sizes[c, 0] - 1.001
        ax, ay, az = a[kk, 0], a[kk, 1], a[kk, 2]
        f0, f1 = kmat[c, 0], kmat[c, 1]
        c0, c1 = kmat[c, 2] - PIXEL_CENTRE, kmat[c, 3] - PIXEL_CENTRE  # index coordinates
        bx, by, bz = b[kk, 0], b[kk, 1], b[kk, 2]
        ok = True
        if dist[c, 8] == 0.0:
            for j in range(npatch):
                zc = az + z * bz[j]
                iz = 1.0 / zc
                u = f0 * (ax + z * bx[j]) * iz + c0
                v = f1 * (ay + z * by[j]) * iz + c1
                us[j] = u
                vs[j] = v
                # (written so that a NaN coordinate fails too)
                ok &= (zc > 1e-9) & (u >= 0.0) & (v >= 0.0) & (u <= xmax) & (v <= ymax)
        else:
            dc = dist[c]
            kc = kmat[c]
            for j in range(npatch):
                u, v, good = _pixel(ax + z * bx[j], ay + z * by[j], az + z * bz[j], kc, dc)
                u -= PIXEL_CENTRE
                v -= PIXEL_CENTRE
                us[j] = u
                vs[j] = v
                ok &= good & (u >= 0.0) & (v >= 0.0) & (u <= xmax) & (v <= ymax)
        if not ok:
            continue
        s1 = 0.0
        s2 = 0.0
        sr = 0.0
        for j in range(npatch):
            fx = us[j]
            fy = vs[j]
            ix = int(fx)
            iy = int(fy)
            wx = fx - ix
            wy = fy - iy
            top = images[c, iy, ix] * (1.0 - wx) + images[c, iy, ix + 1] * wx
            bot = images[c, iy + 1, ix] * (1.0 - wx) + images[c, iy + 1, ix + 1] * wx
            val = top * (1.0 - wy) + bot * wy
            s1 += val
            s2 += val * val
            sr += val * ref[j]
        var = s2 - s1 * s1 / npatch
        if var <= 1e-8 * npatch:
            continue
        total += sr / (ref_norm * np.sqrt(var))
        count += 1
        left = nb.shape[0] - 1 - kk  # the best the rest can do: all valid, NCC 1
        if (total + left) / (count + left) < beat - 1e-12:
            return -np.inf
    return total / count if count > 0 else np.nan


@numba.njit(cache=True, nogil=True, inline="always")
def _centred(ref: F64, qs: NDArray[np.int64]) -> tuple[F64, float]:
    r = np.empty(qs.shape[0])
    for j in range(qs.shape[0]):
        r[j] = ref[qs[j]]
    r -= r.mean()
    return r, float(np.sqrt(np.sum(r * r)))


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _fine(z: float, a: F64, b: F64, ref: F64, ref_norm: float, nb: NDArray[np.int64],
          kmat: F64, dist: F64, images: NDArray[np.float32], sizes: NDArray[np.int64],
          us: F64, vs: F64) -> float:
    """:func:`_score` without the bound, −inf for NaN (no valid neighbour)."""
    s = _score(z, a, b, ref, ref_norm, nb, kmat, dist, images, sizes, -np.inf, us, vs)
    return s if not np.isnan(s) else -np.inf


@numba.njit(cache=True, nogil=True, error_model="numpy")  # 1/0 = inf, no check: vectorises
def sweep(centre: F64, xy: F64, r_cw: F64, fac: F64, ref: F64, z_lo: F64, z_hi: F64,
          dz: F64, coarse: NDArray[np.int64], nbrs: NDArray[np.int64], rot: F64, trans: F64,
          kmat: F64, dist: F64, images: NDArray[np.float32], sizes: NDArray[np.int64]
          ) -> tuple[F64, F64]:
    """Best camera depth and its mean NCC per ray (N,). ``xy`` (N,P,2): the patch's pixels
    in the reference's normalised camera coordinates (undistorted: the direction of pixel
    ``q`` is ``r_cw``ᵀ · (x, y, 1), unit camera z); ``fac`` (N,H,P): per slant hypothesis the
    depth of each patch pixel relative to the centre's; ``ref`` (N,P): reference values.
    The coarse sweep (steps ``dz``) scores the patch pixels ``coarse`` only; the fine one
    (a hill climb over quarter steps within ±1 step of the coarse best: half steps −½, 0,
    ½ first, then the quarter steps beside the best; parabolic peak) the whole patch. A slant
    hypothesis equal to the fronto-parallel one (``fac`` all 1: the plane fell back) is
    not swept twice."""
    n, npatch = ref.shape
    nh = fac.shape[1]
    full = np.arange(npatch)
    best_z = np.full(n, np.nan)
    best_s = np.full(n, np.nan)
    nb = nbrs[nbrs >= 0]
    m = nb.shape[0]
    a = np.empty((m, 3))  # the reference centre in each neighbour's camera frame
    rel = np.empty((m, 3, 3))  # reference camera frame → each neighbour's: rot · r_cwᵀ
    for kk in range(m):
        c = nb[kk]
        for r in range(3):
            a[kk, r] = (rot[c, r, 0] * centre[0] + rot[c, r, 1] * centre[1]
                        + rot[c, r, 2] * centre[2] + trans[c, r])
            for j in range(3):
                rel[kk, r, j] = (rot[c, r, 0] * r_cw[j, 0] + rot[c, r, 1] * r_cw[j, 1]
                                 + rot[c, r, 2] * r_cw[j, 2])
    ncoarse = coarse.shape[0]
    rd = np.empty((m, npatch, 3))  # the ray's patch directions in the neighbours' frames
    b = np.empty((nh, m, 3, npatch))  # … times each hypothesis' slant, x/y/z rows
    bc = np.empty((nh, m, 3, ncoarse))  # … of the coarse pixels
    us = np.empty(npatch)
    vs = np.empty(npatch)
    sc = np.empty(9)
    for i in range(n):
        rc, rcn = _centred(ref[i], coarse)
        rf, rfn = _centred(ref[i], full)
        if rfn <= 1e-4 * np.sqrt(npatch) or rcn <= 1e-6 or not (z_hi[i] > z_lo[i]):
            continue
        for kk in range(m):
            c = nb[kk]
            for q in range(npatch):
                for r in range(3):
                    rd[kk, q, r] = (rel[kk, r, 0] * xy[i, q, 0] + rel[kk, r, 1] * xy[i, q, 1]
                                    + rel[kk, r, 2])
        nhi = 1
        for hh in range(nh):
            same = True
            for q in range(npatch):
                f = fac[i, hh, q]
                if f != 1.0:
                    same = False
                for kk in range(m):
                    for r in range(3):
                        b[hh, kk, r, q] = f * rd[kk, q, r]
            for j in range(ncoarse):
                for kk in range(m):
                    for r in range(3):
                        bc[hh, kk, r, j] = b[hh, kk, r, coarse[j]]
            if hh > 0 and not same:
                nhi = hh + 1
        nsteps = int((z_hi[i] - z_lo[i]) / dz[i]) + 1
        bs = -np.inf
        bk = -1
        bh = 0
        for k in range(nsteps):
            z = z_lo[i] + k * dz[i]
            for hh in range(nhi):
                s = _score(z, a, bc[hh], rc, rcn, nb, kmat, dist, images, sizes, bs, us, vs)
                if s > bs:
                    bs = s
                    bk = k
                    bh = hh
        if bk < 0:
            continue
        z0 = z_lo[i] + bk * dz[i]
        fine = dz[i] / 4.0
        # hill climb on the quarter steps −4…4 around z0: half steps −2, 0, 2 first, then
        # the quarter steps beside the best, then the one beyond (for the parabola)
        sc[:] = np.nan
        for k in (2, 4, 6):
            sc[k] = _fine(z0 + (k - 4) * fine, a, b[bh], rf, rfn, nb, kmat, dist, images,
                          sizes, us, vs)
        kb = 2
        for k in (4, 6):
            if sc[k] > sc[kb]:
                kb = k
        for k in (kb - 1, kb + 1):
            sc[k] = _fine(z0 + (k - 4) * fine, a, b[bh], rf, rfn, nb, kmat, dist, images,
                          sizes, us, vs)
        j = kb
        for k in (kb - 1, kb + 1):
            if sc[k] > sc[j]:
                j = k
        kb = j
        for k in (kb - 1, kb + 1):
            if 0 <= k < 9 and np.isnan(sc[k]):
                sc[k] = _fine(z0 + (k - 4) * fine, a, b[bh], rf, rfn, nb, kmat, dist,
                              images, sizes, us, vs)
        zb = z0 + (kb - 4) * fine
        if 0 < kb < 8 and np.isfinite(sc[kb - 1]) and np.isfinite(sc[kb + 1]):
            den = sc[kb - 1] - 2.0 * sc[kb] + sc[kb + 1]
            if den < -1e-12:
                zb += fine * min(0.5, max(-0.5, 0.5 * (sc[kb - 1] - sc[kb + 1]) / den))
        best_z[i] = zb
        best_s[i] = sc[kb]
    return best_z, best_s


# ============================================================================ driver


def _sweep_threads(threads: int, centre: F64, xy: F64, r_cw: F64, fac: F64, ref: F64,
                   z_lo: F64, z_hi: F64, dz: F64, *rest: Any) -> tuple[F64, F64]:
    """:func:`sweep` over ray chunks on ``threads`` threads (the kernel releases the GIL;
    rays are independent, so the result does not depend on the thread count)."""
    n = ref.shape[0]
    if threads <= 1 or n < 256:
        return sweep(centre, xy, r_cw, fac, ref, z_lo, z_hi, dz, *rest)
    bounds = np.linspace(0, n, threads + 1).astype(int)
    with ThreadPoolExecutor(threads) as pool:
        parts = list(pool.map(lambda ab: sweep(centre, xy[ab[0]:ab[1]], r_cw,
                                               fac[ab[0]:ab[1]],
                                               ref[ab[0]:ab[1]], z_lo[ab[0]:ab[1]],
                                               z_hi[ab[0]:ab[1]], dz[ab[0]:ab[1]], *rest),
                              zip(bounds[:-1], bounds[1:], strict=True)))
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _neighbours(cams: list[Camera], centre: F64
                ) -> tuple[list[NDArray[np.int64]], list[float]]:
    """Per view, up to NEIGHBOURS other views whose directions to the object centre are
    MIN..MAX_BASELINE_DEG apart from its own, nearest first (−1 pads), and the widest of
    those baselines in degrees (0 where none)."""
    d = np.array([c.centre - centre for c in cams])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(d @ d.T, -1.0, 1.0)))
    out, widest = [], []
    for i in range(len(cams)):
        ok = (ang[i] >= MIN_BASELINE_DEG) & (ang[i] <= MAX_BASELINE_DEG)
        ok[i] = False
        idx = np.flatnonzero(ok)
        idx = idx[np.argsort(ang[i, idx])][:NEIGHBOURS]
        out.append(np.concatenate([idx, -np.ones(NEIGHBOURS - len(idx), dtype=np.int64)]))
        widest.append(float(ang[i, idx].max()) if idx.size else 0.0)
    return out, widest


def coarse_step(widest_deg: float) -> float:
    """The coarse sweep's depth step in pixel footprints: COARSE_DISPARITY pixels of
    disparity in the widest-baseline neighbour (a depth change of one footprint moves the
    point by about sin(baseline) pixels there), at most COARSE_STEP_MAX footprints."""
    s = np.sin(np.radians(max(widest_deg, MIN_BASELINE_DEG)))
    return float(np.clip(COARSE_DISPARITY / s, COARSE_STEP_MIN, COARSE_STEP_MAX))


def _slant(xy: F64, r_cw: F64, centre_dir: F64, normal: F64) -> F64:
    """(N,P) depth of each patch pixel's ray (``xy``: normalised camera coordinates, the
    camera's rotation ``r_cw``) on the plane with ``normal`` (world) through the centre
    pixel's point, relative to the centre's depth (1 = fronto-parallel). Planes seen
    edge-on or from behind fall back to fronto-parallel."""
    num = np.sum(normal * centre_dir, axis=1)
    nc = normal[:, :1] * r_cw[:, 0] + normal[:, 1:2] * r_cw[:, 1] + normal[:, 2:] * r_cw[:, 2]
    den = xy[:, :, 0] * nc[:, None, 0] + xy[:, :, 1] * nc[:, None, 1] + nc[:, None, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        f = num[:, None] / den
    facing = num < -0.2 * np.linalg.norm(centre_dir, axis=1)  # within ~78° of the ray
    bad = ~np.isfinite(f) | (f <= 0.2) | (f > 5.0) | ~facing[:, None]
    return np.where(bad, 1.0, f)


def depth_maps(hull: Mesh, cams: dict[str, Camera], images: dict[str, ViewImage], size: float,
               opts: MvsOptions, progress: Callable[[int, int], None] | None = None,
               timer: Timer | None = None) -> tuple[list[DepthMap], dict[str, Any]]:
    """One depth map per view with neighbours; ``progress(done, views)`` after each. With a
    ``timer``, Open3D calls count as library time and the sweep as kernel time."""
    timer = timer or Timer()
    views = [v for v in cams if v in images]
    cl = [cams[v] for v in views]
    grey = [ndimage.gaussian_filter(images[v].grey.astype(np.float32), 0.8) for v in views]
    hmax = max(g.shape[0] for g in grey)
    wmax = max(g.shape[1] for g in grey)
    stack = np.zeros((len(views), hmax, wmax), dtype=np.float32)
    sizes = np.zeros((len(views), 2), dtype=np.int64)
    for i, g in enumerate(grey):
        stack[i, :g.shape[0], :g.shape[1]] = g
        sizes[i] = g.shape
    rot = np.ascontiguousarray(np.stack([c.cam_from_world[:, :3] for c in cl]), np.float64)
    trans = np.ascontiguousarray(np.stack([c.cam_from_world[:, 3] for c in cl]), np.float64)
    kernel = [c.kernel_intrinsics() for c in cl]
    kmat = np.array([k for k, _ in kernel])
    dist = np.array([d for _, d in kernel])  # OpenCV k1 k2 p1 p2 k3 k4 k5 k6, "distorted" flag
    nbrs, widest = _neighbours(cl, hull.vertices.mean(axis=0))
    scene = hull.scene()
    off = np.arange(-PATCH_HALF, PATCH_HALF + 1, dtype=np.float64)
    du, dv = np.meshgrid(off, off)
    patch = np.stack([du.ravel(), dv.ravel()], axis=1)  # (P,2) pixel offsets
    coarse = np.flatnonzero((du.ravel() % 2 == 1) & (dv.ravel() % 2 == 1)).astype(np.int64)
    maps: list[DepthMap] = []
    rays_total = 0
    for i, (view, cam) in enumerate(zip(views, cl, strict=True)):
        stride = opts.stride or max(1, round(max(cam.width, cam.height) / 64))
        # the mask eroded by the patch's half width with the 4-neighbour cross, outside the
        # image counting as background (scipy's binary_erosion's defaults, the same pixels)
        mask = cv2.erode(images[view].mask.astype(np.uint8), CROSS, iterations=PATCH_HALF,
                         borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
        rr, cc = np.nonzero(mask)
        keep = (rr % stride == 0) & (cc % stride == 0)
        rr, cc = rr[keep], cc[keep]
        if rr.size == 0 or np.all(nbrs[i] < 0):
            continue
        uv = pixel_centres(rr, cc)
        xy = cam.cam_from_img((uv[:, None, :] + patch[None, :, :]).reshape(-1, 2)).reshape(
            len(rr), -1, 2)
        # the centre pixel's world direction R_wc · (x, y, 1), broadcast: no BLAS call (the
        # ``@`` it once was measured 0.8 s CPU at 24 views on the loaded bench machine); the
        # patch's directions are rotated in the kernel, straight into the neighbours' frames
        r_cw = np.ascontiguousarray(cam.cam_from_world[:, :3])  # rows: the camera axes
        cxy = xy[:, PATCH_HALF * (2 * PATCH_HALF + 1) + PATCH_HALF]
        centre_dir = cxy[:, :1] * r_cw[0] + cxy[:, 1:] * r_cw[1] + r_cw[2]
        unit = centre_dir / np.linalg.norm(centre_dir, axis=1, keepdims=True)
        o = np.broadcast_to(cam.centre, unit.shape)
        with timer.lib():
            hit = scene.cast_rays(tensor(np.concatenate([o, unit], 1).astype(
                np.float32)))["t_hit"].numpy().astype(np.float64)
        sel = np.isfinite(hit)  # rays that enter the hull
        rr, cc, xy, centre_dir, unit, hit = (a[sel] for a in (rr, cc, xy, centre_dir, unit,
                                                              hit))
        o = o[sel]
        # where the ray leaves the hull: cast again from just inside the entry point
        start = o + (hit[:, None] + 1e-4 * size) * unit
        with timer.lib():
            hit2 = scene.cast_rays(tensor(np.concatenate([start, unit], 1).astype(
                np.float32)))["t_hit"].numpy().astype(np.float64)
        exit_t = np.where(np.isfinite(hit2), hit + 1e-4 * size + hit2, hit + size)
        scale = np.linalg.norm(centre_dir, axis=1)  # ray length per unit camera z
        fx = cam.K[0, 0]
        z_in = hit / scale
        foot = z_in / fx
        z_lo = z_in - 2.0 * foot
        z_hi = np.minimum(exit_t / scale, z_in + opts.max_depth_range * size / scale)
        # the patches' reference values: whole-pixel offsets, so plain indexing (edge
        # pixels repeated beyond the border, as map_coordinates' "nearest" would)
        gh, gw = grey[i].shape
        ref = grey[i][np.clip(rr[:, None] + patch[None, :, 1].astype(np.int64), 0, gh - 1),
                      np.clip(cc[:, None] + patch[None, :, 0].astype(np.int64), 0, gw - 1)
                      ].astype(np.float64)
        # slant hypotheses: fronto-parallel, and (``slanted``) the plane of the hull's
        # normal where the ray enters: right near the rims, where surfaces are oblique
        if opts.slanted:
            entry = o + hit[:, None] * unit
            with timer.lib():
                hn = np.asarray(scene.compute_closest_points(tensor(
                    entry.astype(np.float32)))["primitive_normals"].numpy(), dtype=np.float64)
            fac = np.stack([np.ones((len(rr), xy.shape[1])),
                            _slant(xy, r_cw, centre_dir, hn)], axis=1)
        else:
            fac = np.ones((len(rr), 1, xy.shape[1]))
        dz = coarse_step(widest[i]) * foot
        with timer.kernel():
            z, s = _sweep_threads(
                opts.threads, cam.centre.astype(np.float64), np.ascontiguousarray(xy), r_cw,
                fac, np.ascontiguousarray(ref), z_lo, z_hi, dz, coarse, nbrs[i], rot, trans,
                kmat, dist, stack, sizes)
        rays_total += len(rr)
        good = np.isfinite(z) & (s >= opts.min_ncc)
        pts = cam.centre + z[good, None] * centre_dir[good]
        grid = np.full((cam.height // stride + 2, cam.width // stride + 2), np.nan)
        grid[rr[good] // stride, cc[good] // stride] = z[good]
        maps.append(DepthMap(view, rr[good], cc[good], z[good], s[good], pts, z[good] / fx,
                             stride, grid))
        if progress is not None:
            progress(i + 1, len(views))
    return maps, {"rays": rays_total, "views": len(maps)}


@numba.njit(cache=True, nogil=True, inline="always")
def _map_depth(x: float, y: float, z: float, c: int, grids: F64, strides: NDArray[np.int64],
               rot: F64, trans: F64, kmat: F64, dist: F64, sizes: NDArray[np.int64]
               ) -> tuple[float, float]:
    """The point's depth in view ``c`` and that view's depth map at the grid cell nearest
    its projection; NaN for the map where the point is behind the camera, fails to project
    or falls outside the image."""
    u, v, good = _project(x, y, z, rot[c], trans[c], kmat[c], dist[c])
    zc = rot[c, 2, 0] * x + rot[c, 2, 1] * y + rot[c, 2, 2] * z + trans[c, 2]
    if not good or not zc > 0.0:
        return zc, np.nan
    s = strides[c]
    r = int(np.floor(v / s + 0.5)) * s
    q = int(np.floor(u / s + 0.5)) * s
    if r < 0 or q < 0 or r >= sizes[c, 0] or q >= sizes[c, 1]:
        return zc, np.nan
    return zc, grids[c, r // s, q // s]


@numba.njit(cache=True, nogil=True)
def _agreeing(points: F64, foot: F64, depth: F64, own: int, tol: float, grids: F64,
              strides: NDArray[np.int64], rot: F64, trans: F64, kmat: F64, dist: F64,
              sizes: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Per point of depth map ``own``: whether some other map's depth at the point's
    projection agrees with the point's own depth there within ``tol`` · footprint (scaled
    to that view's depth). Each map's depth is the grid cell nearest to the projection
    (:class:`DepthMap` ``grid``, NaN padded to one stack); the first agreeing map ends the
    search."""
    out = np.zeros(points.shape[0], dtype=np.bool_)
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        for c in range(rot.shape[0]):
            if c == own:
                continue
            zc, d = _map_depth(x, y, z, c, grids, strides, rot, trans, kmat, dist, sizes)
            if abs(d - zc) <= tol * foot[i] * zc / max(depth[i], 1e-12):
                out[i] = True
                break
    return out


@numba.njit(cache=True, nogil=True)
def _behind_surface(samples: F64, margin: F64, grids: F64, strides: NDArray[np.int64],
                    rot: F64, trans: F64, kmat: F64, dist: F64, sizes: NDArray[np.int64]
                    ) -> NDArray[np.bool_]:
    """Per sample: whether some depth map sees a surface behind it (its depth at the
    sample's projection deeper than the sample's by more than ``margin``)."""
    out = np.zeros(samples.shape[0], dtype=np.bool_)
    for i in range(samples.shape[0]):
        x, y, z = samples[i, 0], samples[i, 1], samples[i, 2]
        for c in range(rot.shape[0]):
            zc, d = _map_depth(x, y, z, c, grids, strides, rot, trans, kmat, dist, sizes)
            if np.isfinite(d) and zc < d - margin[i]:
                out[i] = True
                break
    return out


def _map_stack(maps: list[DepthMap], cams: dict[str, Camera]) -> tuple[Any, ...]:
    """The depth maps' grids (NaN padded to one stack), strides, poses, intrinsics and
    image sizes as the kernels of :func:`fuse` and :func:`carve` take them."""
    gh = max(m.grid.shape[0] for m in maps)
    gw = max(m.grid.shape[1] for m in maps)
    grids = np.full((len(maps), gh, gw), np.nan)
    for k, m in enumerate(maps):
        grids[k, :m.grid.shape[0], :m.grid.shape[1]] = m.grid
    cl = [cams[m.view] for m in maps]
    kernel = [c.kernel_intrinsics() for c in cl]
    return (grids, np.array([m.stride for m in maps], dtype=np.int64),
            np.ascontiguousarray(np.stack([c.cam_from_world[:, :3] for c in cl]), np.float64),
            np.ascontiguousarray(np.stack([c.cam_from_world[:, 3] for c in cl]), np.float64),
            np.array([k for k, _ in kernel]), np.array([d for _, d in kernel]),
            np.array([(c.height, c.width) for c in cl], dtype=np.int64))


def fuse(maps: list[DepthMap], cams: dict[str, Camera], opts: MvsOptions
         ) -> tuple[F64, F64]:
    """Consistent MVS points (N,3) and their scores: each point agrees with the depth map
    of at least one other view that sees it."""
    if not maps:
        return np.zeros((0, 3)), np.zeros(0)
    stack = _map_stack(maps, cams)
    pts, scores = [], []
    for k, m in enumerate(maps):
        agree = _agreeing(np.ascontiguousarray(m.points, dtype=np.float64), m.footprint,
                          m.depth, k, opts.consistency, *stack)
        pts.append(m.points[agree])
        scores.append(m.score[agree])
    return np.concatenate(pts), np.concatenate(scores)


def carve(samples: F64, maps: list[DepthMap], cams: dict[str, Camera], margin: F64 | float
          ) -> NDArray[np.bool_]:
    """True for hull samples in observed free space: some depth map sees a surface behind
    them (deeper by more than ``margin`` metres)."""
    if not maps:
        return np.zeros(samples.shape[0], dtype=bool)
    mg = np.broadcast_to(np.asarray(margin, dtype=np.float64), (samples.shape[0],))
    return _behind_surface(np.ascontiguousarray(samples, dtype=np.float64),
                           np.ascontiguousarray(mg), *_map_stack(maps, cams))


def oriented_normals(points: F64, toward: F64, k: int = 16) -> F64:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    n = np.asarray(pcd.normals).copy()
    flip = np.sum(n * (toward - points), axis=1) < 0
    n[flip] *= -1
    return n


def mvs_points(hull: Mesh, cams: dict[str, Camera], images: dict[str, ViewImage], size: float,
               opts: MvsOptions, progress: Callable[[int, int], None] | None = None,
               timer: Timer | None = None
               ) -> tuple[F64, F64, list[DepthMap], dict[str, Any]]:
    """MVS points and normals (outward) in the rig frame, the depth maps and stats."""
    timer = timer or Timer()
    maps, stats = depth_maps(hull, cams, images, size, opts, progress, timer)
    pts, _ = fuse(maps, cams, opts)
    if pts.shape[0] == 0:
        return pts, pts.copy(), maps, {**stats, "points": 0}
    # orient toward the camera the point came from: approximate by the nearest camera
    centres = np.array([c.centre for c in cams.values()])
    _, near = cKDTree(centres).query(pts)
    with timer.lib():
        nrm = oriented_normals(pts, centres[near])
    stats.update({"points": int(pts.shape[0]),
                  "candidates": int(sum(len(m.depth) for m in maps))})
    return pts, nrm, maps, stats


def hull_mvs_mesh(cams: dict[str, Camera], images: dict[str, ViewImage], model: SparseModel,
                  resolution: int, depth: int, threads: int, timer: Timer,
                  opts: MvsOptions, outvoted: int = 1,
                  progress: Callable[[int, int], None] | None = None
                  ) -> tuple[Mesh, F64, dict[str, Any]]:
    """Visual hull, MVS inside it, hull carved where the views saw free space, one Poisson
    surface of both, pulled onto the SfM points. Returns the mesh, the MVS points (the
    data that supports it) and stats."""
    t0 = time.perf_counter()
    box, p, n, h, stats = hull_samples(cams, images, model, resolution, outvoted)
    t1 = time.perf_counter()
    with timer.lib():
        hull = poisson(p, n, depth, threads)
    size = box_object_size(box)
    t2 = time.perf_counter()
    pts, nrm, maps, mstats = mvs_points(hull, cams, images, size, opts, progress, timer)
    t3 = time.perf_counter()
    carved = carve(p, maps, cams, margin=2.0 * h) if maps else np.zeros(len(p), dtype=bool)
    allp = np.concatenate([pts, p[~carved]])
    alln = np.concatenate([nrm, n[~carved]])
    t4 = time.perf_counter()
    with timer.lib():
        mesh = poisson(allp, alln, depth, threads)
    t5 = time.perf_counter()
    mesh, refined = refine_on_sfm(mesh, model, size, h)
    stats.update({"mvs": {**mstats, "hull_samples_carved": int(carved.sum()),
                          "hull_samples_kept": int((~carved).sum())},
                  **refined,
                  "timings_s": {"hull": t1 - t0, "hull_poisson": t2 - t1, "mvs": t3 - t2,
                                "carve": t4 - t3, "poisson": t5 - t4,
                                "sfm_refine": time.perf_counter() - t5}})
    return mesh, pts, stats
