"""Fused numba kernels of the SSF passes (the ``"numba"`` backend of ``kernels``).

The knot taps of a sample (per axis the interval index ``lo`` and weight
``α``, and ``cos θi``) do not change during a fit. They are computed block by
block (``block_size`` samples) in three steps:

1. ``direction_terms`` (numba): the arguments of the inverse trigonometric
   functions of ``angles.half_difference`` (and ``cos θi``), in the dtype of
   ``wi``/``wo`` and with the same operations in the same order, so they are
   the same floats;
2. numpy's ``arccos``/``arctan2`` on those rows (``kernels``): numpy's SIMD
   implementations are 10–30× faster than the scalar libm calls numba makes,
   and they are the ones the numpy reference uses, so the angles are
   bit-identical across backends;
3. ``sample_taps`` (numba): ``Axis.taps``, same dtype and operations, strict
   IEEE, one vectorised loop per axis, into a structure of arrays
   (``TAP_INDEX`` = uint16 ``lo``, ``α`` and ``cos θi`` in the angles' dtype;
   ``hi`` is implied) — for the whole chunk once per fit when the fit's tap
   cache holds it (``kernels.tap_cache``), else per block in every pass.

A pass then runs ``angular_accumulate`` / ``spatial_accumulate`` (numba) on
the taps, per sub-block of ``SUB`` samples: per sample the factor values (from
``pack_factors``' per-interval value and difference), written as rows (sample
index contiguous; for the angular pass in the order of a counting sort by
interval); then, per interval (angular) or texel (spatial) and per matrix
entry, sums over its samples, which LLVM vectorises (``_interval_sums``,
``_segment_sums``). Scratch is O(SUB · C) per part (``scratch``, ≈ 1.1 MB at
C = 8), allocated by numpy; nothing of size n × C is materialised.

Performance notes (measured, see ``bench/README-ssf.md``): numba bumps
reference counts when a kernel passes a local array to a helper inside the
hot loop (helpers there return scalars, e.g. ``_terms``); a loop over indices that
may be negative, or over a row of a 2-D slice, compiles to gathers (loops run
from 0 over 1-D row slices); rows a multiple of 4 KiB apart share L1 sets
(``ROW`` pads them); numba's default (Python) error model puts a
zero-division check on every ``/``, which keeps a loop scalar:
``direction_terms`` uses ``error_model="numpy"`` (IEEE inf/nan, same
floats) and vectorises (≈ 1.6 against 8 ns/sample). The sums use
``fastmath={"reassoc", "contract"}`` (vectorised reductions, FMAs); the taps
do not. ``solve_texels`` is the spatial update's batched C × C solve
(≈ 0.2 µs per texel against ≈ 1 µs in ``np.linalg.solve``'s per-matrix
overhead).

What differs from the numpy reference is floating-point summation order and
rounding only (FMAs, vectorised partial sums): the angular Gram of an interval
is ``Σ w_a Σ_k P_k P_kᵀ`` with ``P_k = q ∘ S_t[:, k]`` (so per sample
``q qᵀ ∘ S_t S_tᵀ``) instead of a BLAS ``YᵀY`` over its rows, and ``kernels``
sums a chunk in ``PARTS`` contiguous parts (run on worker threads; the kernels
are serial and release the GIL), merged in a fixed order, so the result does
not depend on the number of threads.

Axes are passed as arrays: ``kinds`` (0 sqrt, 1 linear, 2 periodic), ``consts``
(clip bound, multiplier, post-factor, in the dtype of the angles) and
``knots``; factors as one (D, K_max, 2, C) array (``pack_factors``).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from fitting.ssf.angles import MAX_KNOTS, Axis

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
    """Factors as one (D, K_max, 2, C) array of the knot intervals: ``[d, j, 0]`` the C
    values at knot ``j``, ``[d, j, 1]`` the C differences to the next knot (``j + 1``,
    or knot 0 after the last one: the wrap of a periodic axis; unused on the others).

    The value at a tap ``(lo, α)`` is ``[d, lo, 0] + α [d, lo, 1]``: the ``f_lo + α
    (f_hi − f_lo)`` of the numpy reference (same floats: the difference is the same
    subtraction), from 2C contiguous values instead of two rows.
    """
    c = factors[0].shape[0]
    out = np.zeros((len(factors), max(f.shape[1] for f in factors), 2, c))
    for d, f in enumerate(factors):
        k = f.shape[1]
        ft = f.T
        out[d, :k, 0, :] = ft
        out[d, :k, 1, :] = ft[np.r_[1:k, 0]] - ft
    return out


@numba.njit(cache=True, fastmath=False, nogil=True, inline="always", error_model="numpy")
def _terms(
    ix: float, iy: float, iz: float, ox: float, oy: float, oz: float, cst: FArr
) -> tuple[float, float, float, float, float, float, float]:
    """``direction_terms`` of one sample (scalars: inlined into both of its loops)."""
    eps, flat_r, one, zero, m_one = cst[0], cst[1], cst[2], cst[3], cst[4]
    hx = ix + ox
    hy = iy + oy
    hz = iz + oz
    rxy2 = hx * hx + hy * hy
    inv = one / np.sqrt(max(rxy2 + hz * hz, eps))
    hx = hx * inv
    hy = hy * inv
    hz = hz * inv
    r = np.sqrt(rxy2) * inv
    flat = r < flat_r
    cx = one if flat else hx / r
    sy = zero if flat else hy / r
    cos_d = ix * hx + iy * hy + iz * hz
    return (
        min(max(hz, m_one), one),
        min(max(cos_d, m_one), one),
        hz * (cx * ix + sy * iy) - r * iz,  # dx
        cx * iy - sy * ix,  # dy
        sy,
        cx,
        max(iz, zero),
    )


@numba.njit(cache=True, fastmath=False, nogil=True, error_model="numpy")
def direction_terms(
    wi: FArr, wo: FArr, order: I64, start: int, stop: int, cst: FArr, out: FArr
) -> None:
    """``out[:, j]`` for sample ``order[start + j]`` (``start + j`` when ``order`` is empty).

    ``half_difference`` up to its ``arccos``/``arctan2`` calls, one sample at a
    time, in the dtype of ``wi`` (``cst`` from ``scalars``). Strict IEEE; the
    direct case is a loop of its own over row slices, which LLVM vectorises
    (branch-free body; a loop-invariant test inside it kept it scalar: 8 ns/sample).
    """
    n = stop - start
    o0 = out[0]
    o1 = out[1]
    o2 = out[2]
    o3 = out[3]
    o4 = out[4]
    o5 = out[5]
    o6 = out[6]
    if order.shape[0] > 0:
        for j in range(n):
            s = order[start + j]
            t = _terms(wi[s, 0], wi[s, 1], wi[s, 2], wo[s, 0], wo[s, 1], wo[s, 2], cst)
            o0[j], o1[j], o2[j], o3[j], o4[j], o5[j], o6[j] = t
    else:
        a = wi.reshape(-1)[3 * start : 3 * stop]
        b = wo.reshape(-1)[3 * start : 3 * stop]
        for j in range(n):
            t = _terms(a[3 * j], a[3 * j + 1], a[3 * j + 2], b[3 * j], b[3 * j + 1], b[3 * j + 2], cst)
            o0[j], o1[j], o2[j], o3[j], o4[j], o5[j], o6[j] = t


#: dtype of the stored knot interval index ``lo`` (``hi`` is ``lo + 1``, or 0 past the
#: last knot of a periodic axis, so it is not stored)
TAP_INDEX = np.uint16
assert int(np.iinfo(TAP_INDEX).max) >= MAX_KNOTS  # make_axes refuses more knots


@numba.njit(cache=True, fastmath=False, nogil=True)
def sample_taps(
    ang: FArr,
    nb: int,
    cst: FArr,
    kinds: I64,
    consts: FArr,
    knots: I64,
    lo: NDArray[np.uint16],
    alpha: FArr,
    cos_i: FArr,
    o0: int,
) -> None:
    """``Axis.taps`` of the ``nb`` samples of ``ang`` (``angles``) into ``lo[d, o0 + j]``,
    ``alpha[d, o0 + j]`` (every axis ``d``) and ``cos θi`` into ``cos_i[o0 + j]``.

    Structure of arrays: per axis a ``TAP_INDEX`` row of interval indices and a row of
    weights in the angles' dtype (so, as in ``Axis.taps``, the float32 weight of float32
    directions: the same floats the numpy reference uses). Strict IEEE arithmetic (no
    fast-math), the same float operations as ``Axis.taps`` (and the fold of ``np.mod``),
    so the knot indices and weights are those of the numpy reference. One branch-free
    loop per axis, which LLVM vectorises; a periodic index outside ``0 .. K−1`` after one
    subtraction (non-finite angles only) is clamped instead of taken mod K.
    """
    zero, pi, two_pi = cst[3], cst[5], cst[6]
    one = 1.0
    c6 = ang[6, :nb]
    cd = cos_i[o0 : o0 + nb]
    for j in range(nb):
        cd[j] = c6[j]
    for d in range(kinds.shape[0]):
        kind = kinds[d]
        k = knots[d]
        top = k - 2
        c0 = consts[d, 0]
        c1 = consts[d, 1]
        c2 = consts[d, 2]
        lo_d = lo[d, o0 : o0 + nb]
        al_d = alpha[d, o0 : o0 + nb]
        if kind == 0:
            a_d = ang[d, :nb]
            for j in range(nb):
                u = np.sqrt(min(max(a_d[j], zero), c0) * c1) * c2
                fl = np.floor(u)
                i = int(fl)
                al = u - fl
                over = i > top
                lo_d[j] = top if over else i
                al_d[j] = one if over else al
        elif kind == 1:
            a_d = ang[d, :nb]
            for j in range(nb):
                u = min(max(a_d[j], zero), c0) * c1
                fl = np.floor(u)
                i = int(fl)
                al = u - fl
                over = i > top
                lo_d[j] = top if over else i
                al_d[j] = one if over else al
        else:
            a_d = ang[2 if d == 2 else 4, :nb]
            half = d == 2  # φd: np.mod(atan2, π); φh: np.mod(atan2, 2π)
            for j in range(nb):
                a = a_d[j]
                if half:
                    a = zero if (a >= pi or a <= -pi) else (a + pi if a < zero else a)
                else:
                    a = a + two_pi if a < zero else a
                u = a * c1
                fl = np.floor(u)
                i = int(fl)
                al = u - fl
                i = i - k if i >= k else i  # 0 <= u <= K: one subtraction is ``i % K``
                i = min(max(i, 0), k - 1)
                lo_d[j] = i
                al_d[j] = al


#: samples per sub-block of the accumulate kernels: their rows (≈ 4·C + 8
#: float64 per sample, 1.3 MB at C = 8) stay in the L2 cache
SUB = 4096
#: row stride of the scratch rows, in float64: not a multiple of 4 KiB (rows
#: SUB apart would share L1 sets and 4K-alias: ~4× slower), 5 lines apart
ROW = SUB + 40
#: fast-math of the accumulate kernels: reassociation lets LLVM vectorise the
#: sums over samples, contraction gives FMAs. Only summation order and
#: rounding change (taps come from the strict ``block_taps``).
_FAST = {"reassoc", "contract"}


Scratch = tuple[FArr, I64, I64, I64]
#: dtype of the angular pass's rows (the per-sample products ``P_k = q ∘ S_t[:, k]`` and
#: interval weights; ``_interval_sums`` sums them in float64). float32 rows were measured
#: (bench/README-ssf.md): ≈ 4–5 ns/sample/pass faster, held-out SER within 3e-7, but the
#: rounding lifts the systems' near-null directions (≈ 1e−8 relative) above the angular
#: solve's 1e−10 ridge, so a fit then depends on the sample order at ≈ 1e−6
#: (``test_invariant_to_sample_order``): the rows stay float64. The kernels are generic in it.
ANGULAR_ROWS = np.float64


def scratch(c: int, n_intervals: int, dtype: type = np.float64) -> Scratch:
    """Scratch of one call of an accumulate kernel: O(``SUB`` · C), C-contiguous.

    ``rows`` (3C + 8, ROW) of ``dtype``, ``pos`` (SUB,), ``offs``, ``nxt``
    (intervals + 2,) int64.
    """
    return (
        np.empty((3 * c + 8, ROW), dtype=dtype),
        np.empty(SUB, dtype=np.int64),
        np.empty(n_intervals + 2, dtype=np.int64),
        np.empty(n_intervals + 2, dtype=np.int64),
    )


@numba.njit(cache=True, fastmath=_FAST, nogil=True)
def angular_accumulate(
    lo: NDArray[np.uint16],
    alpha: FArr,
    cos_i: FArr,
    tap0: int,
    start: int,
    nb: int,
    texel: I64,
    value: FArr,
    weight: FArr,
    coefficients: F64,
    factors: F64,
    d: int,
    acc_a: F64,
    acc_b: F64,
    scratch: Scratch,
) -> None:
    """Add samples ``start .. start + nb − 1`` to the interval blocks of dimension ``d``.

    The taps of sample ``s`` are ``lo[:, s − tap0]``, ``alpha[:, s − tap0]`` and
    ``cos_i[s − tap0]`` (``sample_taps``; ``hi`` is ``lo + 1``, 0 past the last
    knot of a periodic axis). ``acc_a`` (intervals, 2C, 2C), ``acc_b``
    (intervals, 2C): the upper-left,
    upper-right and lower-right C × C blocks ``Σ (1−α)² M``, ``Σ α(1−α) M``,
    ``Σ α² M`` with ``M = q qᵀ ∘ S_t S_tᵀ``, ``q = √w cos θi Π_{d'≠d} F_{d'}``
    (all three symmetric, filled in full); the lower-left block is left alone.

    Per sub-block of ``SUB`` samples: a stable
    counting sort of the samples by interval; per sample, its ``acc_b`` terms
    and the rows ``P_k = q ∘ S_t[:, k]`` (k = 0..2, so ``M = Σ_k P_k P_kᵀ``)
    and weights, written at its sorted position; then per interval and entry
    ``(i, k ≥ i)`` three sums
    over its samples, ``Σ w_a (P_0i P_0k + P_1i P_1k + P_2i P_2k)``, which
    LLVM vectorises over the samples (loops from 0 over contiguous views, so
    no negative-index wraparound gets in the way). ``scratch``: see ``scratch``.
    """
    c = coefficients.shape[1]
    nd = factors.shape[0]
    ni = acc_a.shape[0]
    rows, pos, offs, nxt = scratch
    q = np.empty(c)
    st = np.empty((c, 3))
    for s0 in range(0, nb, SUB):
        m = min(nb, s0 + SUB) - s0
        t0 = start + s0 - tap0
        lo_d = lo[d, t0 : t0 + m]
        for g in range(ni + 1):
            offs[g] = 0
        for j in range(m):
            offs[int(lo_d[j]) + 1] += 1
        for g in range(ni):
            offs[g + 1] += offs[g]
        for g in range(ni):
            nxt[g] = offs[g]
        for j in range(m):  # pos[j]: sample j's row among the rows sorted by interval
            g = int(lo_d[j])
            pos[j] = nxt[g]
            nxt[g] += 1
        last = -1
        for j in range(m):
            s = start + s0 + j
            ts = t0 + j
            t = texel[s]
            if t != last:
                for i in range(c):
                    for k in range(3):
                        st[i, k] = coefficients[t, i, k]
                last = t
            sw = np.sqrt(np.float64(weight[s]))
            scale = sw * np.float64(cos_i[ts])
            for i in range(c):
                q[i] = scale
            for dd in range(nd):
                if dd != d:
                    jl = np.int64(lo[dd, ts])
                    ad = np.float64(alpha[dd, ts])
                    for i in range(c):
                        q[i] *= factors[dd, jl, 0, i] + ad * factors[dd, jl, 1, i]
            v0 = np.float64(value[s, 0]) * sw
            v1 = np.float64(value[s, 1]) * sw
            v2 = np.float64(value[s, 2]) * sw
            al = np.float64(alpha[d, ts])
            be = 1.0 - al
            p = pos[j]
            j0 = np.int64(lo_d[j])
            rows[0, p] = be * be
            rows[1, p] = al * be
            rows[2, p] = al * al
            for i in range(c):
                qi = q[i]
                rows[3 + i, p] = qi * st[i, 0]
                rows[3 + c + i, p] = qi * st[i, 1]
                rows[3 + 2 * c + i, p] = qi * st[i, 2]
                r = qi * (st[i, 0] * v0 + st[i, 1] * v1 + st[i, 2] * v2)
                acc_b[j0, i] += be * r
                acc_b[j0, c + i] += al * r
        for g in range(ni):
            b0 = offs[g]
            b1 = offs[g + 1]
            if b1 > b0:
                _interval_sums(rows, b0, b1, c, acc_a[g])


@numba.njit(cache=True, fastmath=_FAST, nogil=True)
def _interval_sums(rows: FArr, b0: int, b1: int, c: int, acc_a: F64) -> None:
    """Samples ``b0 .. b1−1`` of ``rows`` (one interval) into its block ``acc_a`` (2C, 2C).

    The products are in the rows' dtype (``ANGULAR_ROWS``), the sums in float64.

    Row slices ``rows[r, b0:b1]`` indexed from 0: unit-stride loads that LLVM
    vectorises (a 2-D slice, or indices from ``b0``, give gathers). Entries
    ``(i, k)``, ``(i, k + 1)`` share a loop (fewer loads per entry); the
    second is dropped when ``k + 1 = C``.
    """
    n = b1 - b0
    w0 = rows[0, b0:b1]
    w1 = rows[1, b0:b1]
    w2 = rows[2, b0:b1]
    for i in range(c):
        x0 = rows[3 + i, b0:b1]
        x1 = rows[3 + c + i, b0:b1]
        x2 = rows[3 + 2 * c + i, b0:b1]
        for k in range(i, c, 2):
            k2 = min(k + 1, c - 1)
            y0 = rows[3 + k, b0:b1]
            y1 = rows[3 + c + k, b0:b1]
            y2 = rows[3 + 2 * c + k, b0:b1]
            z0 = rows[3 + k2, b0:b1]
            z1 = rows[3 + c + k2, b0:b1]
            z2 = rows[3 + 2 * c + k2, b0:b1]
            a0 = 0.0  # float64 sums, whatever the rows' dtype
            a1 = 0.0
            a2 = 0.0
            e0 = 0.0
            e1 = 0.0
            e2 = 0.0
            for p in range(n):
                mm = x0[p] * y0[p] + x1[p] * y1[p] + x2[p] * y2[p]
                mz = x0[p] * z0[p] + x1[p] * z1[p] + x2[p] * z2[p]
                a0 += w0[p] * mm
                a1 += w1[p] * mm
                a2 += w2[p] * mm
                e0 += w0[p] * mz
                e1 += w1[p] * mz
                e2 += w2[p] * mz
            for kk, s0, s1, s2 in ((k, a0, a1, a2), (k + 1, e0, e1, e2)):
                if kk < c:
                    acc_a[i, kk] += s0
                    acc_a[i, c + kk] += s1
                    acc_a[c + i, c + kk] += s2
                    if kk != i:
                        acc_a[kk, i] += s0
                        acc_a[kk, c + i] += s1
                        acc_a[c + kk, c + i] += s2


@numba.njit(cache=True, fastmath=_FAST, nogil=True)
def _segment_sums(rows: FArr, b0: int, b1: int, c: int, gram: F64, rhs: F64) -> None:
    """Samples ``b0 .. b1−1`` of ``rows`` (w, v, ·, ``Z = cos θi Φ``; one texel) into ``gram`` (C, C), ``rhs`` (C, 3).

    Entries ``(i, k .. k + 3)`` of the upper triangle share a loop (then two,
    then one for the rest of the row): ``w Z_i`` once and one load per entry,
    where a loop per entry loaded ``w``, ``Z_i``, ``Z_k`` (the sums are
    load-bound).
    """
    n = b1 - b0
    w = rows[0, b0:b1]
    v0 = rows[1, b0:b1]
    v1 = rows[2, b0:b1]
    v2 = rows[3, b0:b1]
    for i in range(c):
        zi = rows[8 + i, b0:b1]
        r0 = 0.0
        r1 = 0.0
        r2 = 0.0
        for p in range(n):
            wz = w[p] * zi[p]
            r0 += wz * v0[p]
            r1 += wz * v1[p]
            r2 += wz * v2[p]
        rhs[i, 0] += r0
        rhs[i, 1] += r1
        rhs[i, 2] += r2
        k = i
        while c - k >= 4:
            za = rows[8 + k, b0:b1]
            zb = rows[9 + k, b0:b1]
            zc = rows[10 + k, b0:b1]
            zd = rows[11 + k, b0:b1]
            ha = 0.0
            hb = 0.0
            hc = 0.0
            hd = 0.0
            for p in range(n):
                wz = w[p] * zi[p]
                ha += wz * za[p]
                hb += wz * zb[p]
                hc += wz * zc[p]
                hd += wz * zd[p]
            _gram_add(gram, i, k, ha)
            _gram_add(gram, i, k + 1, hb)
            _gram_add(gram, i, k + 2, hc)
            _gram_add(gram, i, k + 3, hd)
            k += 4
        if c - k >= 2:
            za = rows[8 + k, b0:b1]
            zb = rows[9 + k, b0:b1]
            ha = 0.0
            hb = 0.0
            for p in range(n):
                wz = w[p] * zi[p]
                ha += wz * za[p]
                hb += wz * zb[p]
            _gram_add(gram, i, k, ha)
            _gram_add(gram, i, k + 1, hb)
            k += 2
        if k < c:
            za = rows[8 + k, b0:b1]
            ha = 0.0
            for p in range(n):
                ha += w[p] * zi[p] * za[p]
            _gram_add(gram, i, k, ha)


@numba.njit(cache=True, nogil=True, inline="always")
def _gram_add(gram: F64, i: int, k: int, h: float) -> None:
    """``gram[i, k] += h`` and its mirror ``gram[k, i]`` (k > i)."""
    gram[i, k] += h
    if k != i:
        gram[k, i] += h


@numba.njit(cache=True, fastmath=_FAST, nogil=True)
def spatial_accumulate(
    lo: NDArray[np.uint16],
    alpha: FArr,
    cos_i: FArr,
    tap_order: I64,
    tap0: int,
    start: int,
    nb: int,
    value: FArr,
    weight: FArr,
    order: I64,
    bounds: I64,
    g0: int,
    g1: int,
    factors: F64,
    gram: F64,
    rhs: F64,
    scratch: Scratch,
) -> None:
    """Add the samples at sorted positions ``start .. start + nb − 1`` to ``H_t``
    (``gram``) and ``r_t`` (``rhs``) of segments ``g0 .. g1−1``.

    Segment ``g`` holds the samples at sorted positions ``bounds[g] ..
    bounds[g+1]−1`` (sample ``order[pos]``, or ``pos`` when ``order`` is
    empty). The taps of position ``pos`` are at ``tap_order[pos]`` (the sample's
    own index: taps stored per sample), or ``pos − tap0`` when ``tap_order`` is
    empty (taps computed for these positions). Segments are independent, so any
    split over threads gives the same sums.

    Per sub-block of ``SUB`` samples: the rows
    ``w``, ``v`` and ``Z = cos θi Φ`` per sample, then per segment and entry
    ``(i, k ≥ i)`` the sum ``Σ w Z_i Z_k`` (and ``Σ w Z_i v``), vectorised
    over the samples. ``scratch``: see ``scratch``.
    """
    c = factors.shape[3]
    nd = factors.shape[0]
    indirect = order.shape[0] > 0
    by_sample = tap_order.shape[0] > 0
    rows = scratch[0]
    phi = np.empty(c)
    g = g0
    for s0 in range(0, nb, SUB):
        m = min(nb, s0 + SUB) - s0
        for j in range(m):
            p = start + s0 + j
            s = order[p] if indirect else p
            ts = tap_order[p] if by_sample else p - tap0
            cos_v = np.float64(cos_i[ts])
            for i in range(c):
                phi[i] = cos_v
            for dd in range(nd):
                jl = np.int64(lo[dd, ts])
                ad = np.float64(alpha[dd, ts])
                for i in range(c):
                    phi[i] *= factors[dd, jl, 0, i] + ad * factors[dd, jl, 1, i]
            rows[0, j] = np.float64(weight[s])
            rows[1, j] = np.float64(value[s, 0])
            rows[2, j] = np.float64(value[s, 1])
            rows[3, j] = np.float64(value[s, 2])
            for i in range(c):
                rows[8 + i, j] = phi[i]
        p_lo = start + s0
        p_hi = p_lo + m
        while g < g1 and bounds[g] < p_hi:
            b0 = max(bounds[g], p_lo) - p_lo
            b1 = min(bounds[g + 1], p_hi) - p_lo
            if b1 > b0:
                _segment_sums(rows, b0, b1, c, gram[g], rhs[g])
            if bounds[g + 1] > p_hi:
                break
            g += 1


@numba.njit(cache=True, fastmath=False, nogil=True, error_model="numpy")
def solve_texels(gram: F64, rhs: F64, ridge: float, rows: I64, out: F64) -> None:
    """``kernels.solve_texels`` into ``out[rows[u]]`` (u = 0 .. U−1): ``(H_u + ε_u I) S = r_u``.

    ``ε_u = ridge · trace(H_u) / C + 1e−30``; Gaussian elimination with
    partial pivoting (LAPACK ``gesv``'s algorithm, unblocked: C is small),
    strict IEEE. ``np.linalg.solve`` on a (U, C, C) stack costs ≈ 1 µs per
    texel in per-matrix overhead; this is ≈ 0.2 µs.
    """
    u = gram.shape[0]
    c = gram.shape[1]
    nr = rhs.shape[2]
    a = np.empty((c, c))
    b = np.empty((c, nr))
    for t in range(u):
        tr = 0.0
        for i in range(c):
            tr += gram[t, i, i]
        eps = ridge * tr / c + 1e-30
        for i in range(c):
            for k in range(c):
                a[i, k] = gram[t, i, k]
            a[i, i] += eps
            for k in range(nr):
                b[i, k] = rhs[t, i, k]
        for j in range(c):
            piv = j
            big = abs(a[j, j])
            for i in range(j + 1, c):
                if abs(a[i, j]) > big:
                    big = abs(a[i, j])
                    piv = i
            if piv != j:
                for k in range(c):
                    a[j, k], a[piv, k] = a[piv, k], a[j, k]
                for k in range(nr):
                    b[j, k], b[piv, k] = b[piv, k], b[j, k]
            inv = 1.0 / a[j, j]
            for i in range(j + 1, c):
                f = a[i, j] * inv
                a[i, j] = f
                for k in range(j + 1, c):
                    a[i, k] -= f * a[j, k]
                for k in range(nr):
                    b[i, k] -= f * b[j, k]
        o = out[rows[t]]
        for j in range(c - 1, -1, -1):
            for k in range(nr):
                x = b[j, k]
                for i in range(j + 1, c):
                    x -= a[j, i] * o[i, k]
                o[j, k] = x / a[j, j]
