"""Sparse coding: batch OMP, K-SVD, and the sparse tensor decomposition (STD).

**Batch OMP** (Rubinstein, Zibulevsky & Elad 2008). For unit-norm atoms ``D``
(``d × n``) and signals ``Y`` (``d × S``), with ``G = DᵀD`` and ``α⁰ = DᵀY``,
each signal greedily picks ``k`` atoms: ``j = argmax |α|`` over unchosen atoms,
then ``γ = G_II⁻¹ α⁰_I`` and ``α = α⁰ − G_{:,sel} γ``. Only Gram quantities are
used; ``G_II⁻¹`` grows by a rank-one block update (Schur complement). All
signals of a chunk advance together, so each step is a handful of batched
array operations.

**K-SVD** (Aharon, Elad & Bruckstein 2006), with the approximate atom update of
Rubinstein et al. applied to every atom at once: alternate batch OMP with, for all
atoms ``j`` (users ``ω``) from the same residual ``R``, ``E_j = R_ω + d_j x_{j,ω}``,
``d_j ← E_j x_j / ‖E_j x_j‖`` — together ``D ← normalise(R Xᵀ + D diag ‖x_j‖²)``, one
product per sweep instead of a loop over atoms (the codes are
recomputed by the OMP that follows), and with ``R Xᵀ = Y Xᵀ − D (X Xᵀ)`` not even the
residual is formed: its norms come from the OMP's Gram quantities. Unused atoms are
replaced by the worst-represented signals, a different one each. Optionally the sweeps
stop at a tolerance on the training error, and run on a bounded subsample of the
signals, all of which one OMP then codes. The signals are rows in the
working dtype (float32 for a float32 model; the Gram quantities stay float64), and
the "svd" start takes the leading left singular vectors by a randomised range
finder where a full SVD would be large.

**STD** (Ruiters & Klein 2009). The tensor is permuted to
``(atom modes A, split mode B, signal modes C)`` and unfolded to
``Y = T_{(AB) × C}``. Level 1: ``Y ≈ D₁ χ₁`` by K-SVD with ``k`` atoms per
signal. Level 2 (when ``split_mode`` is given) repeats along mode B of the
dictionary: ``D₁`` reshaped to ``A × (B·n₁)`` is ``≈ D₀ χ₂`` with ``k_2`` atoms
per column, so ``T ≈ D₀_{a j₂} χ₂_{j₂ b j₁} χ₁_{j₁ c}`` with sparse ``χ``.
After level 2 the signal codes are recomputed against the approximated
dictionary. Codes are stored as values (``dtype``) plus atom indices (smallest
unsigned type).

Random access: ``k`` multiply-adds per entry against the level-1 dictionary;
with two levels the level-1 dictionary is decoded once (``D₀ χ₂``, cached like
a texture a renderer uploads; its size is ``decoded_nbytes``, not part of
``nbytes``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .base import Callback, InvalidParams, TensorModel, index_dtype, notify
from .budget import (
    DEFAULT_RATIO,
    Estimate,
    budget_floats,
    clip,
    entries,
    gib,
    index_bytes,
    itemsize,
)
from .ops import EXACT_SVD_FLOPS, randomized_left_singular_vectors

Array = NDArray[np.float64]

#: what numpy's casting and fancy-indexing iterators allocate beside the arrays (estimate)
NUMPY_BUFFERS = 256 << 10


def batch_omp(D: Array, Y: Array, k: int, chunk: int = 256) -> tuple[NDArray[np.int64], Array]:
    """Sparse codes of the columns of ``Y`` over unit-norm atoms ``D``: ``(indices, values)`` (S × k)."""
    D = np.asarray(D, np.float64)
    idx, val, _ = _omp_gram(D.T @ D, np.asarray(Y, np.float64).T @ D, k, chunk)
    return idx, val


def _omp_rows(D: Array, Yt: NDArray[Any], k: int, chunk: int = 256) -> tuple[NDArray[np.int64], Array, Array]:
    """:func:`batch_omp` of the *rows* of ``Yt`` (S × d, the working dtype): ``DᵀY`` is one
    GEMM in that dtype (float32 halves its time and traffic); the Gram quantities, which
    the greedy selection and the small solves need exact, stay float64. Also returns what
    each code explains (:func:`_omp_gram`)."""
    D = np.asarray(D, np.float64)
    A0t = np.asarray(Yt @ D.astype(Yt.dtype, copy=False), np.float64)
    return _omp_gram(D.T @ D, A0t, k, chunk)


def _omp_gram(G: Array, A0t: Array, k: int, chunk: int) -> tuple[NDArray[np.int64], Array, Array]:
    """Batch OMP from ``G = DᵀD`` (n × n) and the correlations ``A0t = (DᵀY)ᵀ`` (S × n):
    ``(indices, values, explained)``, ``explained_s = ‖y_s‖² − ‖y_s − D x_s‖² = 2 x_sᵀ(Dᵀy_s)
    − x_sᵀ G x_s`` from the Gram quantities alone (no residual is formed): ``x·(a⁰_I + a_I)``
    with ``a`` the residual's correlations at the chosen atoms ``I``."""
    n = G.shape[0]
    S = A0t.shape[0]
    k = min(k, n)
    idx_out = np.zeros((S, k), dtype=np.int64)
    val_out = np.zeros((S, k))
    expl_out = np.zeros(S)
    for c0 in range(0, S, chunk):
        a0 = np.ascontiguousarray(A0t[c0 : c0 + chunk])  # (b, n)
        b = a0.shape[0]
        rows = np.arange(b)
        a = a0.copy()
        sel = np.zeros((b, k), dtype=np.int64)
        Gsel = np.zeros((b, k, n))  # the chosen atoms' Gram rows, gathered once each
        a0sel = np.zeros((b, k, 1))  # their initial correlations
        Ginv = np.zeros((b, k, k))
        gamma = np.zeros((b, 0, 1))
        for s in range(k):
            score = np.abs(a)
            if s:
                score[rows[:, None], sel[:, :s]] = -1.0
            j = score.argmax(axis=1)
            sel[:, s] = j
            Gsel[:, s] = G[j]
            a0sel[:, s, 0] = a0[rows, j]
            gjj = G[j, j]
            if s == 0:
                Ginv[:, 0, 0] = 1.0 / gjj
            else:
                g = Gsel[rows, :s, j][:, :, None]  # (b, s, 1): G[chosen, j]
                w = np.matmul(Ginv[:, :s, :s], g)  # (b, s, 1)
                delta = gjj - np.matmul(g.transpose(0, 2, 1), w)[:, 0, 0]
                # an atom in the span of the chosen ones (residual already zero) stays inert
                inv = np.where(delta > 1e-10 * gjj, 1.0 / np.maximum(delta, 1e-300), 0.0)
                Ginv[:, :s, :s] += np.matmul(w, w.transpose(0, 2, 1)) * inv[:, None, None]
                Ginv[:, :s, s] = -w[:, :, 0] * inv[:, None]
                Ginv[:, s, :s] = Ginv[:, :s, s]
                Ginv[:, s, s] = inv
            gamma = np.matmul(Ginv[:, : s + 1, : s + 1], a0sel[:, : s + 1])  # (b, s+1, 1)
            if s + 1 < k:  # the correlations of the residual, for the next pick
                a = a0 - np.matmul(gamma.transpose(0, 2, 1), Gsel[:, : s + 1])[:, 0]
        idx_out[c0 : c0 + b] = sel
        val_out[c0 : c0 + b] = gamma[:, :, 0]
        # 2 xᵀa0_I − xᵀG_II x = x·(a0_I + a_I), a_I the residual's correlations with the chosen atoms
        a_sel = (a0 - np.matmul(gamma.transpose(0, 2, 1), Gsel)[:, 0])[rows[:, None], sel]
        expl_out[c0 : c0 + b] = np.einsum("bk,bk->b", gamma[:, :, 0], a0sel[:, :, 0] + a_sel)
    return idx_out, val_out, expl_out


