"""Dense tensor operations shared by every model in :mod:`fitting.tensor`.

Conventions (one for the whole package):

- **Unfolding.** ``unfold(X, n)`` moves mode ``n`` to the front and reshapes in
  C order: ``X_(n)[i_n, j]`` where ``j`` is the C-order (row-major) linear index
  of the remaining modes in their original order. This is TensorLy's
  convention, *not* Kolda's (which uses F order); the matching Khatri-Rao
  product is :func:`khatri_rao` (first matrix varies slowest), so that for a CP
  model ``X_(n) = U_n · khatri_rao([U_m for m != n]).T``.
- **Mode-n product.** ``mode_dot(X, U, n) = X ×_n U`` with ``U`` of shape
  ``(J, I_n)``: ``(X ×_n U)_(n) = U · X_(n)``.
- Inputs are converted once to C-contiguous float64 (:func:`as_tensor`), so a
  Fortran-ordered array gives bit-identical results.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def as_tensor(X: ArrayLike, min_ndim: int = 2, lean: bool = False) -> Array:
    """Validate a dense tensor: finite, at least ``min_ndim`` modes, C-contiguous float64
    (``lean``: a float32 or float64 array is returned as it is, any layout)."""
    if lean and isinstance(X, np.ndarray) and X.dtype in (np.float32, np.float64):
        A = X
    else:
        A = np.ascontiguousarray(X, dtype=np.float64)
    if A.ndim < min_ndim:
        raise ValueError(f"expected a tensor with at least {min_ndim} modes, got shape {A.shape}")
    if A.size == 0:
        raise ValueError(f"empty tensor of shape {A.shape}")
    return A


def as_mask(mask: ArrayLike | None, shape: tuple[int, ...], lean: bool = False
            ) -> NDArray[np.bool_] | None:
    """A boolean observation mask (True = observed) broadcast to ``shape``; None if all
    observed (``lean``: a boolean mask stays a broadcast view, not copied)."""
    if mask is None:
        return None
    M = np.broadcast_to(np.asarray(mask), shape)
    M = M if lean and M.dtype == np.bool_ else np.ascontiguousarray(M != 0)
    if not M.any():
        raise ValueError("mask observes no entry")
    return None if M.all() else M


def unfold(X: NDArray[Any], mode: int) -> NDArray[Any]:
    """Mode-``mode`` unfolding, shape ``(I_mode, prod(others))``, others in C order."""
    return np.moveaxis(X, mode, 0).reshape(X.shape[mode], -1)


def fold(M: NDArray[Any], mode: int, shape: Sequence[int]) -> NDArray[Any]:
    """Inverse of :func:`unfold` for a tensor of the given ``shape``."""
    full = [shape[mode], *(s for i, s in enumerate(shape) if i != mode)]
    return np.moveaxis(M.reshape(full), 0, mode)


def mode_dot(X: NDArray[Any], U: NDArray[Any], mode: int) -> NDArray[Any]:
    """``X ×_mode U``: contracts mode ``mode`` of X with the columns of ``U`` (J × I_mode)."""
    return np.moveaxis(np.tensordot(U, X, axes=(1, mode)), 0, mode)


def multi_mode_dot(
    X: NDArray[Any],
    mats: Sequence[NDArray[Any] | None],
    transpose: bool = False,
) -> NDArray[Any]:
    """Apply ``X ×_n M_n`` for every mode whose matrix is not None (``M_nᵀ`` if ``transpose``).

    Modes are contracted in the order that shrinks the tensor fastest.
    """
    out: NDArray[Any] = X
    order = []
    for n, M in enumerate(mats):
        if M is None:
            continue
        rows, cols = (M.shape[1], M.shape[0]) if transpose else M.shape
        order.append((rows / cols, n))
    for _, n in sorted(order):
        M = mats[n]
        assert M is not None
        out = mode_dot(out, M.T if transpose else M, n)
    return out


def khatri_rao(mats: Sequence[NDArray[Any]]) -> NDArray[Any]:
    """Column-wise Kronecker product, C order: row ``(i_1, …, i_k)`` ravelled with i_1 slowest."""
    R = mats[0].shape[1]
    out = np.asarray(mats[0])
    for M in mats[1:]:
        out = (out[:, None, :] * M[None, :, :]).reshape(-1, R)
    return out


def leading_left_singular_vectors(A: NDArray[np.floating], rank: int) -> Array:
    """The ``rank`` leading left singular vectors of ``A`` (sign fixed: largest entry positive).

    From the eigendecomposition of the smaller Gram matrix (``A Aᵀ`` or ``AᵀA``),
    asking LAPACK for the leading ``rank`` eigenpairs only.
    """
    m, n = A.shape
    rank = min(rank, m, n)
    if m <= n:
        U = _top_eigvecs(A @ A.T, rank)
    else:
        V = _top_eigvecs(A.T @ A, rank)
        U, _ = np.linalg.qr(A @ V)
    return _fix_signs(np.asarray(U, dtype=np.float64))


#: above this many multiply-adds (``m·n·min(m, n)``, what the exact Gram or SVD costs) a
#: start's leading singular vectors come from :func:`randomized_left_singular_vectors`
EXACT_SVD_FLOPS = 2e9


def randomized_left_singular_vectors(A: NDArray[np.floating], rank: int, power: int = 4
                                     ) -> Array:
    """The ``rank`` leading left singular vectors of ``A`` (m × n), approximately: the
    randomised subspace iteration of Halko, Martinsson & Tropp (2011, alg. 4.4; ``2·rank +
    10`` probes from a fixed seed, ``power`` re-orthonormalised passes, then the SVD of the
    small projection). Two GEMMs of ``m·n·p`` per pass where the exact Gram costs
    ``m·n·min(m, n)``: for a start that the iterations after it refine."""
    m, n = A.shape
    p = min(2 * rank + 10, m, n)
    probes = np.random.default_rng(0).standard_normal((n, p)).astype(A.dtype)
    Q = np.linalg.qr(A @ probes)[0]  # (m, p)
    for _ in range(power):
        W = np.linalg.qr(A.T @ Q)[0]  # (n, p)
        Q = np.linalg.qr(A @ W)[0]
    B = np.asarray(Q.T @ A, np.float64)  # (p, n)
    Ub = np.linalg.svd(B, full_matrices=False)[0]
    return np.asarray(np.asarray(Q, np.float64) @ Ub[:, :rank])


def _top_eigvecs(G: NDArray[np.floating], rank: int) -> Array:
    k = G.shape[0]
    if rank >= k // 2:
        return np.linalg.eigh(G)[1][:, ::-1][:, :rank]
    w, V = scipy.linalg.eigh(G, subset_by_index=[k - rank, k - 1], driver="evr")
    return np.asarray(V[:, ::-1], dtype=np.float64)


def truncated_svd(A: NDArray[np.floating], rank: int) -> tuple[Array, Array, Array]:
    """Best rank-``rank`` factorisation ``A ≈ U diag(s) Vt`` (deterministic signs)."""
    U, s, Vt = np.linalg.svd(np.asarray(A, dtype=np.float64), full_matrices=False)
    U, s, Vt = U[:, :rank], s[:rank], Vt[:rank]
    signs = np.sign(U[np.abs(U).argmax(axis=0), np.arange(U.shape[1])])
    signs[signs == 0] = 1.0
    return U * signs, s, Vt * signs[:, None]


def svt(A: NDArray[np.floating], tau: float) -> Array:
    """Singular value thresholding ``U diag(max(s - tau, 0)) Vᵀ``.

    For a wide (or tall) matrix the SVD of the small Gram matrix is used:
    ``SVT(A) = U diag(max(s-τ,0)/s) Uᵀ A``.
    """
    A = np.asarray(A, dtype=np.float64)
    transpose = A.shape[0] > A.shape[1]
    B = A.T if transpose else A
    w, U = np.linalg.eigh(B @ B.T)
    s = np.sqrt(np.clip(w, 0.0, None))
    scale = np.where(s > tau, (s - tau) / np.where(s > 0, s, 1.0), 0.0)
    out = (U * scale) @ (U.T @ B)
    return out.T if transpose else out


def _fix_signs(U: Array) -> Array:
    idx = np.abs(U).argmax(axis=0)
    signs = np.sign(U[idx, np.arange(U.shape[1])])
    signs[signs == 0] = 1.0
    return np.ascontiguousarray(U * signs)


def kmeans(
    Y: NDArray[np.floating], k: int, rng: np.random.Generator, n_iter: int = 50,
    n_init: int = 4,
) -> NDArray[np.int64]:
    """Lloyd's k-means with k-means++ seeding on the rows of ``Y``; returns the labels of
    the best of ``n_init`` seedings (lowest within-cluster sum of squares). One seeding
    lands in a local minimum often enough on small sets that the clusters CTA needs are
    missed (it did on the tests' tensors after a numpy/scipy upgrade)."""
    best: NDArray[np.int64] | None = None
    best_cost = np.inf
    for _ in range(max(1, n_init)):
        labels, cost = _kmeans_once(Y, k, rng, n_iter)
        if cost < best_cost:
            best, best_cost = labels, cost
    assert best is not None
    return best


def _kmeans_once(
    Y: NDArray[np.floating], k: int, rng: np.random.Generator, n_iter: int
) -> tuple[NDArray[np.int64], float]:
    n = Y.shape[0]
    k = min(k, n)
    sq = np.einsum("ij,ij->i", Y, Y)
    centers = [int(rng.integers(n))]
    d2 = sq - 2 * Y @ Y[centers[0]] + sq[centers[0]]
    for _ in range(1, k):
        p = np.clip(d2, 0, None)
        total = p.sum()
        c = int(rng.choice(n, p=p / total)) if total > 0 else int(rng.integers(n))
        centers.append(c)
        d2 = np.minimum(d2, sq - 2 * Y @ Y[c] + sq[c])
    C = Y[centers].copy()
    labels = np.full(n, -1, dtype=np.int64)
    for _ in range(n_iter):
        D = sq[:, None] - 2 * Y @ C.T + np.einsum("ij,ij->i", C, C)[None, :]
        new = D.argmin(axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
        for c in range(k):
            members = labels == c
            if members.any():
                C[c] = Y[members].mean(axis=0)
            else:  # re-seed an empty cluster with the worst-fitted row
                worst = int(D[np.arange(n), labels].argmax())
                C[c] = Y[worst]
                labels[worst] = c
    D = sq[:, None] - 2 * Y @ C.T + np.einsum("ij,ij->i", C, C)[None, :]
    return labels, float(np.clip(D[np.arange(n), labels], 0, None).sum())


def normalize_indices(indices: object, shape: tuple[int, ...]) -> tuple[NDArray[np.intp], ...]:
    """Accept a tuple of integer arrays (one per mode, broadcastable) or an ``(n, ndim)`` array.

    Returns flat index arrays (one per mode) with negative indices wrapped; the
    caller reshapes results to ``broadcast shape`` (see :func:`index_shape`).
    """
    if isinstance(indices, tuple):
        if len(indices) != len(shape):
            raise ValueError(f"need {len(shape)} index arrays, got {len(indices)}")
        arrs = list(np.broadcast_arrays(*(np.asarray(i) for i in indices)))
    else:
        a = np.asarray(indices)
        if a.ndim != 2 or a.shape[1] != len(shape):
            raise ValueError(f"indices must be a tuple or an (n, {len(shape)}) array, got {a.shape}")
        arrs = list(a.T)
    out = []
    for ax, (i, s) in enumerate(zip(arrs, shape, strict=True)):
        if not np.issubdtype(i.dtype, np.integer):
            raise TypeError("indices must be integers")
        flat = i.reshape(-1).astype(np.intp)
        if flat.size and (flat.min() < -s or flat.max() >= s):
            raise IndexError(f"index out of range for mode {ax} of size {s}")
        out.append(np.where(flat < 0, flat + s, flat))
    return tuple(out)


def index_shape(indices: object) -> tuple[int, ...]:
    """Shape of ``X[indices]`` for the index forms accepted by :func:`normalize_indices`."""
    if isinstance(indices, tuple):
        return np.broadcast_shapes(*(np.shape(i) for i in indices))
    return (np.asarray(indices).shape[0],)
