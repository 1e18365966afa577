"""Clustered tensor approximation: CTA (Tsai 2006) and K-CTA (Tsai 2009/2012).

The slices of one mode ``m`` (e.g. texels) are the objects clustered. With
``S = X_(m)`` (slice ``i`` is row ``x_i``, length ``J``), cluster ``c`` holds a
Tucker model of its slices, written as an orthonormal basis
``B_c = (⊗_{o≠m} U_{c,o}) G_{c,(0)}ᵀ`` (``J × r_m``; the core's mode-0 unfolding
is kept with orthonormal rows, so ``B_cᵀB_c = I``). Slice ``i`` is
``x_i ≈ Σ_{c∈S_i} B_c u_{i,c}`` with ``|S_i| = k`` (``k = 1`` for CTA).

- **CTA**: labels from k-means on the rows of ``S``; one Tucker (HOSVD + HOOI)
  per cluster; then repeat: reassign every slice to the cluster with the
  smallest error ``‖x_i‖² − ‖B_cᵀx_i‖²``, refit the Tuckers, until no label
  changes. An emptied cluster is re-seeded with the worst-represented slice.
- **K-CTA**: initialised by the same single CTA step; then repeat: (1) per
  slice, orthogonal matching pursuit over the cluster bases (pick the cluster
  whose basis captures most of the residual, ``argmax ‖B_cᵀr‖²``, then solve
  jointly for the coefficients in all chosen clusters), vectorised over slices
  with the block Gram matrix ``B_cᵀB_d``; (2) for each cluster in turn, refit
  its Tucker to the residual of the other clusters on its slices. With k = 1
  this is exactly CTA.

Stored: per-cluster cores (``n × r_m × r_o…``, zero padded), per-cluster
factors of the other modes (``n × I_o × r_o``), per slice the ``k`` cluster
indices (small unsigned ints) and ``k × r_m`` coefficients. Random access to
one entry costs ``k · prod(cluster ranks)`` multiply-adds.
"""

from __future__ import annotations

import copy
import math
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .base import Callback, TensorModel, index_dtype, notify
from .budget import (
    DEFAULT_RATIO,
    Estimate,
    budget_floats,
    entries,
    gib,
    grow_ranks,
    index_bytes,
    itemsize,
)
from .ops import kmeans, multi_mode_dot, unfold
from .tucker import hooi, resolve_ranks, tucker_gather_rows

Array = NDArray[np.float64]


class _Cluster:
    """One cluster's Tucker model in basis form."""

    def __init__(self, core: Array, factors: list[Array]) -> None:
        self.core = core  # (r_m, r_o...) with orthonormal rows of its mode-0 unfolding
        self.factors = factors  # other modes

    def basis(self) -> Array:
        """``B_c`` (J × r_m), orthonormal columns."""
        B = multi_mode_dot(self.core, [None, *self.factors])
        return np.ascontiguousarray(unfold(B, 0).T)


def _fit_cluster(S_c: Array, other_shape: tuple[int, ...], ranks: list[int], n_iter: int) -> _Cluster:
    """Tucker of the slices ``S_c`` (rows), returned with an orthonormal basis."""
    T = S_c.reshape((S_c.shape[0], *other_shape))
    r = resolve_ranks(T.shape, ranks)
    r[0] = min(r[0], int(np.prod(r[1:])))
    core, factors, _ = hooi(T, r, n_iter)
    G0 = unfold(core, 0).T  # (prod r_o, r_m)
    Q, _ = np.linalg.qr(G0)
    return _Cluster(np.ascontiguousarray(Q.T).reshape(core.shape), factors[1:])


def _fit_clusters(
    S: Array, labels: NDArray[np.int64], n: int, other_shape: tuple[int, ...], ranks: list[int], n_iter: int
) -> list[_Cluster]:
    return [_fit_cluster(S[labels == c], other_shape, ranks, n_iter) for c in range(n)]