def codes_matrix(idx: NDArray[np.integer[Any]], val: NDArray[np.floating[Any]], n_atoms: int) -> sp.csc_matrix:
    """The sparse ``n_atoms × S`` code matrix of (indices, values) with ``k`` entries per column."""
    S, k = idx.shape
    return sp.csc_matrix(
        (val.ravel(), idx.ravel().astype(np.int64), np.arange(0, S * k + 1, k)), shape=(n_atoms, S)
    )


def _apply(D: NDArray[Any], idx: NDArray[Any], val: NDArray[Any]) -> NDArray[Any]:
    """``D @ X`` for sparse codes X."""
    X = codes_matrix(idx, val, D.shape[1])
    return np.asarray((X.T @ D.T).T)


def _dense_codes(idx: NDArray[Any], val: NDArray[Any], n_atoms: int, dtype: Any) -> NDArray[Any]:
    """The codes as a dense ``S × n_atoms`` array: with ``k/n ≳ 1/100`` the BLAS products
    with it beat scipy's single-threaded sparse × dense ones here (1.3 of 3.8 s of a fit)."""
    Xt = np.zeros((idx.shape[0], n_atoms), dtype)
    np.put_along_axis(Xt, idx.astype(np.intp), val.astype(dtype, copy=False), axis=1)
    return Xt


