"""Tucker decomposition: HOSVD initialisation and HOOI refinement.

``X ≈ G ×_1 U_1 ×_2 U_2 … ×_N U_N`` with core ``G`` of shape ``ranks`` and
column-orthonormal factors ``U_n`` (``I_n × r_n``). HOSVD takes ``U_n`` as the
``r_n`` leading left singular vectors of ``X_(n)``; HOOI then alternates, for
each mode, ``U_n ← leading left singular vectors of (X ×_{m≠n} U_mᵀ)_(n)``.
With orthonormal factors ``G = X ×_n U_nᵀ`` and the residual is
``‖X‖² − ‖G‖²``, so no reconstruction is needed to track the error. Modes kept
at full rank are not iterated (their factor is the identity); with a single
truncated mode HOSVD is already the optimum and HOOI is skipped.

Random access: one entry is ``Σ G[a…] Π_n U_n[i_n, a_n]``; vectorised over
entries it costs ``prod(ranks)`` multiply-adds per entry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .base import Callback, TensorModel, notify
from .budget import DEFAULT_RATIO, Estimate, budget_floats, gib, grow_ranks
from .ops import leading_left_singular_vectors, multi_mode_dot, unfold

Array = NDArray[np.float64]


def resolve_ranks(shape: Sequence[int], ranks: Sequence[int | None] | int | None) -> list[int]:
    """Per-mode ranks clipped to the mode sizes (None = full)."""
    if ranks is None or isinstance(ranks, int):
        ranks = [ranks] * len(shape)
    if len(ranks) != len(shape):
        raise ValueError(f"need one rank per mode ({len(shape)}), got {list(ranks)}")
    out = []
    for r, s in zip(ranks, shape, strict=True):
        if r is not None and r < 1:
            raise ValueError(f"ranks must be positive, got {list(ranks)}")
        out.append(s if r is None else min(int(r), s))
    return out


def tucker_floats(shape: Sequence[int], ranks: Sequence[int]) -> int:
    """Stored floats of a Tucker model: factors ``Σ I_n r_n`` and core ``Π r_n``."""
    return sum(s * r for s, r in zip(shape, ranks, strict=True)) + math.prod(ranks)


def useful_caps(shape: Sequence[int]) -> list[int]:
    """The largest useful rank per mode: ``min(I_n, Π_{m≠n} I_m)``."""
    E = math.prod(shape)
    return [max(1, min(s, E // max(s, 1))) for s in shape]


def budget_ranks(shape: Sequence[int], ranks: Sequence[int | None] | int | None,
                 ratio: float | None) -> list[int]:
    """The ranks a Tucker-family fit uses: the given ones (clipped; None = full), or, where
    ``ranks`` is None and ``ratio`` is set, grown until ``Σ I_n r_n + Π r_n`` reaches
    ``ratio × entries`` floats (:func:`fitting.tensor.budget.grow_ranks`)."""
    if ranks is not None or ratio is None:
        return resolve_ranks(shape, ranks)
    F = budget_floats(shape, ratio)
    return grow_ranks(useful_caps(shape), lambda r: tucker_floats(shape, r), F)


def tucker_peak(shape: Sequence[int], ranks: Sequence[int]) -> tuple[int, str]:
    """Float64 bytes HOSVD + HOOI hold at their peak: the squared tensor and up to four
    partial products of its size, each truncated mode's Gram matrix (the smaller side of
    its unfolding, twice for the eigensolver), and the factors and core three times."""
    E = math.prod(shape)
    gram = max((min(s, E // max(s, 1)) ** 2 for s, r in zip(shape, ranks, strict=True)
                if r < s), default=0)
    peak = 8 * (5 * E + 2 * gram + 3 * tucker_floats(shape, ranks))
    return peak, f"5 float64 copies of the {E}-entry tensor, a {math.isqrt(gram)}² Gram " \
                 f"matrix and {tucker_floats(shape, ranks)} factor and core floats ×3"


def hosvd(X: Array, ranks: Sequence[int]) -> tuple[Array, list[Array]]:
    """Truncated higher-order SVD: factors from each unfolding, then the core.

    A mode kept at full rank gets the identity (any orthonormal basis is optimal).
    """
    factors = [
        np.eye(X.shape[n]) if r >= X.shape[n] else leading_left_singular_vectors(unfold(X, n), r)
        for n, r in enumerate(ranks)
    ]
    core = multi_mode_dot(X, factors, transpose=True)
    return core, factors


def hooi(
    X: Array,
    ranks: Sequence[int],
    n_iter: int = 25,
    tol: float = 1e-8,
    init: list[Array] | None = None,
    callback: Callback | None = None,
) -> tuple[Array, list[Array], list[float]]:
    """Higher-order orthogonal iteration from HOSVD (or the given factors).

    Stops when the relative error improves by less than ``tol`` or the callback
    returns True. Returns ``(core, factors, errors)``.
    """
    norm2 = float(np.sum(X * X))
    if init is None:
        core, factors = hosvd(X, ranks)
    else:
        factors = [np.asarray(U, dtype=np.float64) for U in init]
        core = multi_mode_dot(X, factors, transpose=True)
    errors = [_rel_error(norm2, core)]
    N = X.ndim
    active = [n for n in range(N) if ranks[n] < X.shape[n]]  # full-rank modes stay put
    if not active or (len(active) == 1 and init is None):  # HOSVD is then already optimal
        notify(callback, 0, error=errors[-1], state={"core": core, "factors": list(factors)})
        return core, factors, errors
    for it in range(n_iter):
        Y = X
        for n in active:
            mats: list[Array | None] = [None if m == n else factors[m] for m in range(N)]
            Y = multi_mode_dot(X, mats, transpose=True)
            factors[n] = leading_left_singular_vectors(unfold(Y, n), ranks[n])
        last = active[-1]
        core = multi_mode_dot(Y, [factors[last] if m == last else None for m in range(N)], transpose=True)
        errors.append(_rel_error(norm2, core))
        if notify(callback, it, error=errors[-1], state={"core": core, "factors": list(factors)}):
            break
        if errors[-2] - errors[-1] < tol:
            break
    return core, factors, errors


def _rel_error(norm2: float, core: Array) -> float:
    return float(np.sqrt(max(norm2 - float(np.sum(core * core)), 0.0) / norm2)) if norm2 > 0 else 0.0


def tucker_to_tensor(core: NDArray[Any], factors: Sequence[NDArray[Any]]) -> NDArray[Any]:
    """``G ×_1 U_1 … ×_N U_N``."""
    out = core
    for n in sorted(range(core.ndim), key=lambda m: factors[m].shape[0] / max(factors[m].shape[1], 1)):
        out = np.moveaxis(np.tensordot(factors[n], out, axes=(1, n)), 0, n)
    return out


def tucker_gather(
    core: NDArray[Any], factors: Sequence[NDArray[Any]], idx: Sequence[NDArray[np.intp]]
) -> NDArray[Any]:
    """Entries of a Tucker tensor at flat index arrays ``idx`` (one per mode)."""
    dt = np.result_type(core.dtype, np.float32)
    return tucker_gather_rows(core, np.asarray(factors[0], dtype=dt)[idx[0]], factors[1:], idx[1:])


def tucker_gather_rows(
    core: NDArray[Any],
    rows0: NDArray[Any],
    factors: Sequence[NDArray[Any]],
    idx: Sequence[NDArray[np.intp]],
    chunk_floats: int = 1 << 22,
) -> NDArray[Any]:
    """Like :func:`tucker_gather` with the mode-0 factor rows given per entry (``rows0``: m × r0).

    Cost: ``prod(core.shape)`` multiply-adds per entry, in chunks of entries.
    """
    dt = np.result_type(core.dtype, rows0.dtype, np.float32)
    n = rows0.shape[0]
    out = np.empty(n, dtype=dt)
    G0 = core.astype(dt, copy=False).reshape(core.shape[0], -1)
    step = max(1, chunk_floats // max(G0.shape[1], 1))
    Us = [np.asarray(U, dtype=dt) for U in factors]
    for s in range(0, n, step):
        sl = slice(s, s + step)
        T = rows0[sl].astype(dt, copy=False) @ G0  # (m, r1*…*rN)
        m = T.shape[0]
        for U, i in zip(Us, idx, strict=True):
            T = np.matmul(U[i[sl]][:, None, :], T.reshape(m, U.shape[1], -1)).reshape(m, -1)
        out[sl] = T[:, 0]
    return out


class Tucker(TensorModel):
    """Tucker compression by HOSVD + HOOI.

    Parameters: ``ranks`` (one per mode, an entry None = that mode full; None: from
    ``ratio``, or all full where ``ratio`` is None too), ``ratio`` (package size ÷ the
    tensor's: ``Σ I_n r_n + Π r_n ≈ ratio · Π I_n`` floats, :func:`budget_ranks`),
    ``max_iter`` (HOOI sweeps), ``tol`` (stop when the relative error improves by less),
    ``dtype`` (storage). Deterministic (HOSVD start); ``seed`` is kept for interface
    uniformity.
    """

    name = "tucker"
    _state = ("core", "factors")

    def __init__(
        self,
        ranks: list[int | None] | int | None = None,
        ratio: float | None = DEFAULT_RATIO,
        max_iter: int = 25,
        tol: float = 1e-8,
        seed: int = 0,
        dtype: str = "float32",
    ) -> None:
        self.ranks = ranks
        self.ratio = ratio
        self.max_iter = max_iter
        self.tol = tol
        self.seed = seed
        self.dtype = dtype

    core_: NDArray[Any]
    factors_: list[NDArray[Any]]

    def resolved_ranks(self, shape: Sequence[int]) -> list[int]:
        """The ranks ``fit`` uses on ``shape`` (:func:`budget_ranks`)."""
        return budget_ranks(shape, self.ranks, self.ratio)

    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        ranks = self.resolved_ranks(shape)
        peak, why = tucker_peak(shape, ranks)
        peak += self._input_bytes(shape)
        return Estimate(peak, self._package(tucker_floats(shape, ranks), shape),
                        f"ranks {ranks}; peak {gib(peak)}: {why}")

    def _fit(self, X: Array, mask: NDArray[np.bool_] | None, callback: Callback | None) -> None:
        ranks = self.resolved_ranks(X.shape)
        self.core_, self.factors_, errs = hooi(X, ranks, self.max_iter, self.tol, callback=callback)
        self.errors_ = errs

    def refit(self, X: Array, n_iter: int) -> None:
        """Warm-started HOOI (used by EM)."""
        init = [np.asarray(U, dtype=np.float64) for U in self.factors_]
        self.core_, self.factors_, _ = hooi(X, [U.shape[1] for U in init], n_iter, 0.0, init=init)

    def _decompress(self) -> NDArray[Any]:
        dt = self.compute_dtype
        return tucker_to_tensor(self.core_.astype(dt), [U.astype(dt) for U in self.factors_])

    def _gather(self, idx: tuple[NDArray[np.intp], ...]) -> NDArray[Any]:
        return tucker_gather(self.core_, self.factors_, idx)
