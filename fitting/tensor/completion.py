"""Completion of dense tensors with missing entries (ALGORITHMS.md §3).

``M`` is the observation mask (True = observed), ``Ω`` its support.

- **Weighted CP** (``WeightedCP``): minimise ``‖M ⊙ (X − [[U_1…U_N]])‖²`` by ALS.
  With the C-order unfolding and ``K = khatri_rao([U_m, m≠n])``, row ``i`` of
  ``U_n`` solves its own normal equations
  ``(Σ_j M_(n)[i,j] k_j k_jᵀ + ε I) u_i = Σ_j M_(n)[i,j] X_(n)[i,j] k_j``;
  all rows at once: ``A = M_(n) · (K ⊙_row K)`` (a matrix product over chunks
  of ``j``) and one batched solve. ``ε`` is a tiny ridge (relative to the mean
  diagonal) so rows with no observation get zeros instead of failing.
- **Weighted Tucker** (``WeightedTucker``): the same row-wise solve with
  ``K = ((G ×_{m≠n} U_m)_(n))ᵀ``, then ``U_n = QR`` with ``R`` pushed into the
  core; the core update minimises the same masked objective by a few
  conjugate-gradient steps on its normal equations
  ``((M ⊙ (G ×U)) ×Uᵀ = (M ⊙ X) ×Uᵀ)``, never forming the design matrix.
- **EM** (``EM``): fill missing entries with per-slice means of the observed
  ones, then alternate: fit the inner model (any registry model, warm started)
  to the filled tensor, replace the missing entries by the model.
- **HaLRTC** (Liu 2009): ``min Σ_i α_i ‖X_(i)‖_*  s.t. X_Ω = T_Ω`` by ADMM, per
  mode ``Y_i = fold_i(SVT_{α_i/β}(X_(i) − M_i/β))``, ``X = mean_i(Y_i + M_i/β)``,
  re-impose ``X_Ω = T_Ω``, ``M_i ← M_i + β(Y_i − X)``, ``β ← ρβ``; stop when
  ``‖X − X_prev‖ / ‖T_Ω‖ < tol``. Missing entries start at the mean of the
  observed ones; ``β₀ = 1/‖T_Ω‖`` by default. The model stores the completed
  tensor itself.

  Note the sign of the multiplier update: ALGORITHMS.md §3 writes
  ``M_i ← M_i − β(Y_i − X)``, which with its own ``X − M_i/β`` and
  ``Y_i + M_i/β`` is not the ADMM of the augmented Lagrangian and diverges
  (measured: SER = inf on a rank-(3,3,3,2) tensor at 30 % missing). With
  ``+`` the three steps are Liu's HaLRTC with ``M_i = −Y_i^{Liu}``.

Every model reports ``error`` (relative residual on the observed entries) to
the callback.
"""

from __future__ import annotations

import copy
import inspect
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .base import Callback, InvalidParams, TensorModel, notify, observed_error
from .budget import DEFAULT_RATIO, Estimate, entries, gib
from .cp import CP, cp_als, cp_init, cp_rank, cp_to_tensor
from .ops import fold, multi_mode_dot, svt, unfold
from .tucker import Tucker, budget_ranks, hosvd, tucker_floats, tucker_to_tensor

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]


def slice_mean_fill(X: Array, mask: Mask, modes: list[int] | None) -> Array:
    """``X`` with missing entries set to the mean of the observed entries of their slice.

    A slice fixes the indices of ``modes`` (None: the largest mode); slices with
    nothing observed fall back to the global observed mean.
    """
    if modes is None:
        modes = [int(np.argmax(X.shape))]
    other = tuple(m for m in range(X.ndim) if m not in modes)
    W = mask.astype(np.float64)
    cnt = W.sum(axis=other, keepdims=True)
    tot = (W * X).sum(axis=other, keepdims=True)
    glob = float((W * X).sum() / W.sum())
    mean = np.where(cnt > 0, tot / np.where(cnt > 0, cnt, 1.0), glob)
    return np.where(mask, X, mean)


