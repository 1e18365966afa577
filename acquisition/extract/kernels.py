"""Fused per-element loops of extraction (numba, compiled once and cached on disk).

Each replaces a chain of whole-array numpy passes with the same float32 arithmetic;
``error_model="numpy"`` so that a division by zero gives inf/NaN as in numpy rather than
raising. ``tests/unit/extract/test_kernels.py`` holds them to those numpy references.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
I64 = NDArray[np.int64]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def atlas_cell_kernel(near: I64, pts: F32, pos: F32, inv: F32, ij: I64,
                       index_image: I64) -> I64:  # pragma: no cover - compiled
    n = near.shape[0]
    h, w = index_image.shape
    out = np.full(n, -1, dtype=np.int64)
    for i in range(n):
        t = near[i]
        d0 = pts[i, 0] - pos[t, 0]
        d1 = pts[i, 1] - pos[t, 1]
        d2 = pts[i, 2] - pos[t, 2]
        dc = inv[t, 0, 0] * d0 + inv[t, 0, 1] * d1 + inv[t, 0, 2] * d2
        dr = inv[t, 1, 0] * d0 + inv[t, 1, 1] * d1 + inv[t, 1, 2] * d2
        r = ij[t, 0] + np.int64(np.rint(dr))
        c = ij[t, 1] + np.int64(np.rint(dc))
        if r >= 0 and r < h and c >= 0 and c < w:
            out[i] = index_image[r, c]
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def shot_kernel(sel: I64, start: I64, taps: I64, tap_w: F32, rad: F32, conf: F32,
                 status: NDArray[np.uint8], use_conf: bool, d2: F32, inten: F32, invalid: int
                 ) -> tuple[F32, F32, NDArray[np.uint8]]:  # pragma: no cover - compiled
    """Per lit texel ``sel[i]`` (a position in the view's visible list): the mean of its
    sub-reads (each a 4-tap weighted sum of ``rad``) times ``d2[i] / inten`` (0 and status
    ``invalid`` where not finite), their confidence and worst status."""
    n = sel.shape[0]
    value = np.zeros((n, 3), np.float32)
    c_t = np.ones(n, np.float32)
    s_t = np.zeros(n, np.uint8)
    for i in range(n):
        k = sel[i]
        v0 = np.float32(0.0)
        v1 = np.float32(0.0)
        v2 = np.float32(0.0)
        cc = np.float32(0.0)
        ss = np.uint8(0)
        a, b = start[k], start[k + 1]
        for m in range(a, b):
            s0 = np.float32(0.0)
            s1 = np.float32(0.0)
            s2 = np.float32(0.0)
            sc = np.float32(0.0)
            for j in range(4):
                p = taps[m, j]
                wj = tap_w[m, j]
                s0 += rad[p, 0] * wj
                s1 += rad[p, 1] * wj
                s2 += rad[p, 2] * wj
                if use_conf:
                    sc += conf[p] * wj
                    if wj > 0 and status[p] > ss:
                        ss = status[p]
            v0 += s0
            v1 += s1
            v2 += s2
            cc += sc
        ns = np.float32(b - a)
        if b - a > 1:
            v0 /= ns
            v1 /= ns
            v2 /= ns
            cc /= ns
        v0 *= d2[i] / inten[0]
        v1 *= d2[i] / inten[1]
        v2 *= d2[i] / inten[2]
        if use_conf:
            c_t[i] = cc
            s_t[i] = ss
        if np.isfinite(v0) and np.isfinite(v1) and np.isfinite(v2):
            value[i, 0] = v0
            value[i, 1] = v1
            value[i, 2] = v2
        else:
            if s_t[i] == 0:
                s_t[i] = invalid
            value[i, 0] = v0 if np.isfinite(v0) else np.float32(0.0)
            value[i, 1] = v1 if np.isfinite(v1) else np.float32(0.0)
            value[i, 2] = v2 if np.isfinite(v2) else np.float32(0.0)
    return value, c_t, s_t


@numba.njit(cache=True, nogil=True, error_model="numpy")
def light_kernel(sel: I64, pos: F32, frames: F32, lp: F32
                  ) -> tuple[F32, F32]:  # pragma: no cover - compiled
    """``wi`` in the local frame of texels ``sel`` and their squared distance to ``lp``."""
    n = sel.shape[0]
    wi = np.empty((n, 3), np.float32)
    d2 = np.empty(n, np.float32)
    for i in range(n):
        k = sel[i]
        l0 = lp[0] - pos[k, 0]
        l1 = lp[1] - pos[k, 1]
        l2 = lp[2] - pos[k, 2]
        dd = l0 * l0 + l1 * l1 + l2 * l2
        d2[i] = dd
        inv_d = np.float32(1.0) / np.sqrt(dd)
        l0 *= inv_d
        l1 *= inv_d
        l2 *= inv_d
        for r in range(3):
            wi[i, r] = frames[k, r, 0] * l0 + frames[k, r, 1] * l1 + frames[k, r, 2] * l2
    return wi, d2


@numba.njit(cache=True, nogil=True, error_model="numpy")
def front_kernel(pos: F32, normal: F32, rot: F32, t: F32, c: F32, r2_max: float
                  ) -> tuple[I64, F32]:  # pragma: no cover - compiled
    """Texels in front of the camera (z > 0), facing it, and (distorted lenses) inside
    the normalised radius ``r2_max``: their indices and camera-frame positions."""
    n = pos.shape[0]
    cand = np.empty(n, np.int64)
    xc = np.empty((n, 3), np.float32)
    m = 0
    for i in range(n):
        p0, p1, p2 = pos[i, 0], pos[i, 1], pos[i, 2]
        z = rot[2, 0] * p0 + rot[2, 1] * p1 + rot[2, 2] * p2 + t[2]
        if not z > 0:
            continue
        if not ((c[0] - p0) * normal[i, 0] + (c[1] - p1) * normal[i, 1]
                + (c[2] - p2) * normal[i, 2]) > 0:
            continue
        x = rot[0, 0] * p0 + rot[0, 1] * p1 + rot[0, 2] * p2 + t[0]
        y = rot[1, 0] * p0 + rot[1, 1] * p1 + rot[1, 2] * p2 + t[1]
        if not (x * x + y * y) / (z * z) <= r2_max:
            continue
        cand[m] = i
        xc[m, 0], xc[m, 1], xc[m, 2] = x, y, z
        m += 1
    return cand[:m].copy(), xc[:m].copy()


@numba.njit(cache=True, nogil=True, error_model="numpy")
def rays_to_kernel(c: F32, pos: F32, idx: I64) -> F32:  # pragma: no cover - compiled
    """Rays (origin c, direction pos[idx] − c): the target at t = 1."""
    out = np.empty((idx.shape[0], 6), np.float32)
    for i in range(idx.shape[0]):
        k = idx[i]
        for j in range(3):
            out[i, j] = c[j]
            out[i, 3 + j] = pos[k, j] - c[j]
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def wo_kernel(idx: I64, pos: F32, frames: F32, c: F32
               ) -> tuple[F32, F32]:  # pragma: no cover - compiled
    """Unit direction to the camera in the local frame of texels ``idx``, and the distance."""
    n = idx.shape[0]
    wo = np.empty((n, 3), np.float32)
    dist = np.empty(n, np.float32)
    for i in range(n):
        k = idx[i]
        d0, d1, d2 = c[0] - pos[k, 0], c[1] - pos[k, 1], c[2] - pos[k, 2]
        dd = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        dist[i] = dd
        d0, d1, d2 = d0 / dd, d1 / dd, d2 / dd
        for r in range(3):
            wo[i, r] = frames[k, r, 0] * d0 + frames[k, r, 1] * d1 + frames[k, r, 2] * d2
    return wo, dist


@numba.njit(cache=True, nogil=True, error_model="numpy")
def pixel_rays_kernel(c: F32, cam_rays: F32, rot: F32, width: int, y0: int, y1: int,
                       x0: int, x1: int) -> tuple[F32, F32, I64]:  # pragma: no cover
    """World directions of every pixel ray (``cam_rays @ rot``), and the rays (origin c)
    and flat indices of the pixels of rows y0..y1 − 1, columns x0..x1 − 1."""
    n = cam_rays.shape[0]
    dirs = np.empty((n, 3), np.float32)
    for i in range(n):
        a0, a1, a2 = cam_rays[i, 0], cam_rays[i, 1], cam_rays[i, 2]
        for j in range(3):
            dirs[i, j] = a0 * rot[0, j] + a1 * rot[1, j] + a2 * rot[2, j]
    m = max(0, y1 - y0) * max(0, x1 - x0)
    rays = np.empty((m, 6), np.float32)
    pix = np.empty(m, np.int64)
    q = 0
    for yy in range(y0, y1):
        for xx in range(x0, x1):
            p = yy * width + xx
            pix[q] = p
            for j in range(3):
                rays[q, j] = c[j]
                rays[q, 3 + j] = dirs[p, j]
            q += 1
    return dirs, rays, pix


@numba.njit(cache=True, nogil=True, error_model="numpy")
def mixed_kernel(idx: I64, pos: F32, frames: F32, c: F32, taps: I64, tap_w: F32, dirs: F32,
                  depth: F32, side: F32, dist: F32, f: np.float32
                  ) -> NDArray[np.bool_]:  # pragma: no cover - compiled
    """Whether a bilinear tap (weight > 0) of texel ``idx[i]`` sees, per the depth map,
    something other than the texel's tangent plane (within a tolerance)."""
    n = idx.shape[0]
    out = np.zeros(n, np.bool_)
    for i in range(n):
        k = idx[i]
        n0, n1, n2 = frames[k, 2, 0], frames[k, 2, 1], frames[k, 2, 2]
        plane = n0 * (pos[k, 0] - c[0]) + n1 * (pos[k, 1] - c[1]) + n2 * (pos[k, 2] - c[2])
        tol = np.float32(2.0) * max(side[k], dist[i] / f) + np.float32(1e-3) * dist[i]
        for j in range(4):
            if not tap_w[i, j] > 0:
                continue
            p = taps[i, j]
            denom = n0 * dirs[p, 0] + n1 * dirs[p, 1] + n2 * dirs[p, 2]
            off = abs(depth[p] - plane / denom) if denom != 0 else np.inf
            if not off <= tol:
                out[i] = True
                break
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def footprint_csr_kernel(taps: I64, tap_w: F32, has: NDArray[np.bool_], f_owner: I64,
                          f_pix: I64) -> tuple[I64, F32, I64, I64]:  # pragma: no cover
    """Sub-reads grouped by texel (a counting sort): texel i keeps its bilinear row unless
    ``has[i]``, then its footprint pixels (weight 1 on the first tap) in the given order.
    Returns taps, weights, owner and the per-texel counts."""
    k = has.shape[0]
    nsub = np.zeros(k, np.int64)
    for i in range(k):
        if not has[i]:
            nsub[i] = 1
    for q in range(f_owner.shape[0]):
        nsub[f_owner[q]] += 1
    start = np.zeros(k + 1, np.int64)
    for i in range(k):
        start[i + 1] = start[i] + nsub[i]
    m = start[k]
    out_t = np.empty((m, 4), np.int64)
    out_w = np.zeros((m, 4), np.float32)
    owner = np.empty(m, np.int64)
    fill = start[:k].copy()
    for i in range(k):
        if not has[i]:
            r = fill[i]
            for j in range(4):
                out_t[r, j] = taps[i, j]
                out_w[r, j] = tap_w[i, j]
            owner[r] = i
            fill[i] += 1
    for q in range(f_owner.shape[0]):
        i = f_owner[q]
        r = fill[i]
        for j in range(4):
            out_t[r, j] = f_pix[q]
        out_w[r, 0] = 1.0
        owner[r] = i
        fill[i] += 1
    return out_t, out_w, owner, nsub


@numba.njit(cache=True, nogil=True, error_model="numpy")
def local_dirs_kernel(targets: F32, pos: F32, frames: F32, lo: int, hi: int
                       ) -> F32:  # pragma: no cover - compiled
    """(V, hi − lo, 3): unit direction from texel lo + i to ``targets[v]``, local frame."""
    nv = targets.shape[0]
    out = np.empty((nv, hi - lo, 3), np.float32)
    for v in range(nv):
        for i in range(hi - lo):
            k = lo + i
            d0 = targets[v, 0] - pos[k, 0]
            d1 = targets[v, 1] - pos[k, 1]
            d2 = targets[v, 2] - pos[k, 2]
            dd = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            d0, d1, d2 = d0 / dd, d1 / dd, d2 / dd
            for r in range(3):
                out[v, i, r] = frames[k, r, 0] * d0 + frames[k, r, 1] * d1 + frames[k, r, 2] * d2
    return out
