"""PCA of one unfolding, mean subtracted (the classic BTF layout).

The tensor is permuted to ``(row modes, column modes)`` and reshaped in C order
to a matrix ``A`` (rows: e.g. texels, so each row is one texel's ABRDF). With
``μ`` the mean row, ``A ≈ 1 μᵀ + U Vᵀ`` where ``U = A_c V`` holds scaled scores
and ``V`` the ``rank`` leading right singular vectors of ``A_c = A − 1μᵀ``
(computed from the smaller of the two Gram matrices). Stored: ``U`` (rows × rank),
``V`` (columns × rank) and ``μ``.

Bounded memory: the fit never forms ``A`` (nor a float64 copy of the tensor, nor the
approximation). It reads the unfolding in blocks of :data:`BLOCK_ENTRIES` entries along
its longer side, each cast to float64 on its own, and accumulates the mean, the Gram
matrix of the shorter side (float64), the scores and the training error block by block;
its peak beyond the input is the Gram matrix, the factors and a few blocks
(:meth:`PCA.estimate`). A float32 input is read as it is. With missing entries (inside
:class:`~fitting.tensor.completion.EM`) :meth:`PCA.em_fit` runs EM's own iteration the
same way: a block of the filled tensor is made from the input, the mask and the current
factors when it is needed, never stored.

Random access: one entry is ``μ[j] + U[i]·V[j]``, ``rank`` multiply-adds.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from .base import Callback, TensorModel, notify
from .budget import DEFAULT_RATIO, Estimate, budget_floats, clip, entries, gib

if TYPE_CHECKING:
    from .completion import EM

Array = NDArray[np.float64]

#: Entries of the unfolding read (and cast to float64) at a time.
BLOCK_ENTRIES = 1 << 20
#: Bytes the blocked passes hold per entry of a block at their peak: the block read
#: (float32 and mask), its float64 copy, the filled and centred block, the reconstruction
#: it is compared with and its residual (float64), rounded up.
BLOCK_BYTES = 64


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


class _Unfolding:
    """The unfolding of a tensor (or of an array broadcast to its shape) read in blocks
    along its longer side: ``B = A`` (blocks of rows) where ``A`` has at least as many rows
    as columns, else ``B = Aᵀ`` (blocks of columns of ``A``)."""

    def __init__(self, shape: tuple[int, ...], rows: list[int], cols: list[int]) -> None:
        self.shape = shape
        self.R = int(np.prod([shape[m] for m in rows]))
        self.C = int(np.prod([shape[m] for m in cols]))
        self.tall = self.R >= self.C
        self.perm = rows + cols if self.tall else cols + rows
        self.nlead = len(rows) if self.tall else len(cols)
        self.n_long, self.n_short = (self.R, self.C) if self.tall else (self.C, self.R)
        self.step = max(1, BLOCK_ENTRIES // self.n_short)

    def spans(self) -> Iterator[tuple[int, int]]:
        for a in range(0, self.n_long, self.step):
            yield a, min(self.n_long, a + self.step)

    def block(self, T: NDArray[Any], a: int, b: int) -> NDArray[Any]:
        """Rows ``a:b`` of ``B`` for the tensor ``T`` (a copy of the block only)."""
        Tp = T.transpose(self.perm)
        if self.nlead == 1:
            blk = Tp[a:b]
        else:
            blk = Tp[np.unravel_index(np.arange(a, b), Tp.shape[:self.nlead])]
        return np.ascontiguousarray(blk).reshape(b - a, self.n_short)


class _Factors:
    """A PCA's state in the orientation of the blocks: ``B ≈ m + L Qᵀ`` where ``m`` is the
    mean (a row of ``B`` when tall, a column when wide), ``L`` (long side × rank) and
    ``Q`` (short side × rank)."""

    def __init__(self, u: _Unfolding, scores: Array, components: Array, mean: Array) -> None:
        self.u = u
        self.scores, self.components, self.mean = scores, components, mean
        self.L, self.Q = (scores, components) if u.tall else (components, scores)

    def recon(self, a: int, b: int, dt: type[np.floating[Any]]) -> NDArray[Any]:
        """Rows ``a:b`` of the reconstruction of ``B``, computed in ``dt`` as
        ``_decompress`` computes it."""
        L = self.L[a:b].astype(dt, copy=False)
        Q = self.Q.astype(dt, copy=False)
        m = self.mean.astype(dt, copy=False)
        return L @ Q.T + (m if self.u.tall else m[a:b, None])


def factor_blocks(u: _Unfolding, block: Callable[[int, int], Array], rank: int,
                  center: bool, with_error: bool = False
                  ) -> tuple[Array, Array, Array, float, float]:
    """The PCA of the unfolding whose float64 blocks ``block(a, b)`` gives: its scores
    ``U``, components ``V``, mean ``μ`` and (``with_error``) the training error's
    ``‖A − 1μᵀ − U Vᵀ‖²`` and ``‖A‖²`` — as :func:`low_rank_factor` of ``A − 1μᵀ``, from
    the Gram matrix of the shorter side accumulated block by block."""
    rank = min(rank, u.R, u.C)
    S = u.n_short
    mean = np.zeros(u.C)
    if u.tall and center:  # the mean of each column of A: a pass of its own
        total = np.zeros(S)
        for a, b in u.spans():
            total += block(a, b).sum(axis=0)
        mean = total / u.R

    def centred(a: int, b: int) -> Array:
        blk = block(a, b)
        if u.tall:
            if center:
                blk -= mean
        elif center:
            m = blk.mean(axis=1)
            mean[a:b] = m
            blk -= m[:, None]
        return blk

    G = np.zeros((S, S))
    for a, b in u.spans():
        blk = centred(a, b)
        G += blk.T @ blk
    _w, Qf = np.linalg.eigh(G)
    del G
    Q = np.ascontiguousarray(Qf[:, ::-1][:, :rank])
    del Qf
    L = np.empty((u.n_long, rank))
    err2 = norm2 = 0.0
    for a, b in u.spans():
        blk = centred(a, b)
        L[a:b] = blk @ Q
        if with_error:
            raw = blk + (mean if u.tall else mean[a:b, None])
            norm2 += float(np.einsum("ij,ij->", raw, raw))
            del raw
            blk -= L[a:b] @ Q.T
            err2 += float(np.einsum("ij,ij->", blk, blk))
    if u.tall:
        return L, Q, mean, err2, norm2
    s = np.linalg.norm(L, axis=0)
    s[s == 0] = 1.0
    return Q * s, L / s, mean, err2, norm2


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
    #: reads a float32 tensor and a broadcast mask as they are (blocks: module docstring)
    lean_input = True
    #: One EM iteration where a fit job wraps it in EM (a capture's tensor has gaps): the
    #: job's held-out entries are whole images, i.e. whole columns ``(view, light, ·)`` of
    #: the texel-row unfolding, which EM's refills cannot inform (a column missing for every
    #: texel is refilled from the model itself), so later iterations leave the held-out error
    #: where it is (medium dome: 0.796724, 0.796737, 0.796751, 0.796763 at iterations 0–3,
    #: best at 0) at the cost of a Gram pass over the whole tensor each (≈ 100 s there);
    #: early stopping used to run three of them to publish iteration 0. EM's ``max_iter``
    #: (default 50) still applies to an ``em`` fit named with ``inner: "pca"``.
    em_defaults: ClassVar[dict[str, Any]] = {"max_iter": 1}
    #: a slab of texel rows is one matrix product (float32 output, 4 B an entry): a few
    #: hundred rows at a time, or the product's per-call cost dominates (medium dome, 37
    #: rows a slab: 2 ms each, no faster than gathering every entry)
    slab_entries: ClassVar[int] = 1 << 20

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

    def _input_bytes(self, shape: tuple[int, ...]) -> int:
        """Nothing: a float32 or float64 tensor and a boolean mask are read as given (a
        tensor of another dtype is copied to float64 first, 8 B an entry, not counted)."""
        return 0

    def _work_bytes(self, shape: tuple[int, ...], r: int) -> tuple[int, int]:
        """The fit's peak beyond its input, and its shorter side: the Gram matrix, its
        eigenvectors and ``eigh``'s workspace (float64, 4 × side²), the factors in float64
        and their storage-dtype copies (``3 × 8 · rank·(R + C)`` counts both with room),
        and the blocks (:data:`BLOCK_BYTES` an entry of one block)."""
        R, C = self._sides(shape)
        S = min(R, C)
        block = min(entries(shape), max(1, BLOCK_ENTRIES // S) * S)
        return 8 * (4 * S * S + 3 * r * (R + C + 1)) + BLOCK_BYTES * block, S

    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        R, C = self._sides(shape)
        r = self.resolved_rank(shape)
        E = entries(shape)
        work, S = self._work_bytes(shape, r)
        peak = self._input_bytes(shape) + work
        return Estimate(peak, self._package(r * (R + C) + C, shape),
                        f"rank {r} of a {R} × {C} unfolding; peak: a {S}² Gram matrix, the "
                        f"factors and blocks of the {E}-entry tensor read in place "
                        f"({gib(peak)})")

    def em_estimate(self, shape: tuple[int, ...]) -> Estimate:
        """The peak of :meth:`em_fit`: :meth:`estimate`'s, two more score arrays of the
        longer side (the iterates before and after the one being refitted) and the
        per-slice means of the first fill (float64, 3 per slice: at most 3 per entry of
        the largest mode)."""
        own = self.estimate(shape)
        R, C = self._sides(shape)
        r = self.resolved_rank(shape)
        peak = own.peak_bytes + 8 * 2 * r * max(R, C) + 8 * 3 * max(shape)
        return Estimate(peak, own.package_bytes, own.basis.replace(
            f"({gib(own.peak_bytes)})", f"and two more score arrays ({gib(peak)})"))

    def _fit(self, X: NDArray[Any], mask: NDArray[np.bool_] | None, callback: Callback | None,
             ) -> None:
        rank = self.resolved_rank(X.shape)
        rows, cols = self._layout(X.shape)
        u = _Unfolding(X.shape, rows, cols)

        def block(a: int, b: int) -> Array:
            return u.block(X, a, b).astype(np.float64)

        U, V, mean, err2, norm2 = factor_blocks(u, block, rank, self.center,
                                                with_error=callback is not None)
        self.scores_, self.components_, self.mean_ = U, np.ascontiguousarray(V), mean
        if callback is not None:
            notify(callback, 0, error=float(np.sqrt(err2)) / max(float(np.sqrt(norm2)), 1e-300))

    def em_fit(self, em: EM, X: NDArray[Any], mask: NDArray[np.bool_],
               callback: Callback | None) -> int:
        """EM around this PCA (:meth:`EM._fit <fitting.tensor.completion.EM._fit>`'s
        iteration, the same steps in the same order) without a filled copy of the tensor:
        the first fill is each missing entry's slice mean, later ones the reconstruction
        (as ``_decompress`` computes it) of the previous iterate, made block by block from
        the factors. Learns this model's state; returns the iterations run."""
        from .completion import slice_mean_sums

        rank = self.resolved_rank(X.shape)
        rows, cols = self._layout(X.shape)
        u = _Unfolding(X.shape, rows, cols)
        dt = self.compute_dtype
        means = slice_mean_sums(X, mask, em.fill_modes)
        fill0 = np.broadcast_to(means, X.shape)

        def first_fill(a: int, b: int) -> Array:
            return np.where(u.block(mask, a, b), u.block(X, a, b), u.block(fill0, a, b))

        U, V, mean, _e, _n = factor_blocks(u, first_fill, rank, self.center)
        prev: _Factors | None = None  # the iterate whose reconstruction filled the last fit
        cur = _Factors(u, U, np.ascontiguousarray(V), mean)
        obs2 = n_obs = 0.0
        for a, b in u.spans():
            x, m = u.block(X, a, b).astype(np.float64), u.block(mask, a, b)
            obs2 += float(np.sum(x[m] ** 2))
            n_obs += int(m.sum())
        scale = float(np.sqrt(obs2)) / np.sqrt(n_obs)
        it = 0
        for it in range(em.max_iter):
            change2 = err2 = 0.0
            n_missing = 0
            for a, b in u.spans():  # change of the missing entries; the observed error
                x, m = u.block(X, a, b).astype(np.float64), u.block(mask, a, b)
                xh = cur.recon(a, b, dt).astype(np.float64)
                old = u.block(fill0, a, b) if prev is None else prev.recon(a, b, dt)
                miss = ~m
                change2 += float(np.sum((xh[miss] - old[miss]) ** 2))
                n_missing += int(miss.sum())
                err2 += float(np.sum((x[m] - xh[m]) ** 2))
            change = float(np.sqrt(change2 / max(n_missing, 1))) / max(scale, 1e-300)
            fill = cur

            def filled(a: int, b: int, fill: _Factors = fill) -> Array:
                return np.where(u.block(mask, a, b), u.block(X, a, b),
                                fill.recon(a, b, dt)).astype(np.float64)

            prev = None  # its scores are not needed any more
            U, V, mean, _e, _n = factor_blocks(u, filled, rank, self.center)
            prev, cur = cur, _Factors(u, U, np.ascontiguousarray(V), mean)
            err = float(np.sqrt(err2 / obs2)) if obs2 > 0 else float(np.sqrt(err2))
            self.scores_, self.components_, self.mean_ = cur.scores, cur.components, cur.mean
            if (notify(callback, it, error=err, change=change, state={"model": copy.copy(self)})
                    or change < em.tol):
                break
        self.scores_, self.components_, self.mean_ = cur.scores, cur.components, cur.mean
        return it + 1

    def _decompress(self) -> NDArray[Any]:
        dt = self.compute_dtype
        rows, cols = self._layout(self.shape_)
        A = self.scores_.astype(dt) @ self.components_.astype(dt).T + self.mean_.astype(dt)
        perm = rows + cols
        return A.reshape([self.shape_[m] for m in perm]).transpose(np.argsort(perm))

    def _decompress_slab(self, mode: int, lo: int, hi: int) -> NDArray[Any]:
        """Rows ``lo:hi`` of the unfolding when ``mode`` is its one row mode (as
        ``_decompress`` computes them: ``U[lo:hi] Vᵀ + μ``), else the generic gather."""
        rows, cols = self._layout(self.shape_)
        if rows != [mode]:
            return super()._decompress_slab(mode, lo, hi)
        dt = self.compute_dtype
        A = (self.scores_[lo:hi].astype(dt, copy=False) @ self.components_.astype(dt, copy=False).T
             + self.mean_.astype(dt, copy=False))
        A = A.reshape([hi - lo] + [self.shape_[m] for m in cols])
        return A.transpose(np.argsort(rows + cols))

    def _gather(self, idx: tuple[NDArray[np.intp], ...]) -> NDArray[Any]:
        dt = self.compute_dtype
        rows, cols = self._layout(self.shape_)
        i = np.ravel_multi_index([idx[m] for m in rows], [self.shape_[m] for m in rows])
        j = np.ravel_multi_index([idx[m] for m in cols], [self.shape_[m] for m in cols])
        U = self.scores_.astype(dt, copy=False)
        V = self.components_.astype(dt, copy=False)
        return np.einsum("nr,nr->n", U[i], V[j]) + self.mean_.astype(dt, copy=False)[j]
