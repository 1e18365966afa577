"""PCA of one unfolding, mean subtracted (the classic BTF layout).

The tensor is permuted to ``(row modes, column modes)`` and reshaped in C order
to a matrix ``A`` (rows: e.g. texels, so each row is one texel's ABRDF). With
``μ`` the mean row, ``A ≈ 1 μᵀ + U Vᵀ`` where ``U = A_c V`` holds scaled scores
and ``V`` the ``rank`` leading right singular vectors of ``A_c = A − 1μᵀ``
(computed from the smaller of the two Gram matrices). Stored: ``U`` (rows × rank),
``V`` (columns × rank) and ``μ``.

Random access: one entry is ``μ[j] + U[i]·V[j]``, ``rank`` multiply-adds.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from .base import Callback, TensorModel, notify
from .budget import DEFAULT_RATIO, Estimate, budget_floats, clip, entries, gib

Array = NDArray[np.float64]


def low_rank_factor(A: Array, rank: int) -> tuple[Array, Array]:
    """``A ≈ U Vᵀ`` (best rank-``rank``), ``V`` orthonormal columns, from the smaller Gram."""
    m, n = A.shape
    rank = min(rank, m, n)
    if n <= m:
        w, Q = np.linalg.eigh(A.T @ A)
        V = Q[:, ::-1][:, :rank]
        return A @ V, V
    w, Q = np.linalg.eigh(A @ A.T)
    Uo = Q[:, ::-1][:, :rank]
    V = A.T @ Uo  # = V diag(s)
    s = np.linalg.norm(V, axis=0)
    s[s == 0] = 1.0
    return Uo * s, V / s


class PCA(TensorModel):
    """PCA of the unfolding whose rows are ``row_modes`` (default: the largest mode).

    Parameters: ``rank`` (None: from ``ratio``), ``ratio`` (package size ÷ the tensor's,
    :mod:`~fitting.tensor.budget`), ``row_modes`` (list of modes forming the rows, in C
    order), ``center`` (subtract the mean row), ``seed`` (unused: deterministic),
    ``dtype``.

    Budget: with ``R`` rows and ``C`` columns the package holds ``rank·(R + C) + C``
    floats, so ``rank = ⌊(ratio·R·C − C) / (R + C)⌋`` (at least 1, at most ``min(R, C)``).
    """

    name = "pca"
    _state = ("scores", "components", "mean")

    def __init__(
        self,
        rank: int | None = None,
        ratio: float | None = DEFAULT_RATIO,
        row_modes: list[int] | None = None,
        center: bool = True,
        seed: int = 0,
        dtype: str = "float32",
    ) -> None:
        self.rank = rank
        self.ratio = ratio
        self.row_modes = row_modes
        self.center = center
        self.seed = seed
        self.dtype = dtype

    scores_: NDArray[Any]
    components_: NDArray[Any]
    mean_: NDArray[Any]

    def _layout(self, shape: tuple[int, ...]) -> tuple[list[int], list[int]]:
        rows = list(self.row_modes) if self.row_modes is not None else [int(np.argmax(shape))]
        if not rows or len(set(rows)) != len(rows) or not all(0 <= r < len(shape) for r in rows):
            raise ValueError(f"row_modes must be distinct modes of a {len(shape)}-mode tensor, got {rows}")
        cols = [m for m in range(len(shape)) if m not in rows]
        return rows, cols

    def _sides(self, shape: tuple[int, ...]) -> tuple[int, int]:
        rows, cols = self._layout(shape)
        return int(np.prod([shape[m] for m in rows])), int(np.prod([shape[m] for m in cols]))

    def resolved_rank(self, shape: tuple[int, ...]) -> int:
        """The rank ``fit`` uses on ``shape``: the given one, else from the budget."""
        R, C = self._sides(shape)
        if self.rank is not None:
            if self.rank < 1:
                raise ValueError(f"rank must be positive, got {self.rank}")
            return min(int(self.rank), R, C)
        if self.ratio is None:
            raise ValueError("pca needs a rank or a ratio")
        return clip((budget_floats(shape, self.ratio) - C) / (R + C), 1, min(R, C))

    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        R, C = self._sides(shape)
        r = self.resolved_rank(shape)
        E = entries(shape)
        peak = self._input_bytes(shape) + 8 * (5 * E + 2 * min(R, C) ** 2 + 3 * r * (R + C))
        return Estimate(peak, self._package(r * (R + C) + C, shape),
                        f"rank {r} of a {R} × {C} unfolding; peak: 6 float64 copies of the "
                        f"{E}-entry tensor and a {min(R, C)}² Gram matrix ({gib(peak)})")

    def _fit(self, X: Array, mask: NDArray[np.bool_] | None, callback: Callback | None) -> None:
        rank = self.resolved_rank(X.shape)
        rows, cols = self._layout(X.shape)
        n_rows = int(np.prod([X.shape[m] for m in rows]))
        A = X.transpose(rows + cols).reshape(n_rows, -1)
        mean = A.mean(axis=0) if self.center else np.zeros(A.shape[1])
        U, V = low_rank_factor(A - mean, rank)
        self.scores_, self.components_, self.mean_ = U, np.ascontiguousarray(V), mean
        approx = U @ V.T + mean
        err = float(np.linalg.norm(A - approx)) / max(float(np.linalg.norm(A)), 1e-300)
        notify(callback, 0, error=err)

    def _decompress(self) -> NDArray[Any]:
        dt = self.compute_dtype
        rows, cols = self._layout(self.shape_)
        A = self.scores_.astype(dt) @ self.components_.astype(dt).T + self.mean_.astype(dt)
        perm = rows + cols
        return A.reshape([self.shape_[m] for m in perm]).transpose(np.argsort(perm))

    def _gather(self, idx: tuple[NDArray[np.intp], ...]) -> NDArray[Any]:
        dt = self.compute_dtype
        rows, cols = self._layout(self.shape_)
        i = np.ravel_multi_index([idx[m] for m in rows], [self.shape_[m] for m in rows])
        j = np.ravel_multi_index([idx[m] for m in cols], [self.shape_[m] for m in cols])
        U = self.scores_.astype(dt, copy=False)
        V = self.components_.astype(dt, copy=False)
        return np.einsum("nr,nr->n", U[i], V[j]) + self.mean_.astype(dt, copy=False)[j]
