"""Exact box-constrained least squares for three unknowns, batched (numba).

Per row ``t`` and channel ``k``: minimise ``const − 2 bᵀθ + θᵀAθ`` over ``lo ≤ θ ≤ hi``
(``A`` symmetric positive semi-definite, 3×3). The optimum of a convex quadratic over a
box has each coordinate at its lower bound, its upper bound, or free (stationary in the
free ones with the others fixed), so enumerating the 27 assignments, solving each free
sub-system in closed form, keeping the feasible candidates and taking the lowest
objective gives the exact solution. Infinite ``hi`` entries make it a plain NNLS.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@numba.njit(cache=True, nogil=True)
def _solve(m: F64, r: F64, free: NDArray[np.bool_], out: F64) -> bool:  # pragma: no cover
    """Solve the free block ``m[f, f] x = r[f]`` (sizes 0–3); False if singular. (No
    array is allocated here: it runs 27 times per row and channel.)"""
    n = int(free[0]) + int(free[1]) + int(free[2])
    scale = m[0, 0] + m[1, 1] + m[2, 2] + 1e-300
    eps = 1e-12
    if n == 0:
        return True
    if n == 1:
        i = 0 if free[0] else (1 if free[1] else 2)
        if m[i, i] <= eps * scale:
            return False
        out[i] = r[i] / m[i, i]
        return True
    if n == 2:
        i, j = (1, 2) if not free[0] else ((0, 2) if not free[1] else (0, 1))
        det = m[i, i] * m[j, j] - m[i, j] * m[i, j]
        if det <= eps * scale * scale:
            return False
        out[i] = (m[j, j] * r[i] - m[i, j] * r[j]) / det
        out[j] = (m[i, i] * r[j] - m[i, j] * r[i]) / det
        return True
    c00 = m[1, 1] * m[2, 2] - m[1, 2] * m[1, 2]
    c01 = m[0, 2] * m[1, 2] - m[0, 1] * m[2, 2]
    c02 = m[0, 1] * m[1, 2] - m[0, 2] * m[1, 1]
    c11 = m[0, 0] * m[2, 2] - m[0, 2] * m[0, 2]
    c12 = m[0, 2] * m[0, 1] - m[0, 0] * m[1, 2]
    c22 = m[0, 0] * m[1, 1] - m[0, 1] * m[0, 1]
    det = m[0, 0] * c00 + m[0, 1] * c01 + m[0, 2] * c02
    if det <= eps * scale * scale * scale:
        return False
    out[0] = (c00 * r[0] + c01 * r[1] + c02 * r[2]) / det
    out[1] = (c01 * r[0] + c11 * r[1] + c12 * r[2]) / det
    out[2] = (c02 * r[0] + c12 * r[1] + c22 * r[2]) / det
    return True


@numba.njit(cache=True, nogil=True)
def _inverses(m: F64, inv: F64, ok: NDArray[np.bool_]) -> None:  # pragma: no cover
    """For each free set (bit i of ``f`` set: unknown i free) the inverse of ``m[f, f]``,
    zero elsewhere, in ``inv[f]``; ``ok[f]`` False where that block is singular (as
    :func:`_solve` judges it). The inverse is applied by columns of unit right-hand sides
    through :func:`_solve`, so a solve here is the same arithmetic as one there."""
    free = np.empty(3, dtype=np.bool_)
    e = np.empty(3)
    col = np.empty(3)
    for f in range(8):
        for i in range(3):
            free[i] = (f >> i) & 1 == 1
        ok[f] = True
        for i in range(3):
            for j in range(3):
                inv[f, i, j] = 0.0
        for j in range(3):
            if not free[j]:
                continue
            for i in range(3):
                e[i] = 1.0 if i == j else 0.0
                col[i] = 0.0
            if not _solve(m, e, free, col):
                ok[f] = False
                break
            for i in range(3):
                if free[i]:
                    inv[f, i, j] = col[i]


@numba.njit(cache=True, nogil=True)
def _boxqp3(A: F64, b: F64, const: F64, lo: F64, hi: F64, theta: F64,
            obj: F64) -> None:  # pragma: no cover
    m = np.empty((3, 3))
    r = np.empty(3)
    x = np.empty(3)
    inv = np.empty((8, 3, 3))
    ok = np.empty(8, dtype=np.bool_)
    for t in range(A.shape[0]):
        m[0, 0], m[0, 1], m[0, 2] = A[t, 0], A[t, 1], A[t, 2]
        m[1, 1], m[1, 2], m[2, 2] = A[t, 3], A[t, 4], A[t, 5]
        m[1, 0], m[2, 0], m[2, 1] = m[0, 1], m[0, 2], m[1, 2]
        _inverses(m, inv, ok)  # once per row: shared by its channels and assignments
        for k in range(b.shape[2]):
            best = np.inf
            bx0, bx1, bx2 = 0.0, 0.0, 0.0
            for code in range(27):
                c = code
                feasible = True
                f = 0
                for i in range(3):
                    s = c % 3  # 0: at lo, 1: free, 2: at hi
                    c //= 3
                    if s == 1:
                        f |= 1 << i
                    elif s == 0:
                        x[i] = lo[t, i, k]
                    else:
                        x[i] = hi[t, i, k]
                        if not np.isfinite(x[i]):
                            feasible = False
                if not feasible or not ok[f]:
                    continue
                for i in range(3):  # rhs of the free block: b − A[:, fixed] x_fixed
                    if (f >> i) & 1:
                        acc = b[t, i, k]
                        for j in range(3):
                            if not (f >> j) & 1:
                                acc -= m[i, j] * x[j]
                        r[i] = acc
                    else:
                        r[i] = 0.0
                for i in range(3):
                    if (f >> i) & 1:
                        x[i] = inv[f, i, 0] * r[0] + inv[f, i, 1] * r[1] + inv[f, i, 2] * r[2]
                        if x[i] < lo[t, i, k] or x[i] > hi[t, i, k]:
                            feasible = False
                if not feasible:
                    continue
                v = const[t, k]
                for i in range(3):
                    v -= 2.0 * b[t, i, k] * x[i]
                    for j in range(3):
                        v += x[i] * m[i, j] * x[j]
                if v < best:
                    best, bx0, bx1, bx2 = v, x[0], x[1], x[2]
            theta[t, 0, k], theta[t, 1, k], theta[t, 2, k] = bx0, bx1, bx2
            obj[t, k] = best


def boxqp3(A: F64, b: F64, const: F64, lo: F64 | float = 0.0,
           hi: F64 | float = np.inf) -> tuple[F64, F64]:
    """min over ``lo ≤ θ ≤ hi`` of ``const_k − 2 b_kᵀθ_k + θ_kᵀ A θ_k`` per row and channel.

    ``A`` (T, 6) packed symmetric PSD (a00 a01 a02 a11 a12 a22), ``b`` (T, 3, K) as
    [row, unknown, channel], ``const`` (T, K); ``lo``/``hi`` broadcast to (T, 3, K)
    (``lo`` finite, ``lo ≤ hi``). Returns θ (T, 3, K) and the objective (T, K).
    """
    t, _, kk = b.shape
    lo_a = np.ascontiguousarray(np.broadcast_to(lo, (t, 3, kk)), dtype=np.float64)
    hi_a = np.ascontiguousarray(np.broadcast_to(hi, (t, 3, kk)), dtype=np.float64)
    if not np.all(np.isfinite(lo_a)) or np.any(lo_a > hi_a):
        raise ValueError("bounds must have finite lo ≤ hi")
    theta = np.empty((t, 3, kk))
    obj = np.empty((t, kk))
    _boxqp3(np.ascontiguousarray(A, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64),
            np.ascontiguousarray(const, dtype=np.float64), lo_a, hi_a, theta, obj)
    return theta, obj