def _codes_times(idx: NDArray[Any], val: NDArray[Any], n_atoms: int, Yt: NDArray[Any]) -> NDArray[Any]:
    """``X Y`` (n × d, in ``Yt``'s dtype) for sparse codes ``X`` (n × S, ``k`` per signal) and
    the signals in the rows of ``Yt`` (S × d). Where the codes are sparse enough (``k/n ≤
    1/32``) scipy's sparse × dense product, which adds ``k`` rows of ``Yt`` per signal:
    1.4–2.2× faster than the dense product at n = 256, k = 8 on 4096 × 12288 and 8192 ×
    1728 signals; else the dense codes and BLAS, faster at n = 70, k = 4 (1.1×) and n = 64,
    k = 16 (1.5×)."""
    if 32 * idx.shape[1] <= n_atoms:
        return np.asarray(codes_matrix(idx, val.astype(Yt.dtype), n_atoms).tocsr() @ Yt)
    return np.asarray(_dense_codes(idx, val, n_atoms, Yt.dtype).T @ Yt)


def ksvd(
    Yt: NDArray[Any],
    n_atoms: int,
    k: int,
    n_iter: int = 10,
    init: str = "data",
    rng: np.random.Generator | None = None,
    callback: Callback | None = None,
    tol: float = 0.0,
) -> tuple[Array, NDArray[np.int64], Array, list[float]]:
    """K-SVD of the signals in the *rows* of ``Yt`` (S × d); returns ``(D, indices, values,
    errors)`` with unit-norm atoms ``D`` (d × n, float64) and ``errors`` the relative
    residual ``‖Y − D X‖ / ‖Y‖`` after each sweep.

    ``Yt`` stays in its dtype (float32 where the model stores float32) with a signal's
    samples contiguous, and no residual is formed: a sweep is the atom update of the module
    doc written without it, ``Dᵀ ← normalise(X Y − (X Xᵀ − diag‖x_j‖²) Dᵀ)`` (``X Y`` sparse
    × dense, :func:`_codes_times`), then batch OMP against the new atoms, whose Gram
    quantities give each signal's residual norm (:func:`_omp_gram`): two passes over ``Yt``
    a sweep (``X Y`` and ``Yᵀ D``) where forming ``R = Y − D X`` took a third product and
    four elementwise passes. An unused atom becomes the residual of a worst-represented
    signal, that row alone decoded.

    ``tol``: stop after the second sweep in a row whose relative change ``|e_prev − e| /
    e_prev`` of that error is below it (``e_prev`` the previous sweep's, the first sweep's
    against the initial coding). One calm sweep is not enough: on a planted dictionary
    (``test_sparse.py``) the error paused for one sweep (−0.09 %) before the sweeps found
    the last atoms and fell from 0.092 to 0.051. A larger change either way goes on (the
    approximate update may climb before it descends); 0 runs all ``n_iter``."""
    rng = rng if rng is not None else np.random.default_rng(0)
    S, d = Yt.shape
    D = _init_dictionary(Yt, n_atoms, init, rng)
    n_atoms = D.shape[1]
    y2 = np.einsum("ij,ij->i", Yt, Yt, dtype=np.float64)  # each signal's ‖y‖²
    ynorm2 = float(y2.sum())
    errors: list[float] = []
    idx, val, expl = _omp_rows(D, Yt, k)
    prev = float(np.sqrt(max(ynorm2 - float(expl.sum()), 0.0) / ynorm2)) if ynorm2 > 0 else 0.0
    Dt = np.ascontiguousarray(D.T)  # (n, d) float64: an atom contiguous
    calm = 0  # sweeps in a row that changed the error by less than tol
    for it in range(n_iter):
        # every atom at once from the same residual: d_j ∝ E_j x_j = R_ωᵀ x_j + d_j ‖x_j‖²,
        # i.e. Dᵀ ← normalise(X Rᵀ + diag ‖x_j‖² Dᵀ) with X Rᵀ = X Y − (X Xᵀ) Dᵀ
        C = codes_matrix(idx, val, n_atoms)
        XX = np.asarray((C @ C.T).toarray())  # the codes' n × n Gram, sparse × sparse
        sq = np.diag(XX).copy()
        Dn = np.asarray(_codes_times(idx, val, n_atoms, Yt), np.float64) - (XX - np.diag(sq)) @ Dt
        nrm = np.linalg.norm(Dn, axis=1)
        used = (sq > 0) & (nrm > 0)
        unused = np.nonzero(~used)[0]
        # each unused atom becomes the residual (before this update) of another of the
        # worst-represented signals; atoms beyond the signals' count stay as they are
        worst = np.argsort(-(y2 - expl))[: unused.size] if unused.size else np.zeros(0, np.intp)
        R = Yt[worst].astype(np.float64) - np.einsum("wk,wkd->wd", val[worst], Dt[idx[worst]])
        Dt[used] = Dn[used] / nrm[used, None]
        for j, r in zip(unused, R, strict=False):
            nr = float(np.linalg.norm(r))
            Dt[j] = r / nr if nr > 0 else rng.standard_normal(d) / np.sqrt(d)
        D = np.ascontiguousarray(Dt.T)
        idx, val, expl = _omp_rows(D, Yt, k)
        err = float(np.sqrt(max(ynorm2 - float(expl.sum()), 0.0) / ynorm2)) if ynorm2 > 0 else 0.0
        errors.append(err)
        if notify(callback, it, error=err, state={"dictionary": D, "idx": idx, "val": val}):
            break
        # converged: two sweeps in a row each changed the error by less than tol of it (one
        # alone may be a pause before the sweeps find better atoms; a rise goes on too)
        calm = calm + 1 if abs(prev - err) < tol * prev else 0
        if calm >= 2:
            break
        prev = err
    return np.ascontiguousarray(Dt.T), idx, val, errors