def _stack_bases(clusters: list[_Cluster], r: int) -> Array:
    """``(n, J, r)`` bases, zero padded to ``r`` columns."""
    J = clusters[0].basis().shape[0]
    Bs = np.zeros((len(clusters), J, r))
    for c, cl in enumerate(clusters):
        B = cl.basis()
        Bs[c, :, : B.shape[1]] = B
    return Bs


def _reassign(S: Array, sq: Array, Bs: Array) -> tuple[NDArray[np.int64], Array]:
    """CTA step: label of least error, emptied clusters re-seeded; returns labels, errors."""
    n = Bs.shape[0]
    P = np.einsum("ij,cjr->icr", S, Bs, optimize=True)
    err = sq[:, None] - np.einsum("icr,icr->ic", P, P)
    new = err.argmin(axis=1)
    best = err[np.arange(len(new)), new]
    _reseed(new, best.copy(), n)
    return new, best


def _reseed(labels: NDArray[np.int64], residual: Array, n: int) -> None:
    """Give every cluster nobody chose the worst-represented slice (in place, last slot)."""
    last = labels if labels.ndim == 1 else labels[:, -1]
    for c in range(n):
        if not np.any(labels == c):
            worst = int(residual.argmax())
            last[worst] = c
            residual[worst] = -np.inf


def _pack(
    clusters: list[_Cluster], r_m: int
) -> tuple[Array, list[Array]]:
    """Stack cluster cores (zero padded along mode 0) and factors."""
    n = len(clusters)
    shape = [max(cl.core.shape[d] for cl in clusters) for d in range(clusters[0].core.ndim)]
    shape[0] = r_m
    cores = np.zeros((n, *shape))
    for c, cl in enumerate(clusters):
        region: tuple[int | slice, ...] = (c, *(slice(0, s) for s in cl.core.shape))
        cores[region] = cl.core
    factors = []
    for o in range(len(clusters[0].factors)):
        I_o = clusters[0].factors[o].shape[0]
        F = np.zeros((n, I_o, shape[o + 1]))
        for c, cl in enumerate(clusters):
            F[c, :, : cl.factors[o].shape[1]] = cl.factors[o]
        factors.append(F)
    return cores, factors


def clustered_floats(shape: tuple[int, ...], m: int, n: int, k: int, ranks: list[int]) -> int:
    """Stored floats of ``n`` clusters along mode ``m`` with per-mode ``ranks`` (original
    mode order) and ``k`` clusters per slice: cores ``n · r_m · Π_o r_o``, factors
    ``n · Σ_o I_o r_o``, coefficients ``I_m · k · r_m``."""
    other = [o for o in range(len(shape)) if o != m]
    core = ranks[m] * math.prod(ranks[o] for o in other)
    return n * (core + sum(shape[o] * ranks[o] for o in other)) + shape[m] * k * ranks[m]


