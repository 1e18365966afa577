"""Fused numba kernels of the SSF passes (the ``"numba"`` backend of ``kernels``).

A pass runs block by block (``block_size`` samples) in three steps:

1. ``direction_terms`` (numba): the arguments of the inverse trigonometric
   functions of ``angles.half_difference`` (and ``cos θi``), in the dtype of
   ``wi``/``wo`` and with the same operations in the same order, so they are
   the same floats;
2. numpy's ``arccos``/``arctan2`` on those rows (``kernels``): numpy's SIMD
   implementations are 10–30× faster than the scalar libm calls numba makes,
   and they are the ones the numpy reference uses, so the angles are
   bit-identical across backends;
3. ``angular_accumulate`` / ``spatial_accumulate`` (numba): per sample the
   2-tap knot indices and weights of every axis (``Axis.taps``, same dtype and
   operations), the factor values and the contribution to the normal equations,
   accumulated in float64 in registers and small per-thread arrays. Nothing of
   size n × C is materialised; scratch is O(block) plus O(C²·K_d) per part.

What differs from the numpy reference is floating-point summation order only:
the angular Gram of a sample is ``w q qᵀ ∘ (S_t S_tᵀ)`` (``S_t S_tᵀ`` once per
run of equal texels) instead of a BLAS ``YᵀY`` over its rows, and ``kernels``
sums a chunk in ``PARTS`` contiguous parts (run on worker threads; the kernels
are serial and release the GIL), merged in a fixed order, so the result does
not depend on the number of threads.

Axes are passed as arrays: ``kinds`` (0 sqrt, 1 linear, 2 periodic), ``consts``
(clip bound, multiplier, post-factor, in the dtype of the angles) and
``knots``; factors as one (D, K_max, C) array.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from fitting.ssf.angles import Axis

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
FArr = NDArray[np.floating]

#: contiguous parts of a chunk (samples, or whole texels for the spatial pass):
#: fixed, so the summation order (hence the result) does not depend on the threads
PARTS = 16
#: rows of ``direction_terms``: clip(hz), clip(cos θd), dy, dx, sin φh, cos φh, cos θi
TERMS = 7
_WARP = {"sqrt": 0, "linear": 1, "periodic": 2}


def axis_arrays(axes: tuple[Axis, ...], dtype: np.dtype[np.floating]) -> tuple[I64, FArr, I64]:
    """``kinds``, ``consts`` (D, 3) and ``knots`` of the axes.

    ``consts`` holds the Python floats ``Axis.warped`` uses (``hi`` and ``1/hi``,
    ``(K−1)/hi`` or ``K/hi``, and ``K−1``) cast to the angles' dtype, exactly
    as numpy casts them, so the warped coordinate is the same float.
    """
    kinds = np.array([_WARP[ax.warp] for ax in axes], dtype=np.int64)
    consts = np.zeros((len(axes), 3), dtype=dtype)
    for d, ax in enumerate(axes):
        k = ax.knots
        if ax.warp == "sqrt":
            consts[d] = (ax.hi, 1.0 / ax.hi, k - 1)
        elif ax.warp == "linear":
            consts[d] = (ax.hi, (k - 1) / ax.hi, 1)
        else:
            consts[d] = (ax.hi, k / ax.hi, 1)
    knots = np.array([ax.knots for ax in axes], dtype=np.int64)
    return kinds, consts, knots


def scalars(dtype: np.dtype[np.floating]) -> FArr:
    """Constants of ``half_difference`` in the dtype it computes in."""
    return np.array([1e-30, 1e-6, 1.0, 0.0, -1.0, np.pi, 2 * np.pi], dtype=dtype)


def pack_factors(factors: tuple[F64, ...]) -> F64:
    """Factors as one (D, K_max, C) array: the C values of a knot are contiguous."""
    c = factors[0].shape[0]
    out = np.zeros((len(factors), max(f.shape[1] for f in factors), c))
    for d, f in enumerate(factors):
        out[d, : f.shape[1], :] = f.T
    return out


@numba.njit(cache=True, fastmath=False, nogil=True)
def direction_terms(
    wi: FArr, wo: FArr, order: I64, start: int, stop: int, cst: FArr, out: FArr
) -> None:
    """``out[:, j]`` for sample ``order[start + j]`` (``start + j`` when ``order`` is empty).

    ``half_difference`` up to its ``arccos``/``arctan2`` calls, one sample at a
    time, in the dtype of ``wi`` (``cst`` from ``scalars``).
    """
    indirect = order.shape[0] > 0
    eps, flat_r, one, zero, m_one = cst[0], cst[1], cst[2], cst[3], cst[4]
    for j in range(stop - start):
        s = order[start + j] if indirect else start + j
        ix = wi[s, 0]
        iy = wi[s, 1]
        iz = wi[s, 2]
        hx = ix + wo[s, 0]
        hy = iy + wo[s, 1]
        hz = iz + wo[s, 2]
        rxy2 = hx * hx + hy * hy
        inv = one / np.sqrt(max(rxy2 + hz * hz, eps))
        hx = hx * inv
        hy = hy * inv
        hz = hz * inv
        r = np.sqrt(rxy2) * inv
        if r < flat_r:
            cx = one
            sy = zero
        else:
            cx = hx / r
            sy = hy / r
        cos_d = ix * hx + iy * hy + iz * hz
        out[0, j] = min(max(hz, m_one), one)
        out[1, j] = min(max(cos_d, m_one), one)
        out[2, j] = hz * (cx * ix + sy * iy) - r * iz  # dx
        out[3, j] = cx * iy - sy * ix  # dy
        out[4, j] = sy
        out[5, j] = cx
        out[6, j] = max(iz, zero)


@numba.njit(cache=True, fastmath=False, nogil=True, inline="always")
def _taps(
    ang: FArr,
    j: int,
    cst: FArr,
    kinds: I64,
    consts: FArr,
    knots: I64,
    lo: I64,
    hi: I64,
    alpha: F64,
) -> None:
    """``Axis.taps`` of block sample ``j`` on every axis into ``lo``/``hi``/``alpha``.

    ``ang`` rows 0, 1 are θh, θd; rows 2, 4 are the ``arctan2`` of φd, φh,
    folded here as ``np.mod`` folds them.
    """
    zero, pi, two_pi = cst[3], cst[5], cst[6]
    for d in range(kinds.shape[0]):
        if d < 2:
            a = ang[d, j]
        elif d == 2:  # np.mod(atan2, π), atan2 in [−π, π]
            a = ang[2, j]
            if a >= pi or a <= -pi:
                a = zero
            elif a < zero:
                a = a + pi
        else:  # np.mod(atan2, 2π)
            a = ang[4, j]
            if a < zero:
                a = a + two_pi
        kind = kinds[d]
        k = knots[d]
        if kind == 0:
            u = np.sqrt(min(max(a, zero), consts[d, 0]) * consts[d, 1]) * consts[d, 2]
        elif kind == 1:
            u = min(max(a, zero), consts[d, 0]) * consts[d, 1]
        else:
            u = a * consts[d, 1]
        fl = np.floor(u)
        al = np.float64(u - fl)
        i = int(fl)
        if kind == 2:
            if i >= k:  # 0 <= u <= K: one subtraction is ``i % K``
                i -= k
            if i < 0 or i >= k:  # not reached for finite angles
                i = i % k
            lo[d] = i
            hi[d] = 0 if i + 1 == k else i + 1
        else:
            if i > k - 2:
                i = k - 2
                al = np.float64(1.0)
            lo[d] = i
            hi[d] = i + 1
        alpha[d] = al


@numba.njit(cache=True, fastmath=False, nogil=True)
def angular_accumulate(
    ang: FArr,
    start: int,
    texel: I64,
    value: FArr,
    weight: FArr,
    coefficients: F64,
    factors: F64,
    cst: FArr,
    kinds: I64,
    consts: FArr,
    knots: I64,
    d: int,
    acc_a: F64,
    acc_b: F64,
) -> None:
    """Add samples ``start .. start + ang.shape[1]`` to the interval blocks of dimension ``d``.

    ``acc_a`` (intervals, 2C, 2C), ``acc_b`` (intervals, 2C):
    the upper-left, upper-right and lower-right C × C blocks
    ``Σ (1−α)² M``, ``Σ α(1−α) M``, ``Σ α² M`` with ``M = q qᵀ ∘ S_t S_tᵀ``,
    ``q = √w cos θi Π_{d'≠d} F_{d'}``; the lower-left block is left alone.
    """
    nb = ang.shape[1]
    c = coefficients.shape[1]
    nd = kinds.shape[0]
    lo = np.empty(nd, dtype=np.int64)
    hi = np.empty(nd, dtype=np.int64)
    alpha = np.empty(nd)
    q = np.empty(c)
    m = np.empty(c)
    st = np.empty((c, 3))
    gram = np.empty((c, c))
    last = -1
    for j in range(nb):
        s = start + j
        t = texel[s]
        if t != last:  # S_t S_tᵀ, once per run of equal texels
            for i in range(c):
                for k in range(3):
                    st[i, k] = coefficients[t, i, k]
            for i in range(c):
                for k in range(c):
                    gram[i, k] = st[i, 0] * st[k, 0] + st[i, 1] * st[k, 1] + st[i, 2] * st[k, 2]
            last = t
        _taps(ang, j, cst, kinds, consts, knots, lo, hi, alpha)
        sw = np.sqrt(np.float64(weight[s]))
        scale = sw * np.float64(ang[6, j])
        for i in range(c):
            q[i] = 1.0
        for dd in range(nd):
            if dd != d:
                jl = lo[dd]
                jh = hi[dd]
                ad = alpha[dd]
                for i in range(c):
                    f_lo = factors[dd, jl, i]
                    q[i] *= f_lo + ad * (factors[dd, jh, i] - f_lo)
        for i in range(c):
            q[i] *= scale
        j0 = lo[d]
        al = alpha[d]
        be = 1.0 - al
        w0 = be * be
        w1 = al * be
        w2 = al * al
        v0 = np.float64(value[s, 0]) * sw
        v1 = np.float64(value[s, 1]) * sw
        v2 = np.float64(value[s, 2]) * sw
        for i in range(c):
            qi = q[i]
            r = qi * (st[i, 0] * v0 + st[i, 1] * v1 + st[i, 2] * v2)
            acc_b[j0, i] += be * r
            acc_b[j0, c + i] += al * r
            for k in range(c):
                m[k] = qi * q[k] * gram[i, k]
            for k in range(c):
                acc_a[j0, i, k] += w0 * m[k]
            for k in range(c):
                acc_a[j0, i, c + k] += w1 * m[k]
            for k in range(c):
                acc_a[j0, c + i, c + k] += w2 * m[k]


@numba.njit(cache=True, fastmath=False, nogil=True)
def spatial_accumulate(
    ang: FArr,
    start: int,
    value: FArr,
    weight: FArr,
    order: I64,
    bounds: I64,
    g0: int,
    g1: int,
    factors: F64,
    cst: FArr,
    kinds: I64,
    consts: FArr,
    knots: I64,
    gram: F64,
    rhs: F64,
) -> None:
    """Add the block's samples to ``H_t`` (``gram``) and ``r_t`` (``rhs``) of segments ``g0 .. g1−1``.

    Segment ``g`` holds the samples at sorted positions ``bounds[g] ..
    bounds[g+1]−1`` (sample ``order[pos]``, or ``pos`` when ``order`` is
    empty); the block covers positions ``start .. start + ang.shape[1] − 1``.
    Segments are independent, so any split over threads gives the same sums.
    """
    stop = start + ang.shape[1]
    c = factors.shape[2]
    nd = kinds.shape[0]
    indirect = order.shape[0] > 0
    lo = np.empty(nd, dtype=np.int64)
    hi = np.empty(nd, dtype=np.int64)
    alpha = np.empty(nd)
    phi = np.empty(c)
    pc = np.empty(c)
    for g in range(g0, g1):
        for pos in range(max(bounds[g], start), min(bounds[g + 1], stop)):
            s = order[pos] if indirect else pos
            j = pos - start
            _taps(ang, j, cst, kinds, consts, knots, lo, hi, alpha)
            jl = lo[0]
            jh = hi[0]
            ad = alpha[0]
            for i in range(c):
                f_lo = factors[0, jl, i]
                phi[i] = f_lo + ad * (factors[0, jh, i] - f_lo)
            for dd in range(1, nd):
                jl = lo[dd]
                jh = hi[dd]
                ad = alpha[dd]
                for i in range(c):
                    f_lo = factors[dd, jl, i]
                    phi[i] *= f_lo + ad * (factors[dd, jh, i] - f_lo)
            cos_i = np.float64(ang[6, j])
            wc = np.float64(weight[s]) * cos_i
            v0 = np.float64(value[s, 0])
            v1 = np.float64(value[s, 1])
            v2 = np.float64(value[s, 2])
            for i in range(c):
                pc[i] = phi[i] * cos_i
            for i in range(c):
                a = phi[i] * wc
                rhs[g, i, 0] += a * v0
                rhs[g, i, 1] += a * v1
                rhs[g, i, 2] += a * v2
                for k in range(c):
                    gram[g, i, k] += a * pc[k]
