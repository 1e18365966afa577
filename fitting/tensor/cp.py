"""CP (CANDECOMP/PARAFAC) decomposition by alternating least squares.

``X ≈ Σ_r λ_r u_{1,r} ∘ u_{2,r} ∘ … ∘ u_{N,r}``. With the package's C-order
unfolding, ``X_(n) ≈ U_n diag(λ) K_nᵀ`` where ``K_n = khatri_rao([U_m, m≠n])``;
the ALS update is ``U_n ← X_(n) K_n (⊛_{m≠n} U_mᵀU_m)⁻¹``, followed by
column normalisation into ``λ``.

The MTTKRPs ``X_(n) K_n`` of a sweep share their work (a two-level dimension tree,
Phan, Tichavský & Cichocki 2013; Kaya & Uçar 2016): the modes are split into a left
group ``[0, k)`` and a right group ``[k, N)``, ``k`` chosen to make
``P_L + P_R`` (the products of the groups' sizes) smallest, and with ``X`` seen as the
``P_L × P_R`` matrix ``X₂`` a sweep does two GEMMs over the tensor instead of one
tensor pass per mode: ``L = X₂ · KR(U_k … U_{N−1})`` (``P_L × R``) serves every left
mode and, after the left modes are updated, ``Q = X₂ᵀ · KR(U_0 … U_{k−1})`` (``P_R ×
R``) every right mode; each mode's MTTKRP is then the small partial tensor contracted
with the group's other factors. Every update sees the same factors as the one-mode-at-
a-time order (left modes use the right factors of the previous sweep; right modes the
left factors just updated), so the iterates are those of plain ALS. Cost per sweep:
``4·E·R`` flops in two BLAS-3 calls (plain ALS: ``2·E·R`` per mode, ``N`` passes mostly
of batched matrix-vector products), plus the group Khatri-Rao products
``(P_L + P_R)·R`` floats. The error uses
``‖X − X̃‖² = ‖X‖² − 2⟨X, X̃⟩ + ‖X̃‖²`` from quantities ALS already has.

Optional line search (Bro's extrapolation, as TensorLy does): after sweep
``it`` the factors are extrapolated by ``it^{1/3}`` times the last step and
the extrapolation is kept when it lowers the error.

Random access costs ``N·R`` multiply-adds per entry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .base import Callback, TensorModel, notify
from .budget import DEFAULT_RATIO, Estimate, budget_floats, clip, gib
from .ops import (
    EXACT_SVD_FLOPS,
    khatri_rao,
    leading_left_singular_vectors,
    randomized_left_singular_vectors,
    unfold,
)

Array = NDArray[np.float64]


def mttkrp(X: Array, factors: Sequence[Array], n: int) -> Array:
    """``X_(n) · khatri_rao([U_m, m≠n])`` by successive contractions, shape ``(I_n, R)``."""
    R = factors[0].shape[1]
    others = sorted((m for m in range(X.ndim) if m != n), key=lambda m: -X.shape[m])
    m0 = others[0]
    T = np.tensordot(factors[m0].T, X, axes=(1, m0))  # (R, remaining modes)
    axes = [m for m in range(X.ndim) if m != m0]
    for m in others[1:]:
        pos = axes.index(m) + 1
        T = np.moveaxis(T, pos, 1)
        shp = T.shape
        T = np.matmul(factors[m].T[:, None, :], T.reshape(R, shp[1], -1)).reshape((R, *shp[2:]))
        axes.remove(m)
    return np.ascontiguousarray(T.T)


def cp_to_tensor(weights: NDArray[Any], factors: Sequence[NDArray[Any]]) -> NDArray[Any]:
    """Full tensor of a CP model, as one product ``KR(left modes) · KR(right modes)ᵀ``."""
    shape = tuple(U.shape[0] for U in factors)
    sizes = np.cumprod(shape)
    split = int(np.argmin(np.maximum(sizes[:-1], sizes[-1] // sizes[:-1]))) + 1
    left = khatri_rao([factors[0] * weights, *factors[1:split]])
    right = khatri_rao(list(factors[split:]))
    return (left @ right.T).reshape(shape)


def cp_gather(weights: NDArray[Any], factors: Sequence[NDArray[Any]], idx: Sequence[NDArray[np.intp]]) -> NDArray[Any]:
    """Entries of a CP tensor at flat index arrays."""
    dt = np.result_type(weights.dtype, np.float32)
    P = np.asarray(factors[0], dtype=dt)[idx[0]] * weights.astype(dt)
    for U, i in zip(factors[1:], idx[1:], strict=True):
        P *= np.asarray(U, dtype=dt)[i]
    return P.sum(axis=1)


def cp_rank(shape: Sequence[int], rank: int | None, ratio: float | None) -> int:
    """The rank a CP-family fit uses: the given one, else ``⌊ratio · Π I_n / (Σ I_n + 1)⌋``
    (the package holds ``R · (Σ I_n + 1)`` floats), at least 1."""
    if rank is not None:
        if rank < 1:
            raise ValueError(f"rank must be positive, got {rank}")
        return int(rank)
    if ratio is None:
        raise ValueError("a CP model needs a rank or a ratio")
    return clip(budget_floats(shape, ratio) / (sum(shape) + 1), 1, 1 << 20)


def split_modes(shape: Sequence[int]) -> int:
    """The dimension tree's split ``k`` (modes ``[0, k)`` | ``[k, N)``): the smallest
    ``P_L + P_R``, so the group Khatri-Rao products and partial tensors stay small."""
    return min(range(1, len(shape)),
               key=lambda k: (math.prod(shape[:k]) + math.prod(shape[k:]), k))


def cp_peak(shape: Sequence[int], rank: int) -> tuple[int, str]:
    """Float64 bytes CP-ALS holds at its peak: the reconstruction's Khatri-Rao products
    (≈ 3 tensor copies; the error of a line search's candidate) and the tensor pass of
    :func:`cp_error` (one copy more), the dimension tree's group Khatri-Rao products and
    partial tensors (``2 · (P_L + P_R) · R``), the SVD start's Gram matrices and the
    factors (current, previous and extrapolated)."""
    E = math.prod(shape)
    k = split_modes(shape) if len(shape) > 1 else 1
    part = rank * (math.prod(shape[:k]) + math.prod(shape[k:]))
    gram = max(min(s, E // max(s, 1)) ** 2 for s in shape)
    peak = 8 * (4 * E + 2 * part + 2 * gram + 4 * rank * (sum(shape) + rank))
    return peak, (f"4 float64 copies of the {E}-entry tensor, 2 × {part} dimension-tree "
                  f"floats, a {math.isqrt(gram)}² Gram matrix")


def _group_mttkrp(P: Array, shape: Sequence[int], factors: Sequence[Array], n: int) -> Array:
    """The MTTKRP of mode ``n`` of a group from its partial tensor ``P`` (``Π shape × R``,
    the tensor already contracted with the other group's factors): ``P`` contracted with
    the group's factors of every mode but ``n``, shape ``(shape[n], R)``."""
    R = P.shape[1]
    T = P.reshape(*shape, R)
    for m in range(len(shape) - 1, -1, -1):  # from the last: each step shrinks T
        if m == n:
            continue
        U = factors[m].reshape((1,) * m + (shape[m],) + (1,) * (T.ndim - m - 2) + (R,))
        T = (T * U).sum(axis=m)
    return np.ascontiguousarray(T.reshape(shape[n], R))


def _grams(factors: Sequence[Array]) -> list[Array]:
    return [U.T @ U for U in factors]


def _normalise(factors: list[Array], weights: Array) -> tuple[list[Array], Array]:
    for k, U in enumerate(factors):
        nrm = np.linalg.norm(U, axis=0)
        nrm[nrm == 0] = 1.0
        factors[k] = U / nrm
        weights = weights * nrm
    return factors, weights


def cp_error(norm2: float, X: Array, weights: Array, factors: Sequence[Array]) -> float:
    """Relative error ‖X − X̃‖/‖X‖ of a CP model (one MTTKRP pass)."""
    M = mttkrp(X, factors, X.ndim - 1)
    inner = float(np.sum(M * factors[-1] * weights))
    H = np.outer(weights, weights)
    for G in _grams(factors):
        H = H * G
    res = max(norm2 - 2 * inner + float(H.sum()), 0.0)
    return float(np.sqrt(res / norm2)) if norm2 > 0 else 0.0


def cp_init(X: Array, rank: int, init: str, rng: np.random.Generator) -> list[Array]:
    """``"svd"``: leading left singular vectors per mode, padded with random columns; of an
    unfolding whose Gram would cost more than ``EXACT_SVD_FLOPS`` multiply-adds and whose
    shorter side is at least twice the iteration's ``2·rank + 10`` probes (the texel mode of
    a 64 × 64 × 4096 × 3 tensor at rank 79: the exact Gram 8.7 s at one thread, more than
    15 ALS sweeps, the iteration 2.5 s), the randomised subspace iteration's (two power
    passes): a start, which ALS refines."""
    factors = []
    for n, s in enumerate(X.shape):
        if init == "svd":
            A = unfold(X, n)
            m, k = A.shape
            # the randomised iteration pays where its probes are far fewer than the Gram's
            # side (64 × 786 432 at rank 79: the exact Gram takes 0.1 s, the iteration 20)
            if (float(m) * k * min(m, k) > EXACT_SVD_FLOPS
                    and 2 * (2 * rank + 10) <= min(m, k)):
                U = randomized_left_singular_vectors(A, min(rank, m, k), power=2)
            else:
                U = leading_left_singular_vectors(A, rank)
            del A
            if U.shape[1] < rank:
                U = np.hstack([U, rng.standard_normal((s, rank - U.shape[1]))])
        elif init == "random":
            U = rng.standard_normal((s, rank))
        else:
            raise ValueError(f"init must be 'svd' or 'random', got {init!r}")
        factors.append(U)
    return factors


def cp_als(
    X: Array,
    rank: int,
    n_iter: int = 100,
    tol: float = 1e-8,
    init: str | list[Array] = "svd",
    rng: np.random.Generator | None = None,
    line_search: bool = False,
    callback: Callback | None = None,
) -> tuple[Array, list[Array], list[float]]:
    """CP-ALS; returns ``(weights, factors, errors)`` with unit-norm factor columns."""
    rng = rng if rng is not None else np.random.default_rng(0)
    factors = [np.array(U, dtype=np.float64) for U in init] if isinstance(init, list) else cp_init(X, rank, init, rng)
    weights = np.ones(rank)
    factors, weights = _normalise(factors, weights)
    flat = X.reshape(-1)
    norm2 = float(np.dot(flat, flat))
    N = X.ndim
    k = split_modes(X.shape) if N > 1 else 1
    left, right = X.shape[:k], X.shape[k:]
    X2 = X.reshape(math.prod(left), math.prod(right))  # a view: X is C-contiguous
    errors: list[float] = []
    for it in range(n_iter):
        old = ([U.copy() for U in factors], weights.copy())
        factors[0] = factors[0] * weights
        weights = np.ones(rank)
        grams = _grams(factors)
        for n in range(N):
            if n == 0:  # the left group's partial tensor, from the right factors
                P = X2 @ khatri_rao(factors[k:])
            elif n == k:  # the right group's, from the left factors just updated
                P = X2.T @ khatri_rao(factors[:k])
            H = np.ones((rank, rank))
            for m in range(N):
                if m != n:
                    H = H * grams[m]
            M = (_group_mttkrp(P, left, factors[:k], n) if n < k
                 else _group_mttkrp(P, right, factors[k:], n - k))
            factors[n] = np.asarray(np.linalg.lstsq(H, M.T, rcond=None)[0].T, dtype=np.float64)
            grams[n] = factors[n].T @ factors[n]
        del P
        # error from the last MTTKRP: <X, X~> = sum(M * U_N)
        inner = float(np.sum(M * factors[-1]))
        res = max(norm2 - 2 * inner + float((H * grams[-1]).sum()), 0.0)
        err = float(np.sqrt(res / norm2)) if norm2 > 0 else 0.0
        factors, weights = _normalise(factors, weights)
        if line_search and it > 1:
            jump = it ** (1.0 / 3.0)
            cand = [Uo + jump * (U - Uo) for U, Uo in zip(_scaled(factors, weights), _scaled(*old), strict=True)]
            cw = np.ones(rank)
            cand, cw = _normalise(cand, cw)
            cerr = cp_error(norm2, X, cw, cand)
            if cerr < err:
                factors, weights, err = cand, cw, cerr
        errors.append(err)
        if notify(callback, it, error=err, state={"weights": weights, "factors": list(factors)}):
            break
        if len(errors) > 1 and abs(errors[-2] - errors[-1]) < tol:
            break
    return weights, factors, errors


def _scaled(factors: list[Array], weights: Array) -> list[Array]:
    """Absorb the weights into the first factor (so factors can be extrapolated)."""
    return [factors[0] * weights, *factors[1:]]


class CP(TensorModel):
    """CP compression by ALS.

    Parameters: ``rank`` (None: from ``ratio``, :func:`cp_rank`), ``ratio`` (package
    size ÷ the tensor's), ``max_iter``, ``tol`` (stop on an error change below it),
    ``init`` ("svd" or "random"), ``line_search``, ``seed``, ``dtype``.
    """

    name = "cp"
    _state = ("weights", "factors")

    def __init__(
        self,
        rank: int | None = None,
        ratio: float | None = DEFAULT_RATIO,
        max_iter: int = 100,
        tol: float = 1e-8,
        init: str = "svd",
        line_search: bool = False,
        seed: int = 0,
        dtype: str = "float32",
    ) -> None:
        self.rank = rank
        self.ratio = ratio
        self.max_iter = max_iter
        self.tol = tol
        self.init = init
        self.line_search = line_search
        self.seed = seed
        self.dtype = dtype

    weights_: NDArray[Any]
    factors_: list[NDArray[Any]]

    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        r = cp_rank(shape, self.rank, self.ratio)
        peak, why = cp_peak(shape, r)
        peak += self._input_bytes(shape)
        return Estimate(peak, self._package(r * (sum(shape) + 1), shape),
                        f"rank {r}; peak {gib(peak)}: {why}")

    def _fit(self, X: Array, mask: NDArray[np.bool_] | None, callback: Callback | None) -> None:
        rank = cp_rank(X.shape, self.rank, self.ratio)
        self.weights_, self.factors_, self.errors_ = cp_als(
            X, rank, self.max_iter, self.tol, self.init, np.random.default_rng(self.seed),
            self.line_search, callback,
        )

    def refit(self, X: Array, n_iter: int) -> None:
        init = _scaled([np.asarray(U, np.float64) for U in self.factors_], np.asarray(self.weights_, np.float64))
        self.weights_, self.factors_, _ = cp_als(X, self.weights_.shape[0], n_iter, 0.0, init,
                                                 None, self.line_search)

    def _decompress(self) -> NDArray[Any]:
        dt = self.compute_dtype
        return cp_to_tensor(self.weights_.astype(dt), [U.astype(dt) for U in self.factors_])

    def _gather(self, idx: tuple[NDArray[np.intp], ...]) -> NDArray[Any]:
        return cp_gather(self.weights_, self.factors_, idx)