class _ClusteredBase(TensorModel):
    """Shared storage and decompression of CTA and K-CTA.

    Budget: where ``ranks`` is None and ``ratio`` is set, the per-mode cluster ranks grow
    (:func:`~fitting.tensor.budget.grow_ranks`) while :func:`clustered_floats` stays
    within ``ratio × entries`` (with ``r_m ≤ Π_o r_o``, the most a cluster's core can
    use); ``n_clusters`` (at most the slices) and ``k`` stay as given."""

    _state = ("cores", "factors", "assign", "coef")

    mode: int
    n_clusters: int
    ratio: float | None
    ranks: list[int | None] | int | None
    cores_: NDArray[Any]
    factors_: list[NDArray[Any]]
    assign_: NDArray[Any]  # (I_m, k)
    coef_: NDArray[Any]  # (I_m, k, r_m)

    def _k(self) -> int:
        return 1

    def _mode(self, ndim: int) -> int:
        m = self.mode if self.mode >= 0 else ndim + self.mode
        if not 0 <= m < ndim:
            raise ValueError(f"mode {self.mode} out of range for {ndim} modes")
        return m

    def resolved_ranks(self, shape: tuple[int, ...]) -> list[int]:
        """Per-mode cluster ranks (original mode order) that ``fit`` uses on ``shape``."""
        m = self._mode(len(shape))
        if self.n_clusters < 1:
            raise ValueError("n_clusters must be positive")
        if self.ranks is not None or self.ratio is None:
            return resolve_ranks(shape, self.ranks)
        n, k = min(self.n_clusters, shape[m]), min(self._k(), self.n_clusters)
        other = [o for o in range(len(shape)) if o != m]
        caps = [min(s, math.prod(shape[o] for o in other)) if i == m else s
                for i, s in enumerate(shape)]

        index_floats = shape[m] * k * index_bytes(n) / itemsize(self.dtype)  # the labels

        def cost(r: list[int]) -> float:
            if r[m] > math.prod(r[o] for o in other):
                return math.inf
            return clustered_floats(shape, m, n, k, r) + index_floats

        return grow_ranks(caps, cost, budget_floats(shape, self.ratio))

    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        m = self._mode(len(shape))
        ranks = self.resolved_ranks(shape)
        n, k = min(self.n_clusters, shape[m]), min(self._k(), self.n_clusters)
        E, I_m = entries(shape), shape[m]
        J, r = E // I_m, ranks[m]
        floats = clustered_floats(shape, m, n, k, ranks)
        # S and its squares, the stacked bases (n × J × r) twice, every slice's assigned
        # bases gathered (I_m × k × J × r), projections I_m × n × r, K-CTA's block Gram,
        # and one cluster's HOOI (5 tensor copies of its slices, at most all of them)
        work = (7 * E + 3 * n * J * r + k * E * r + 3 * I_m * n * r
                + (n * r) ** 2 + 2 * I_m * (k * r) ** 2 + 2 * min(J, I_m) ** 2)
        peak = self._input_bytes(shape) + 8 * work
        return Estimate(peak, self._package(floats, shape, I_m * k * index_bytes(n)),
                        f"{n} clusters along mode {m}, ranks {ranks}, {k} per slice; peak "
                        f"{gib(peak)}: 7 float64 copies of the {E}-entry tensor and every "
                        f"slice's {k} basis(es) gathered ({k}·{E}·{r} floats)")

    def _check(self, X: Array) -> tuple[int, list[int]]:
        m = self._mode(X.ndim)
        ranks = self.resolved_ranks(X.shape)
        return m, [ranks[m], *(r for o, r in enumerate(ranks) if o != m)]

    def _store(self, clusters: list[_Cluster], assign: NDArray[np.int64], coef: Array, r_m: int) -> None:
        self.cores_, self.factors_ = _pack(clusters, r_m)
        self.assign_ = assign.astype(index_dtype(len(clusters)))
        self.coef_ = coef

    def _stored_coef(self, clusters: list[_Cluster], assign: NDArray[np.int64], coef: Array,
                     r_m: int) -> dict[str, Any]:
        """The learnt attributes :meth:`_store` would set (an iteration's snapshot state)."""
        clone = copy.copy(self)
        clone._store(clusters, assign, coef.copy(), r_m)
        return {k: getattr(clone, k + "_") for k in self._state}

    def _stored(self, S: Array, clusters: list[_Cluster], labels: NDArray[np.int64],
                r_m: int) -> dict[str, Any]:
        """:meth:`_stored_coef` of one cluster per slice, its coefficients projected."""
        coef = np.einsum("ij,ijr->ir", S, _stack_bases(clusters, r_m)[labels], optimize=True)
        return self._stored_coef(clusters, labels[:, None], coef[:, None, :], r_m)

    def _other(self) -> list[int]:
        m = self.mode % len(self.shape_)
        return [o for o in range(len(self.shape_)) if o != m]

    def _decompress(self) -> NDArray[Any]:
        dt = self.compute_dtype
        m = self.mode % len(self.shape_)
        other = self._other()
        I_m = self.shape_[m]
        S = np.zeros((I_m, int(np.prod([self.shape_[o] for o in other]))), dtype=dt)
        cores = self.cores_.astype(dt)
        coef = self.coef_.astype(dt)
        assign = self.assign_.astype(np.intp)
        for c in range(cores.shape[0]):
            rows, slots = np.nonzero(assign == c)
            if rows.size == 0:
                continue
            Bt = multi_mode_dot(cores[c], [None, *(F[c].astype(dt) for F in self.factors_)])
            S[rows] += coef[rows, slots] @ Bt.reshape(Bt.shape[0], -1).astype(dt)
        shape = [I_m, *(self.shape_[o] for o in other)]
        return np.moveaxis(S.reshape(shape), 0, m)

    #: Largest decoded cluster bases kept for random access (bytes); above it, each access
    #: decodes through the clusters' Tucker factors.
    BASES_CACHE_BYTES = 64 << 20

    def _loaded(self) -> None:
        """Decode every cluster's basis once, ``(clusters, J, r_m)`` with ``J`` the other
        modes in C order, as a renderer keeps them: random access is then a PCA-like gather
        of ``k`` basis rows per entry instead of a Tucker contraction per cluster."""
        dt = self.compute_dtype
        n_c, r_m = self.cores_.shape[0], self.cores_.shape[1]
        J = int(np.prod([self.shape_[o] for o in self._other()]))
        self._bases: NDArray[Any] | None = None
        if n_c * J * r_m * np.dtype(dt).itemsize > self.BASES_CACHE_BYTES:
            return
        bases = np.empty((n_c, J, r_m), dtype=dt)
        for c in range(n_c):
            Bt = multi_mode_dot(self.cores_[c].astype(dt),
                                [None, *(F[c].astype(dt) for F in self.factors_)])
            bases[c] = Bt.reshape(Bt.shape[0], -1).T
        self._bases = bases

    def _gather(self, idx: tuple[NDArray[np.intp], ...]) -> NDArray[Any]:
        dt = self.compute_dtype
        m = self.mode % len(self.shape_)
        other = self._other()
        im = idx[m]
        bases = getattr(self, "_bases", None)
        if bases is not None:
            j = np.ravel_multi_index([idx[o] for o in other], [self.shape_[o] for o in other])
            assign = self.assign_[im].astype(np.intp)  # (n, k)
            rows = bases[assign, j[:, None]]  # (n, k, r_m)
            return np.einsum("nkr,nkr->n", rows, self.coef_[im].astype(dt, copy=False))
        out = np.zeros(im.shape[0], dtype=dt)
        assign = self.assign_.astype(np.intp)[im]  # (n, k)
        for c in range(self.cores_.shape[0]):
            e, slot = np.nonzero(assign == c)
            if e.size == 0:
                continue
            rows0 = self.coef_[im[e], slot]
            vals = tucker_gather_rows(
                self.cores_[c], rows0.astype(dt), [F[c] for F in self.factors_], [idx[o][e] for o in other]
            )
            out[e] += vals  # an entry meets each cluster at most once
        return out