def _one_level_states(callback: Callback | None, drop: bool) -> Callback | None:
    """``callback`` for the level-1 K-SVD of :class:`STD`: its ``state`` completed with an
    empty second level (a one-level STD), or dropped (``drop``) where a second level
    follows the loop or the sweeps code a subsample of the signals (their iterates are no
    STD of the tensor yet)."""
    if callback is None:
        return None
    outer = callback

    def relayed(iteration: int, info: dict[str, Any]) -> bool | None:
        state = info.pop("state", None)
        if state is not None and not drop:
            n1 = state["dictionary"].shape[1]
            info["state"] = {**state, "idx": state["idx"].astype(index_dtype(n1)),
                             "idx2": np.zeros((0, 0), index_dtype(max(n1, 1))), "val2": np.zeros((0, 0))}
        return outer(iteration, info)

    return relayed


def _leading_left(Yt: NDArray[Any], r: int, power: int = 4) -> Array:
    """The ``r`` leading left singular vectors of ``Y = Ytᵀ`` (d × r, float64).

    Small problems (``d·S·min(d, S)`` multiply-adds up to ``EXACT_SVD_FLOPS``): the exact
    SVD. Large ones: :func:`~fitting.tensor.ops.randomized_left_singular_vectors`, and the
    sweeps that follow refine the atoms."""
    S, d = Yt.shape
    if float(d) * S * min(d, S) <= EXACT_SVD_FLOPS:
        U = np.linalg.svd(np.asarray(Yt, np.float64).T, full_matrices=False)[0]
        return np.asarray(U[:, :r])
    return randomized_left_singular_vectors(Yt.T, r, power)