def slice_mean_sums(X: NDArray[Any], mask: NDArray[Any], modes: list[int] | None,
                    block_entries: int = 1 << 20) -> Array:
    """The fill values of :func:`slice_mean_fill` (``keepdims`` shape: the sizes of
    ``modes``, 1 elsewhere) without a float64 copy of ``X`` or of the mask: summed over
    slabs of the largest mode, ``block_entries`` at a time."""
    if modes is None:
        modes = [int(np.argmax(X.shape))]
    other = tuple(m for m in range(X.ndim) if m not in modes)
    ax = int(np.argmax(X.shape))
    keep = [1 if m in other else s for m, s in enumerate(X.shape)]
    cnt, tot = np.zeros(keep), np.zeros(keep)
    step = max(1, block_entries * X.shape[ax] // max(X.size, 1))
    for a in range(0, X.shape[ax], step):
        sl = [slice(None)] * X.ndim
        sl[ax] = slice(a, min(a + step, X.shape[ax]))
        W = np.asarray(mask[tuple(sl)], dtype=np.float64)
        WX = W * np.asarray(X[tuple(sl)], dtype=np.float64)
        out = list(sl) if ax not in other else [slice(None)] * X.ndim
        cnt[tuple(out)] += W.sum(axis=other, keepdims=True)
        tot[tuple(out)] += WX.sum(axis=other, keepdims=True)
    glob = float(tot.sum() / cnt.sum())
    return np.where(cnt > 0, tot / np.where(cnt > 0, cnt, 1.0), glob)


def _row_normal_equations(
    Xn: Array, Wn: NDArray[np.float64], design: Callable[[int, int], Array], R: int, chunk_floats: int = 1 << 23
) -> tuple[Array, Array]:
    """``A[i] = Σ_j W[i,j] k_j k_jᵀ`` and ``b[i] = Σ_j W[i,j] X[i,j] k_j`` over chunks of columns."""
    n_rows, J = Xn.shape
    A = np.zeros((n_rows, R * R))
    b = np.zeros((n_rows, R))
    step = max(1, chunk_floats // (R * R + n_rows))
    for j0 in range(0, J, step):
        j1 = min(J, j0 + step)
        K = design(j0, j1)
        Wc = Wn[:, j0:j1]
        A += Wc @ (K[:, :, None] * K[:, None, :]).reshape(j1 - j0, R * R)
        b += (Wc * Xn[:, j0:j1]) @ K
    return A.reshape(n_rows, R, R), b


def normal_equations_peak(shape: tuple[int, ...], width: list[int], chunk_floats: int = 1 << 23) -> int:
    """Float64 bytes of :func:`_row_normal_equations` on every mode ``n`` (design width
    ``width[n]``), the largest: ``A`` (rows × R², twice with the ridge added), ``b``, and one
    column chunk's outer products and weighted data."""
    E = math.prod(shape)
    worst = 0
    for n, R in enumerate(width):
        rows = shape[n]
        step = min(E // rows, max(1, chunk_floats // (R * R + rows)))
        worst = max(worst, 3 * rows * R * R + 2 * rows * R + 2 * step * (R * R + R) + 2 * rows * step)
    return 8 * worst


def _solve_rows(A: Array, b: Array, ridge: float) -> Array:
    R = A.shape[1]
    scale = float(np.trace(A, axis1=1, axis2=2).mean() / R) if A.size else 1.0
    eps = ridge * max(scale, 1e-300)
    return np.asarray(np.linalg.solve(A + eps * np.eye(R), b[:, :, None])[:, :, 0], dtype=np.float64)


def _slicer(K: Array) -> Callable[[int, int], Array]:
    """Rows ``j0:j1`` of an explicit design matrix."""
    return lambda j0, j1: K[j0:j1]


def _other_rows(factors: list[Array], n: int) -> Callable[[int, int], Array]:
    """Rows ``j0:j1`` of ``khatri_rao([U_m, m≠n])`` without forming it."""
    others = [U for m, U in enumerate(factors) if m != n]
    shape = tuple(U.shape[0] for U in others)

    def rows(j0: int, j1: int) -> Array:
        idx = np.unravel_index(np.arange(j0, j1), shape)
        K = others[0][idx[0]].copy()
        for U, i in zip(others[1:], idx[1:], strict=True):
            K *= U[i]
        return K

    return rows


def weighted_cp_als(
    X: Array,
    mask: Mask,
    rank: int,
    n_iter: int = 100,
    tol: float = 1e-7,
    ridge: float = 1e-9,
    rng: np.random.Generator | None = None,
    callback: Callback | None = None,
    n_init: int = 4,
) -> tuple[Array, list[Array], list[float]]:
    """Weighted CP-ALS on the observed entries; returns ``(weights, factors, errors)``.

    Weighted CP-ALS has many poor local minima (degenerate components that fit
    the observed entries and explode on the missing ones), so it runs from
    ``n_init`` starts — CP-ALS of the mean-filled tensor, then random factors —
    and keeps the lowest observed error.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    Xf = slice_mean_fill(X, mask, None)
    Xw = np.where(mask, X, 0.0)
    W = mask.astype(np.float64)
    best: tuple[list[Array], list[float]] | None = None
    offset = 0
    for start in range(max(n_init, 1)):
        if start == 0:
            w0, factors, _ = cp_als(Xf, rank, 20, 1e-10, "svd", rng)
            factors = [factors[0] * w0, *factors[1:]]
        else:
            factors = cp_init(Xf, rank, "random", rng)
        errors: list[float] = []
        stop = False
        for it in range(n_iter):
            for n in range(X.ndim):
                A, b = _row_normal_equations(unfold(Xw, n), unfold(W, n), _other_rows(factors, n), rank)
                factors[n] = _solve_rows(A, b, ridge)
            errors.append(observed_error(X, cp_to_tensor(np.ones(rank), factors), mask))
            if notify(callback, offset + it, error=errors[-1], start=start,
                      state={"weights": np.ones(rank), "factors": list(factors)}):
                stop = True
                break
            if len(errors) > 1 and errors[-2] - errors[-1] < tol * max(errors[-2], 1e-300):
                break
        offset += len(errors)
        if best is None or errors[-1] < best[1][-1]:
            best = (factors, errors)
        if stop:
            break
    assert best is not None
    factors, errors = best
    nrm = [np.linalg.norm(U, axis=0) for U in factors]
    weights = np.prod(nrm, axis=0)
    factors = [U / np.where(s > 0, s, 1.0) for U, s in zip(factors, nrm, strict=True)]
    return weights, factors, errors


def weighted_tucker_als(
    X: Array,
    mask: Mask,
    ranks: list[int],
    n_iter: int = 50,
    tol: float = 1e-7,
    ridge: float = 1e-9,
    n_cg: int = 10,
    callback: Callback | None = None,
) -> tuple[Array, list[Array], list[float]]:
    """Weighted Tucker by ALS on the observed entries; returns ``(core, factors, errors)``."""
    core, factors = hosvd(slice_mean_fill(X, mask, None), ranks)
    Xw = np.where(mask, X, 0.0)
    W = mask.astype(np.float64)
    N = X.ndim
    errors: list[float] = []
    for it in range(n_iter):
        for n in range(N):
            B = multi_mode_dot(core, [None if m == n else factors[m] for m in range(N)])
            K = np.ascontiguousarray(unfold(B, n).T)  # (J, r_n)
            A, b = _row_normal_equations(unfold(Xw, n), unfold(W, n), _slicer(K), ranks[n])
            U = _solve_rows(A, b, ridge)
            Q, Rm = np.linalg.qr(U)
            factors[n] = Q
            core = np.moveaxis(np.tensordot(Rm, core, axes=(1, n)), 0, n)
        core = _core_cg(Xw, W, core, factors, n_cg)
        errors.append(observed_error(X, tucker_to_tensor(core, factors), mask))
        if notify(callback, it, error=errors[-1], state={"core": core, "factors": list(factors)}):
            break
        if len(errors) > 1 and errors[-2] - errors[-1] < tol * max(errors[-2], 1e-300):
            break
    return core, factors, errors


def _core_cg(Xw: Array, W: Array, core: Array, factors: list[Array], n_cg: int) -> Array:
    """A few CG steps on the core's normal equations ``Pᵀ(W ⊙ P G) = Pᵀ(W ⊙ X)``."""

    def op(G: Array) -> Array:
        return multi_mode_dot(W * tucker_to_tensor(G, factors), factors, transpose=True)

    b = multi_mode_dot(Xw, factors, transpose=True)
    G = core.copy()
    r = b - op(G)
    p = r.copy()
    rr = float(np.sum(r * r))
    for _ in range(n_cg):
        if rr <= 1e-30 * max(float(np.sum(b * b)), 1e-300):
            break
        Ap = op(p)
        alpha = rr / float(np.sum(p * Ap))
        G += alpha * p
        r -= alpha * Ap
        rr_new = float(np.sum(r * r))
        p = r + (rr_new / rr) * p
        rr = rr_new
    return G


def halrtc(
    T: Array,
    mask: Mask,
    alpha: list[float] | None = None,
    beta: float | None = None,
    rho: float = 1.05,
    max_iter: int = 500,
    tol: float = 1e-6,
    callback: Callback | None = None,
) -> tuple[Array, int]:
    """HaLRTC by ADMM exactly as ALGORITHMS.md §3; returns ``(X, iterations)``."""
    N = T.ndim
    a = np.full(N, 1.0 / N) if alpha is None else np.asarray(alpha, dtype=np.float64)
    if a.shape != (N,) or np.any(a < 0) or a.sum() <= 0:
        raise ValueError(f"alpha must be {N} non-negative weights, got {alpha}")
    a = a / a.sum()
    tnorm = float(np.linalg.norm(T[mask]))
    b = 1.0 / max(tnorm, 1e-300) if beta is None else float(beta)
    X = np.where(mask, T, float(T[mask].mean()))
    Ms = [np.zeros_like(T) for _ in range(N)]
    it = 0
    for it in range(1, max_iter + 1):
        X_prev = X
        Ys = [fold(svt(unfold(X - Ms[i] / b, i), a[i] / b), i, T.shape) for i in range(N)]
        X = np.mean([Y + Mi / b for Y, Mi in zip(Ys, Ms, strict=True)], axis=0)
        X = np.where(mask, T, X)
        for i in range(N):
            Ms[i] = Ms[i] + b * (Ys[i] - X)
        b *= rho
        change = float(np.linalg.norm(X - X_prev)) / max(tnorm, 1e-300)
        if notify(callback, it - 1, error=0.0, change=change, state={"tensor": X}):
            break
        if change < tol:
            break
    return X, it


class WeightedCP(TensorModel):
    """CP fitted to the observed entries only (row-wise weighted normal equations).

    Parameters: ``rank`` (None: from ``ratio`` as CP, :func:`~fitting.tensor.cp.cp_rank`),
    ``ratio`` (package size ÷ the tensor's), ``max_iter``, ``tol`` (relative error
    improvement to stop), ``ridge`` (relative Tikhonov term of each row solve), ``n_init``
    (starts; the best observed error wins), ``seed``, ``dtype``.
    """

    name = "wcp"
    _state = ("weights", "factors")
    handles_missing = True

    def __init__(
        self, rank: int | None = None, ratio: float | None = DEFAULT_RATIO, max_iter: int = 100,
        tol: float = 1e-7, ridge: float = 1e-9, n_init: int = 4, seed: int = 0,
        dtype: str = "float32",
    ) -> None:
        self.rank = rank
        self.ratio = ratio
        self.n_init = n_init
        self.max_iter = max_iter
        self.tol = tol
        self.ridge = ridge
        self.seed = seed
        self.dtype = dtype

    weights_: NDArray[Any]
    factors_: list[NDArray[Any]]

    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        r = cp_rank(shape, self.rank, self.ratio)
        E = entries(shape)
        ne = normal_equations_peak(shape, [r] * len(shape))
        peak = self._input_bytes(shape) + 8 * (9 * E + 4 * r * sum(shape)) + ne
        return Estimate(peak, self._package(r * (sum(shape) + 1), shape),
                        f"rank {r}; peak {gib(peak)}: 10 float64 copies of the {E}-entry "
                        f"tensor and {gib(ne)} of row normal equations")

    def _fit(self, X: Array, mask: Mask | None, callback: Callback | None) -> None:
        M = np.ones(X.shape, dtype=bool) if mask is None else mask
        self.weights_, self.factors_, self.errors_ = weighted_cp_als(
            X, M, cp_rank(X.shape, self.rank, self.ratio), self.max_iter, self.tol, self.ridge, np.random.default_rng(self.seed), callback,
            self.n_init,
        )

    _decompress = CP._decompress
    _gather = CP._gather


class WeightedTucker(TensorModel):
    """Tucker fitted to the observed entries only (weighted ALS + CG core update).

    Parameters: ``ranks`` (None: from ``ratio`` as Tucker,
    :func:`~fitting.tensor.tucker.budget_ranks`), ``ratio``, ``max_iter``, ``tol``,
    ``ridge``, ``n_cg`` (CG steps per core update), ``seed``, ``dtype``.
    """

    name = "wtucker"
    _state = ("core", "factors")
    handles_missing = True

    def __init__(
        self, ranks: list[int | None] | int | None = None, ratio: float | None = DEFAULT_RATIO,
        max_iter: int = 50, tol: float = 1e-7, ridge: float = 1e-9, n_cg: int = 10, seed: int = 0,
        dtype: str = "float32",
    ) -> None:
        self.ranks = ranks
        self.ratio = ratio
        self.max_iter = max_iter
        self.tol = tol
        self.ridge = ridge
        self.n_cg = n_cg
        self.seed = seed
        self.dtype = dtype

    core_: NDArray[Any]
    factors_: list[NDArray[Any]]

    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        ranks = budget_ranks(shape, self.ranks, self.ratio)
        E = entries(shape)
        design = max(E // s * r for s, r in zip(shape, ranks, strict=True))
        gram = max(min(s, E // s) ** 2 for s in shape)
        ne = normal_equations_peak(shape, ranks)
        peak = (self._input_bytes(shape) + 8 * (12 * E + 2 * design + 2 * gram
                                                + 4 * tucker_floats(shape, ranks)) + ne)
        return Estimate(peak, self._package(tucker_floats(shape, ranks), shape),
                        f"ranks {ranks}; peak {gib(peak)}: 13 float64 copies of the {E}-entry "
                        f"tensor, {design} design floats ×2, {gib(ne)} of row normal equations")

    def _fit(self, X: Array, mask: Mask | None, callback: Callback | None) -> None:
        M = np.ones(X.shape, dtype=bool) if mask is None else mask
        ranks = budget_ranks(X.shape, self.ranks, self.ratio)
        self.core_, self.factors_, self.errors_ = weighted_tucker_als(
            X, M, ranks, self.max_iter, self.tol, self.ridge, self.n_cg, callback
        )

    _decompress = Tucker._decompress
    _gather = Tucker._gather


class HaLRTC(TensorModel):
    """High-accuracy low-rank tensor completion (Liu 2009); stores the completed tensor.

    Parameters: ``alpha`` (per-mode weights, normalised; None = uniform),
    ``beta`` (initial ADMM penalty; None = ``1/‖T_Ω‖``), ``rho`` (penalty growth),
    ``max_iter``, ``tol``, ``seed`` (unused), ``dtype``.
    """

    name = "halrtc"
    _state = ("tensor",)
    handles_missing = True

    def __init__(
        self, alpha: list[float] | None = None, beta: float | None = None, rho: float = 1.05,
        max_iter: int = 500, tol: float = 1e-6, seed: int = 0, dtype: str = "float32",
    ) -> None:
        self.alpha = alpha
        self.beta = beta
        self.rho = rho
        self.max_iter = max_iter
        self.tol = tol
        self.seed = seed
        self.dtype = dtype

    tensor_: NDArray[Any]

    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        """No budget: the package is the completed tensor itself (ratio 1)."""
        E, N = entries(shape), len(shape)
        gram = max(min(s, E // s) ** 2 for s in shape)
        peak = self._input_bytes(shape) + 8 * ((3 * N + 12) * E + 2 * gram)
        return Estimate(peak, self._package(E, shape),
                        f"the completed tensor ({E} entries); peak {gib(peak)}: {3 * N + 13} "
                        "float64 copies of the tensor (ADMM's multipliers and iterates)")

    def _fit(self, X: Array, mask: Mask | None, callback: Callback | None) -> None:
        M = np.ones(X.shape, dtype=bool) if mask is None else mask
        self.tensor_, self.n_iter_ = halrtc(X, M, self.alpha, self.beta, self.rho, self.max_iter, self.tol, callback)

    def _decompress(self) -> NDArray[Any]:
        return self.tensor_.astype(self.compute_dtype)

    def _gather(self, idx: tuple[NDArray[np.intp], ...]) -> NDArray[Any]:
        return self.tensor_[idx].astype(self.compute_dtype)


class EM(TensorModel):
    """Expectation maximisation around any registry model.

    Parameters: ``inner`` (registry name of the model, e.g. "tucker"),
    ``inner_params`` (its parameters), ``max_iter`` (EM iterations), ``inner_iter``
    (warm-started sweeps of the inner model per EM iteration), ``tol`` (stop when
    the missing entries change by less than ``tol·‖X_Ω‖/√|Ω|`` in RMS),
    ``fill_modes`` (slices for the initial per-slice means; None = largest mode),
    ``ratio`` (the inner model's budget where ``inner_params`` does not set one; None:
    the inner model's default), ``seed``, ``dtype`` (passed to the inner model).

    A fit job that wraps a compression model in EM (:func:`fitting.registry.make_dense`)
    overrides these defaults with the model's ``em_defaults`` (``pca``: ``max_iter`` 1).
    """

    name = "em"
    handles_missing = True

    def __init__(
        self, inner: str = "tucker", inner_params: dict[str, Any] | None = None, max_iter: int = 50,
        inner_iter: int = 2, tol: float = 1e-5, fill_modes: list[int] | None = None,
        ratio: float | None = DEFAULT_RATIO, seed: int = 0, dtype: str = "float32",
    ) -> None:
        self.inner = inner
        self.inner_params = inner_params
        self.max_iter = max_iter
        self.inner_iter = inner_iter
        self.tol = tol
        self.fill_modes = fill_modes
        self.ratio = ratio
        self.seed = seed
        self.dtype = dtype

    model_: TensorModel

    def _make_inner(self) -> TensorModel:
        cls = TensorModel.model_class(self.inner)
        if issubclass(cls, EM):
            raise InvalidParams("EM cannot wrap EM", "inner")
        params = dict(self.inner_params or {})
        params.setdefault("seed", self.seed)
        if self.ratio is not None and "ratio" in inspect.signature(cls).parameters:
            params.setdefault("ratio", self.ratio)
        params["dtype"] = self.dtype
        try:
            return cls(**params)
        except TypeError as exc:
            raise InvalidParams(f"bad inner_params for {self.inner!r}: {exc}", "inner_params"
                                ) from None

    def check_params(self) -> None:
        super().check_params()
        self._make_inner().check_params()

    @property
    def slab_entries(self) -> int:  # type: ignore[override]
        """The inner model's (its ``decompress_slab`` is EM's)."""
        return TensorModel.model_class(self.inner).slab_entries

    @property
    def lean_input(self) -> bool:  # type: ignore[override]
        """An inner model with its own bounded-memory EM (``em_fit``) reads the input as
        given, as it does outside EM."""
        return hasattr(TensorModel.model_class(self.inner), "em_fit")

    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        """The inner model's, plus EM's filled tensor, reconstruction and their difference
        (three float64 copies) and the missing-entry mask; an inner model with its own
        ``em_fit`` (PCA) says its own (``em_estimate``)."""
        model = self._make_inner()
        if hasattr(model, "em_fit"):
            own = model.em_estimate(shape)  # type: ignore[attr-defined]
            return Estimate(own.peak_bytes, own.package_bytes,
                            f"EM around {self.inner}, blocked: {own.basis}")
        inner = model.estimate(shape)
        E = entries(shape)
        peak = inner.peak_bytes + 8 * 4 * E + 2 * E
        return Estimate(peak, inner.package_bytes,
                        f"EM around {self.inner} (+ {gib(8 * 4 * E)} of filled copies): "
                        f"{inner.basis}")

    def _fit(self, X: Array, mask: Mask | None, callback: Callback | None) -> None:
        model = self._make_inner()
        model.shape_ = X.shape
        if mask is None:
            model._fit(X, None, model.relay(callback, X.shape))  # the inner model's snapshots
            self.model_ = model
            self.n_iter_ = 0
            return
        if hasattr(model, "em_fit"):  # the same iteration in blocks (fitting/tensor/pca.py)
            self.n_iter_ = model.em_fit(self, X, mask, callback)
            self.model_ = model
            return
        missing = ~mask
        Xf = slice_mean_fill(X, mask, self.fill_modes)
        model._fit(Xf, None, None)
        model._loaded()  # cached quantities (e.g. STD's decoded dictionary) for _decompress
        scale = float(np.linalg.norm(X[mask])) / np.sqrt(mask.sum())
        it = 0
        for it in range(self.max_iter):
            Xh = np.asarray(model._decompress(), dtype=np.float64)
            change = float(np.sqrt(np.mean((Xh[missing] - Xf[missing]) ** 2))) / max(scale, 1e-300)
            Xf[missing] = Xh[missing]
            model.refit(Xf, self.inner_iter)
            err = observed_error(X, Xh, mask)
            if (notify(callback, it, error=err, change=change, state={"model": copy.copy(model)})
                    or change < self.tol):
                break
        self.model_ = model
        self.n_iter_ = it + 1

    def _cast(self) -> None:
        self.model_._cast()
        self.model_._loaded()

    def _decompress(self) -> NDArray[Any]:
        return self.model_._decompress()

    def _gather(self, idx: tuple[NDArray[np.intp], ...]) -> NDArray[Any]:
        return self.model_._gather(idx)

    def _decompress_slab(self, mode: int, lo: int, hi: int) -> NDArray[Any]:
        return self.model_._decompress_slab(mode, lo, hi)

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        self._check_fitted()
        return self.model_.to_arrays()

    @classmethod
    def from_arrays(cls, arrays: dict[str, NDArray[Any]], params: dict[str, Any]):  # type: ignore[no-untyped-def]
        obj = cls(**{k: v for k, v in params.items() if k != "model"})
        inner = obj._make_inner()
        obj.model_ = type(inner).from_arrays(arrays, inner.get_params())
        obj.shape_ = obj.model_.shape_
        return obj


class EMTucker(EM):
    """EM around Tucker (``inner_params``: Tucker's parameters, e.g. ``{"ranks": [...]}``)."""

    name = "em-tucker"

    def __init__(
        self, inner: str = "tucker", inner_params: dict[str, Any] | None = None, max_iter: int = 50,
        inner_iter: int = 2, tol: float = 1e-5, fill_modes: list[int] | None = None,
        ratio: float | None = DEFAULT_RATIO, seed: int = 0, dtype: str = "float32",
    ) -> None:
        super().__init__(inner, inner_params, max_iter, inner_iter, tol, fill_modes, ratio, seed,
                         dtype)


class EMCP(EM):
    """EM around CP (``inner_params``: CP's parameters, e.g. ``{"rank": 10}``)."""

    name = "em-cp"

    def __init__(
        self, inner: str = "cp", inner_params: dict[str, Any] | None = None, max_iter: int = 50,
        inner_iter: int = 2, tol: float = 1e-5, fill_modes: list[int] | None = None,
        ratio: float | None = DEFAULT_RATIO, seed: int = 0, dtype: str = "float32",
    ) -> None:
        super().__init__(inner, inner_params, max_iter, inner_iter, tol, fill_modes, ratio, seed,
                         dtype)