def _cta_init(
    S: Array, n: int, other_shape: tuple[int, ...], ranks: list[int], n_iter: int, rng: np.random.Generator
) -> tuple[NDArray[np.int64], list[_Cluster]]:
    """k-means on the unrolled slices, then one Tucker per cluster (the single CTA step)."""
    labels = kmeans(S, n, rng)
    return labels, _fit_clusters(S, labels, int(labels.max()) + 1, other_shape, ranks, n_iter)


class CTA(_ClusteredBase):
    """Clustered tensor approximation along ``mode``.

    Parameters: ``n_clusters``, ``mode`` (the clustered mode), ``ranks`` (per-mode
    Tucker ranks of every cluster; ``ranks[mode]`` is the coefficient length per
    slice; None: from ``ratio``, or full where ``ratio`` is None too), ``ratio``
    (package size ÷ the tensor's, see :class:`_ClusteredBase`), ``max_iter`` (reassignment rounds), ``tucker_iter`` (HOOI sweeps per
    cluster fit), ``seed`` (k-means), ``dtype``.
    """

    name = "cta"

    def __init__(
        self, n_clusters: int = 8, mode: int = 0, ranks: list[int | None] | int | None = None,
        ratio: float | None = DEFAULT_RATIO, max_iter: int = 10, tucker_iter: int = 5,
        seed: int = 0, dtype: str = "float32",
    ) -> None:
        self.n_clusters = n_clusters
        self.mode = mode
        self.ranks = ranks
        self.ratio = ratio
        self.max_iter = max_iter
        self.tucker_iter = tucker_iter
        self.seed = seed
        self.dtype = dtype

    def _fit(self, X: Array, mask: NDArray[np.bool_] | None, callback: Callback | None) -> None:
        m, ranks = self._check(X)
        S = unfold(X, m)
        other_shape = tuple(s for o, s in enumerate(X.shape) if o != m)
        sq = np.einsum("ij,ij->i", S, S)
        labels, clusters = _cta_init(S, self.n_clusters, other_shape, ranks, self.tucker_iter,
                                     np.random.default_rng(self.seed))
        r_m = ranks[0]
        self.n_iter_ = 0
        for it in range(self.max_iter):
            self.n_iter_ = it + 1
            new, best = _reassign(S, sq, _stack_bases(clusters, r_m))
            if notify(callback, it, error=float(np.sqrt(max(best.sum(), 0.0) / sq.sum())),
                      state=partial(self._stored, S, clusters, new, r_m)):
                break
            if np.array_equal(new, labels):
                break
            labels = new
            clusters = _fit_clusters(S, labels, len(clusters), other_shape, ranks, self.tucker_iter)
        Bs = _stack_bases(clusters, r_m)
        coef = np.einsum("ij,ijr->ir", S, Bs[labels], optimize=True)
        self._store(clusters, labels[:, None], coef[:, None, :], r_m)
        self.labels_ = labels