def _init_dictionary(Yt: NDArray[Any], n_atoms: int, init: str, rng: np.random.Generator) -> Array:
    """The starting atoms (d × n_atoms, unit norm, float64) from the signals in the rows of ``Yt``."""
    S, d = Yt.shape
    if init == "svd":
        r = min(n_atoms, d, S)
        D = _leading_left(Yt, r)
        if r < n_atoms:
            D = np.hstack([D, rng.standard_normal((d, n_atoms - r))])
    elif init == "data":
        D = np.asarray(Yt[rng.choice(S, min(n_atoms, S), replace=False)], np.float64).T
        if S < n_atoms:
            D = np.hstack([D, rng.standard_normal((d, n_atoms - S))])
    else:
        raise ValueError(f"init must be 'data' or 'svd', got {init!r}")
    nrm = np.linalg.norm(D, axis=0)
    bad = nrm == 0
    D[:, bad] = rng.standard_normal((d, int(bad.sum())))
    return np.asarray(D / np.linalg.norm(D, axis=0))


class STD(TensorModel):
    """Sparse tensor decomposition (K-SVD dictionary + sparse codes, optionally two levels).

    Parameters: ``signal_modes`` (modes indexing the signals, default the largest
    mode), ``n_atoms`` and ``k`` (level-1 dictionary size and atoms per signal),
    ``split_mode`` (mode of the dictionary split off at level 2; None = one level),
    ``n_atoms_2`` and ``k_2`` (level-2 size and atoms per column), ``max_iter``
    (K-SVD sweeps per level, at most), ``tol`` (a level stops after two sweeps in a row
    that each changed its relative training error ``‖Y − D X‖ / ‖Y‖`` by less than ``tol``
    of it, :func:`ksvd`; 0: every sweep; the default 1e-3 stopped a 100-sweep fit at 26
    for 0.1 % more SER, and leaves the 10 sweeps of ``bench/std.py`` alone: the last
    of them still change the error by 0.5–4.5 %), ``max_signals``
    (None: each level's K-SVD sweeps all its signals; else at most that many, a draw fixed
    by ``seed``, and one batch OMP then codes them all, so the sweeps' cost stops growing
    with the signal count; ``errors_`` are then the subsample's), ``init`` ("data" or
    "svd"), ``seed``, ``dtype``; ``ratio``: package size ÷ the tensor's, used where
    ``n_atoms`` or ``k`` is None.

    Budget (one level; ``d`` rows per atom, ``S`` signals, ``q`` bytes a float, ``i`` an
    index): the package is ``d·n_atoms·q + S·k·(q + i)`` bytes of the ``ratio·d·S·q``
    allowed. ``n_atoms`` (None) takes at most a quarter of it: ``⌊ratio·S/4⌋`` clipped to
    [2, 256] and to ``S``; ``k`` (None) the rest: ``⌊(ratio·d·S·q − d·n_atoms·q) /
    (S·(q + i))⌋`` clipped to [1, min(n_atoms, d)].
    """

    name = "std"
    _state = ("dictionary", "idx", "val", "idx2", "val2")
    param_bounds = {**TensorModel.param_bounds, "tol": {"minimum": 0}}
    #: reads a float32 or float64 tensor as it is given: its one copy is the working-dtype
    #: signal matrix (the float64 copy ``fit`` made first took 0.55 s and 400 MB of a 201 MB
    #: float32 tensor, and casting it again 1 s more)
    lean_input = True

    def __init__(
        self, n_atoms: int | None = None, k: int | None = None, ratio: float | None = DEFAULT_RATIO,
        signal_modes: list[int] | None = None, split_mode: int | None = None, n_atoms_2: int = 32,
        k_2: int = 4, max_iter: int = 10, tol: float = 1e-3, max_signals: int | None = None,
        init: str = "data", seed: int = 0, dtype: str = "float32",
    ) -> None:
        self.n_atoms = n_atoms
        self.k = k
        self.ratio = ratio
        self.signal_modes = signal_modes
        self.split_mode = split_mode
        self.n_atoms_2 = n_atoms_2
        self.k_2 = k_2
        self.max_iter = max_iter
        self.tol = tol
        self.max_signals = max_signals
        self.init = init
        self.seed = seed
        self.dtype = dtype

    dictionary_: NDArray[Any]  # level 1 (one level) or level 2 (D₀)
    idx_: NDArray[Any]  # signal codes
    val_: NDArray[Any]
    idx2_: NDArray[Any]  # dictionary codes (two levels; empty otherwise)
    val2_: NDArray[Any]

    def check_params(self) -> None:
        super().check_params()
        if not self.tol >= 0:
            raise InvalidParams(f"tol must be >= 0, got {self.tol!r}", "tol")
        if self.max_signals is not None and self.max_signals < 1:
            raise InvalidParams(f"max_signals must be None or >= 1, got {self.max_signals!r}", "max_signals")

    def _layout(self, shape: tuple[int, ...]) -> tuple[list[int], list[int], list[int]]:
        nd = len(shape)
        sig = list(self.signal_modes) if self.signal_modes is not None else [int(np.argmax(shape))]
        split = [] if self.split_mode is None else [self.split_mode % nd]
        if set(sig) & set(split) or not all(0 <= m < nd for m in sig) or len(set(sig)) != len(sig):
            raise ValueError(f"bad signal_modes {sig} / split_mode {self.split_mode} for {nd} modes")
        atoms = [m for m in range(nd) if m not in sig and m not in split]
        if not atoms:
            raise ValueError("no mode left for the dictionary atoms")
        return atoms, split, sig

    def _sizes(self, shape: tuple[int, ...]) -> tuple[int, int, int]:
        """``(a, b, S)``: rows of an atom's modes, of the split mode, and the signals."""
        atoms, split, sig = self._layout(shape)
        return (int(np.prod([shape[m] for m in atoms])), int(np.prod([shape[m] for m in split])),
                int(np.prod([shape[m] for m in sig])))

    def resolved(self, shape: tuple[int, ...]) -> tuple[int, int]:
        """``(n_atoms, k)`` that ``fit`` uses on ``shape``: the given ones, else the budget's."""
        a, b, S = self._sizes(shape)
        d = a * b
        n_atoms, k = self.n_atoms, self.k
        if (n_atoms is None or k is None) and self.ratio is None:
            raise ValueError("std needs n_atoms and k, or a ratio")
        if n_atoms is None:
            n_atoms = clip(float(self.ratio or 0) * S / 4, 2, min(256, max(S, 2)))
        if k is None:
            q, i = itemsize(self.dtype), index_bytes(n_atoms)
            room = budget_floats(shape, float(self.ratio or 0)) * q - d * n_atoms * q
            k = clip(room / (S * (q + i)), 1, max(1, min(n_atoms, d)))
        if n_atoms < 1 or k < 1:
            raise ValueError(f"n_atoms and k must be positive, got {n_atoms}, {k}")
        return int(n_atoms), int(k)

    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        a, b, S = self._sizes(shape)
        d = a * b
        n, k = self.resolved(shape)
        k1 = min(k, n, d)
        q = itemsize(self.dtype)
        codes = S * k1 * (q + index_bytes(n))
        if self.split_mode is None:
            package = self._package(d * n, shape, codes)
        else:
            n2, k2 = self.n_atoms_2, min(self.k_2, self.n_atoms_2, a)
            package = self._package(a * n2, shape, codes + b * n * k2 * (q + index_bytes(n2)))
        E = entries(shape)
        wq = 8 if self.dtype == "float64" else 4
        m = S if self.max_signals is None else min(S, int(self.max_signals))

        def level(S_: int, d_: int, n_: int, k_: int) -> int:
            """A K-SVD's or a coding's arrays beside the signals: ``DᵀY`` in the working dtype
            and float64, the dense codes, the codes (indices, values, explained norms); the
            atoms (float64 and working-dtype copies, ``X Y`` twice, its update); batch OMP's
            per-chunk Gram rows, scores and inverses (chunks of 256 signals: they stay in
            cache, 2.6× faster than 1024 at n = 256); the codes' Gram."""
            kk, c = min(k_, n_, d_), min(S_, 256)
            return ((2 * wq + 8) * S_ * n_ + 24 * S_ * kk + (48 + wq) * n_ * d_
                    + 8 * (c * n_ * (kk + 4) + c * kk * kk + 2 * n_ * n_))

        one = level(S, d, n, k1)  # the sweeps, or (subsampled) the coding of all signals
        if self.init == "svd" and float(d) * m * min(d, m) <= EXACT_SVD_FLOPS:
            one += 16 * m * d + 8 * min(d, m) * (d + m)  # the exact SVD: a float64 copy, LAPACK's, U and Vt
        elif self.init == "svd":  # the range finder's probes, bases, QR copies and projection
            one += 8 * min(2 * n + 10, d, m) * (5 * m + 3 * d)
        two = 0 if self.split_mode is None else 24 * d * n + level(b * n, a, self.n_atoms_2, self.k_2)
        # the signals in the working dtype (the tensor is read as given: lean_input), the
        # subsample the sweeps run on, the larger of the two levels' arrays, and numpy's
        # iteration buffers (measured: 134 KB for the cast einsum of ‖y‖², 119 KB for batch
        # OMP on 240 signals; what a small tensor's peak is made of)
        peak = (self._input_bytes(shape) + wq * E + (wq * m * d if m < S else 0) + max(one, two)
                + NUMPY_BUFFERS)
        return Estimate(peak, package,
                        f"{n} atoms of {d} rows, {k1} per signal, {S} signals"
                        f"{f' ({m} learnt on)' if m < S else ''}; peak {gib(peak)}: one working copy "
                        f"of the {E}-entry tensor and 3 × {n} × {S} atom correlations")

    def _input_bytes(self, shape: tuple[int, ...]) -> int:
        """Nothing: a float32 or float64 tensor is read as given (``lean_input``; a tensor of
        another dtype is copied to float64 first, 8 B an entry, not counted)."""
        return 0

    def _fit(self, X: Array, mask: NDArray[np.bool_] | None, callback: Callback | None) -> None:
        atoms, split, sig = self._layout(X.shape)
        n_atoms, k = self.resolved(X.shape)
        rng = np.random.default_rng(self.seed)
        a = int(np.prod([X.shape[m] for m in atoms]))
        b = int(np.prod([X.shape[m] for m in split]))
        # signals as rows (a signal's a·b samples contiguous), in the working dtype: one
        # copy, from the tensor as given (lean_input), permuted and cast in one pass
        Yt = np.ascontiguousarray(X.transpose(sig + atoms + split), dtype=self.compute_dtype).reshape(-1, a * b)
        D1, idx, val, errs = self._learn(Yt, n_atoms, k, rng, callback, code_all=not split)
        n1 = D1.shape[1]
        if not split:
            self.dictionary_, self.idx_, self.val_ = D1, idx, val
            self.idx2_, self.val2_ = np.zeros((0, 0), np.int64), np.zeros((0, 0))
        else:
            Y2t = np.ascontiguousarray(D1.reshape(a, b * n1).T)  # the (b, j₁) columns as rows
            D0, idx2, val2, _ = self._learn(Y2t, self.n_atoms_2, self.k_2, rng, None, code_all=True)
            D1h = _apply(D0, idx2, val2).reshape(a * b, n1)
            nrm = np.linalg.norm(D1h, axis=0)
            nrm[nrm == 0] = 1.0
            val2 = val2 / np.tile(nrm, b)[:, None]  # column (b, j1) of χ₂ scaled by 1/ν_{j1}
            idx, val, _ = _omp_rows(D1h / nrm, Yt, k)
            self.dictionary_, self.idx_, self.val_, self.idx2_, self.val2_ = D0, idx, val, idx2, val2
        self.idx_ = self.idx_.astype(index_dtype(n1))
        self.idx2_ = self.idx2_.astype(index_dtype(max(self.dictionary_.shape[1], 1)))
        self.errors_ = errs

    def _learn(self, Yt: NDArray[Any], n_atoms: int, k: int, rng: np.random.Generator,
               callback: Callback | None, code_all: bool) -> tuple[Array, NDArray[np.int64], Array, list[float]]:
        """One level's K-SVD of the signals in the rows of ``Yt``: on all of them, or, where
        there are more than ``max_signals``, on that many drawn without replacement (from
        ``rng``: the seed fixes them), and then (``code_all``) one batch OMP of every signal
        against the learnt atoms. ``callback`` sees the sweeps' errors, and their states
        only where they are a one-level STD of the whole tensor."""
        S = Yt.shape[0]
        m = self.max_signals
        if m is None or S <= m:
            return ksvd(Yt, n_atoms, k, self.max_iter, self.init, rng,
                        _one_level_states(callback, not code_all), self.tol)
        train = np.sort(rng.choice(S, int(m), replace=False))
        D, idx, val, errs = ksvd(np.ascontiguousarray(Yt[train]), n_atoms, k, self.max_iter, self.init, rng,
                                 _one_level_states(callback, True), self.tol)
        if code_all:
            idx, val, _ = _omp_rows(D, Yt, k)
        return D, idx, val, errs

    def _loaded(self) -> None:
        dt = self.compute_dtype
        if self.idx2_.size:  # decode D₁ = D₀ χ₂, reshaped (A·B) × n₁
            D1 = _apply(self.dictionary_.astype(dt), self.idx2_, self.val2_.astype(dt))
            _atoms, split, _sig = self._layout(self.shape_)
            n1 = self.idx2_.shape[0] // int(np.prod([self.shape_[m] for m in split]))
            self._decoded = np.ascontiguousarray(D1.reshape(-1, n1))
        else:
            self._decoded = np.ascontiguousarray(self.dictionary_.astype(dt))

    @property
    def decoded_nbytes(self) -> int:
        """Bytes of the decoded level-1 dictionary used for decompression."""
        return int(self._decoded.nbytes)

    def _decompress(self) -> NDArray[Any]:
        dt = self.compute_dtype
        atoms, split, sig = self._layout(self.shape_)
        Y = _apply(self._decoded, self.idx_, self.val_.astype(dt)).astype(dt, copy=False)
        perm = atoms + split + sig
        return Y.reshape([self.shape_[m] for m in perm]).transpose(np.argsort(perm))

    def _gather(self, idx: tuple[NDArray[np.intp], ...]) -> NDArray[Any]:
        dt = self.compute_dtype
        atoms, split, sig = self._layout(self.shape_)
        rowm = atoms + split
        r = np.ravel_multi_index([idx[m] for m in rowm], [self.shape_[m] for m in rowm])
        c = np.ravel_multi_index([idx[m] for m in sig], [self.shape_[m] for m in sig])
        atoms_i = self.idx_[c].astype(np.intp)
        V = self.val_[c].astype(dt)
        return np.einsum("nk,nk->n", self._decoded[r[:, None], atoms_i], V)