class KCTA(_ClusteredBase):
    """K-clustered tensor approximation: each slice of ``mode`` in ``k`` of ``n_clusters``.

    Parameters as :class:`CTA` plus ``k`` (clusters per slice).
    """

    name = "kcta"

    def _k(self) -> int:
        return max(1, int(self.k))

    def __init__(
        self, n_clusters: int = 8, k: int = 2, mode: int = 0, ranks: list[int | None] | int | None = None,
        ratio: float | None = DEFAULT_RATIO, max_iter: int = 10, tucker_iter: int = 5,
        seed: int = 0, dtype: str = "float32",
    ) -> None:
        self.n_clusters = n_clusters
        self.k = k
        self.mode = mode
        self.ranks = ranks
        self.ratio = ratio
        self.max_iter = max_iter
        self.tucker_iter = tucker_iter
        self.seed = seed
        self.dtype = dtype

    def _fit(self, X: Array, mask: NDArray[np.bool_] | None, callback: Callback | None) -> None:
        m, ranks = self._check(X)
        S = unfold(X, m)
        I_m = S.shape[0]
        other_shape = tuple(s for o, s in enumerate(X.shape) if o != m)
        sq = np.einsum("ij,ij->i", S, S)
        labels, clusters = _cta_init(S, self.n_clusters, other_shape, ranks, self.tucker_iter,
                                     np.random.default_rng(self.seed))
        n = len(clusters)
        k = min(self.k, n)
        if k < 1:
            raise ValueError("k must be positive")
        r = ranks[0]
        assign = labels[:, None]
        coef = np.zeros((I_m, k, r))
        self.n_iter_ = 0
        for it in range(self.max_iter):
            self.n_iter_ = it + 1
            Bs = _stack_bases(clusters, r)
            new, coef = self._omp(S, Bs, k)
            res_sq = sq - np.einsum("ikr,ikr->i", coef, coef)
            _reseed(new, res_sq.copy(), n)  # clusters nobody chose, as CTA does
            changed = not np.array_equal(new, assign)
            assign = new
            coef = self._coefficients(S, Bs, assign)
            if notify(callback, it, error=float(np.sqrt(max(res_sq.sum(), 0.0) / sq.sum())),
                      state=partial(self._stored_coef, clusters, assign, coef, r)):
                break
            if not changed:
                break
            clusters, coef = self._refit(S, Bs, clusters, assign, coef, other_shape, ranks)
        coef = self._coefficients(S, _stack_bases(clusters, r), assign)
        self._store(clusters, assign, coef, r)

    @staticmethod
    def _omp(S: Array, Bs: Array, k: int) -> tuple[NDArray[np.int64], Array]:
        """Block OMP over the cluster bases, vectorised over slices."""
        n, J, r = Bs.shape
        I_m = S.shape[0]
        Bflat = Bs.transpose(1, 0, 2).reshape(J, n * r)
        C0 = S @ Bflat  # (I_m, n r)
        G = Bflat.T @ Bflat
        chosen = np.zeros((I_m, 0), dtype=np.int64)
        dense = np.zeros((I_m, n * r))
        rows = np.arange(I_m)[:, None]
        sol = np.zeros((I_m, 0))
        for _ in range(k):
            C = (C0 - dense @ G).reshape(I_m, n, r)
            score = np.einsum("icr,icr->ic", C, C)
            score[rows, chosen] = -np.inf
            pick = score.argmax(axis=1)
            chosen = np.hstack([chosen, pick[:, None]])
            idx = (chosen[:, :, None] * r + np.arange(r)).reshape(I_m, -1)
            Gs = G[idx[:, :, None], idx[:, None, :]]
            q = idx.shape[1]
            eps = 1e-12 * np.eye(q)
            sol = np.linalg.solve(Gs + eps, C0[rows, idx][:, :, None])[:, :, 0]
            dense[:] = 0.0
            dense[rows, idx] = sol
        return chosen, sol.reshape(I_m, k, r)

    @staticmethod
    def _coefficients(S: Array, Bs: Array, assign: NDArray[np.int64]) -> Array:
        """Least-squares coefficients of every slice in its assigned clusters."""
        n, J, r = Bs.shape
        I_m, k = assign.shape
        Bflat = Bs.transpose(1, 0, 2).reshape(J, n * r)
        G = Bflat.T @ Bflat
        C0 = S @ Bflat
        rows = np.arange(I_m)[:, None]
        idx = (assign[:, :, None] * r + np.arange(r)).reshape(I_m, -1)
        Gs = G[idx[:, :, None], idx[:, None, :]]
        sol = np.linalg.solve(Gs + 1e-12 * np.eye(idx.shape[1]), C0[rows, idx][:, :, None])[:, :, 0]
        return sol.reshape(I_m, k, r)

    def _refit(
        self, S: Array, Bs: Array, clusters: list[_Cluster], assign: NDArray[np.int64], coef: Array,
        other_shape: tuple[int, ...], ranks: list[int],
    ) -> tuple[list[_Cluster], Array]:
        """Refit each cluster to the residual of the others on its slices (in turn)."""
        Bs = Bs.copy()
        coef = coef.copy()
        for c in range(len(clusters)):
            rows, slots = np.nonzero(assign == c)
            if rows.size == 0:
                continue
            R = S[rows].copy()
            for s in range(assign.shape[1]):
                keep = slots != s
                d = assign[rows, s]
                # subtract the other clusters' contributions (slot s is another cluster where keep)
                contrib = np.einsum("ijr,ir->ij", Bs[d[keep]], coef[rows[keep], s], optimize=True)
                R[keep] -= contrib
            cl = _fit_cluster(R, other_shape, ranks, self.tucker_iter)
            clusters[c] = cl
            B = cl.basis()
            Bs[c] = 0.0
            Bs[c, :, : B.shape[1]] = B
            coef[rows, slots] = 0.0
            coef[rows, slots, : B.shape[1]] = R @ B
        return clusters, coef
