"""Tucker decomposition: ST-HOSVD initialisation and HOOI refinement.

``X ≈ G ×_1 U_1 ×_2 U_2 … ×_N U_N`` with core ``G`` of shape ``ranks`` and
column-orthonormal factors ``U_n`` (``I_n × r_n``). ST-HOSVD takes ``U_n`` as the
``r_n`` leading left singular vectors of the unfolding of the tensor already truncated
in the modes before it (cheapest mode next); HOOI then alternates, for each mode,
``U_n ← leading left singular vectors of (X ×_{m≠n} U_mᵀ)_(n)``. With orthonormal
factors ``G = X ×_n U_nᵀ`` and the residual is ``‖X‖² − ‖G‖²``, so no reconstruction
is needed to track the error. Modes kept at full rank are not iterated nor multiplied
(their factor is the identity); with a single truncated mode ST-HOSVD is already the
optimum and HOOI is skipped.

How it is fast (issue 16): one copy of the tensor with the modes ordered by size (largest
last), so every mode product is a GEMM or a batch of GEMMs on the tensor in place;
leading vectors from the smaller Gram matrix of the unfolding, by ARPACK where a few are
wanted of a large one (LAPACK's ``evr`` on a 4096² Gram took longer than all the rest);
float32 arithmetic when every entry is a float32 (measured data) and the tensor is large;
a HOOI sweep multiplies the full tensor twice, the other products act on shrunk tensors.

Random access: one entry is ``Σ G[a…] Π_n U_n[i_n, a_n]``. The model decodes the core in
every mode but the largest once (:func:`access_cache`), after which an entry costs
``r_largest`` multiply-adds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .base import Callback, TensorModel, notify
from .budget import DEFAULT_RATIO, Estimate, budget_floats, gib, grow_ranks
from .ops import unfold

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
    """Truncated higher-order SVD: factors from each unfolding of ``X``, then the core.

    A mode kept at full rank gets the identity (any orthonormal basis is optimal) and is
    never multiplied. Float64 throughout (EM-Tucker's start; :func:`hooi` starts from
    :func:`st_hosvd`).
    """
    X = np.asarray(X, dtype=np.float64)
    perm, Xp = _layout(X, np.float64)
    rp = [ranks[n] for n in perm]
    fp: list[NDArray[Any] | None] = [
        None if r >= Xp.shape[n] else _leading(Xp, n, r) for n, r in enumerate(rp)]
    core = _contract(Xp, fp)
    return _unpermute(core, fp, perm, X.shape)


def st_hosvd(X: Array, ranks: Sequence[int]) -> tuple[Array, list[Array]]:
    """Sequentially truncated HOSVD: each factor from the unfolding of the tensor already
    truncated in the modes before it (the cheapest mode next, :func:`_truncation_cost`),
    so every later Gram matrix is smaller. Same guarantees as :func:`hosvd` (error within √N of
    the best), usually lower error, much less work. Float64 results."""
    X = np.asarray(X, dtype=np.float64)
    perm, Xp = _layout(X, _work_dtype(X))
    core, fp = _st_hosvd(Xp, [ranks[n] for n in perm])
    return _unpermute(core, fp, perm, X.shape)


def hooi(
    X: Array,
    ranks: Sequence[int],
    n_iter: int = 25,
    tol: float = 1e-8,
    init: list[Array] | None = None,
    callback: Callback | None = None,
) -> tuple[Array, list[Array], list[float]]:
    """Higher-order orthogonal iteration from ST-HOSVD (or the given factors).

    Stops when the relative error improves by less than ``tol`` or the callback
    returns True. Returns ``(core, factors, errors)`` in float64.

    How (see the module's notes): the tensor is copied once, modes ordered by size
    (largest last, so every mode product is a plain or batched GEMM on the tensor in
    place, no unfolding copies), in float32 when every entry is a float32 (measured
    data: the float32 rounding of the products, ~1e-6 relative, is far below any
    compression error; float64 otherwise and for small tensors). A sweep contracts
    the full tensor twice whatever the number of truncated modes: the mode with the
    largest reduction is updated first, and the others share its product.
    """
    X = np.asarray(X, dtype=np.float64)
    norm2 = float(np.dot(X.reshape(-1), X.reshape(-1)))
    perm, Xp = _layout(X, _work_dtype(X))
    rp = [ranks[n] for n in perm]
    N = X.ndim
    active = [n for n in range(N) if rp[n] < Xp.shape[n]]  # full-rank modes stay put
    fp: list[NDArray[Any] | None]
    if init is None:
        core, fp = _st_hosvd(Xp, rp)
    else:
        fp = [None if n not in active else np.asarray(init[perm[n]], dtype=Xp.dtype)
              for n in range(N)]
        core = _contract(Xp, fp)
    errors = [_rel_error(norm2, core)]
    if not active or (len(active) == 1 and init is None):  # ST-HOSVD is then already optimal
        notify(callback, 0, error=errors[-1], state=_state(core, fp, perm, X.shape))
        return (*_unpermute(core, fp, perm, X.shape), errors)
    for it in range(n_iter):
        core = _sweep(Xp, active, fp, rp)
        errors.append(_rel_error(norm2, core))
        if notify(callback, it, error=errors[-1], state=_state(core, fp, perm, X.shape)):
            break
        if errors[-2] - errors[-1] < tol:
            break
    return (*_unpermute(core, fp, perm, X.shape), errors)


#: tensors with fewer entries compute in float64 whatever their values (no time to win)
FLOAT32_MIN_ENTRIES = 1 << 18


def _work_dtype(X: NDArray[Any]) -> type[np.floating[Any]]:
    """float32 where every entry of a large tensor is a float32 value, else float64."""
    if X.size < FLOAT32_MIN_ENTRIES:
        return np.float64
    if X.dtype == np.float32:
        return np.float32
    flat = X.reshape(-1)
    step = 1 << 20
    for s in range(0, flat.size, step):
        c = flat[s:s + step]
        if not np.array_equal(c.astype(np.float32), c):
            return np.float64
    return np.float32


def _layout(X: NDArray[Any], dt: type[np.floating[Any]]) -> tuple[list[int], NDArray[Any]]:
    """One C-contiguous copy of ``X`` in ``dt`` with the modes sorted by size (largest
    last, ties in order): ``perm[k]`` is the original mode at position ``k``."""
    perm = sorted(range(X.ndim), key=lambda n: (X.shape[n], n))
    Xp = np.empty([X.shape[n] for n in perm], dtype=dt)
    Xp[...] = X.transpose(perm)
    return perm, Xp


def _unpermute(core: NDArray[Any], fp: Sequence[NDArray[Any] | None], perm: Sequence[int],
               shape: Sequence[int]) -> tuple[Array, list[Array]]:
    inv = [perm.index(n) for n in range(len(perm))]
    G = np.ascontiguousarray(core.transpose(inv), dtype=np.float64)
    factors = [np.eye(shape[n]) if fp[inv[n]] is None else
               np.asarray(fp[inv[n]], dtype=np.float64) for n in range(len(perm))]
    return G, factors


def _state(core: NDArray[Any], fp: Sequence[NDArray[Any] | None], perm: Sequence[int],
           shape: Sequence[int]) -> Callable[[], dict[str, Any]]:
    """This iterate as the model's state (``core``, ``factors`` in the tensor's own mode
    order), computed only when asked for (the callback's ``snapshot``)."""
    fp = list(fp)  # the next sweep replaces factors: keep this iterate's

    def state() -> dict[str, Any]:
        G, factors = _unpermute(core, fp, perm, shape)
        return {"core": G, "factors": factors}
    return state


def _split(shape: Sequence[int], n: int) -> tuple[int, int, int]:
    return math.prod(shape[:n]), shape[n], math.prod(shape[n + 1:])


def _mode_t(Y: NDArray[Any], U: NDArray[Any], n: int) -> NDArray[Any]:
    """``Y ×_n Uᵀ`` (``U``: I_n × J) on the tensor in place: one GEMM (first or last
    mode) or a batch of them over the leading modes; the result keeps the mode order."""
    A, In, B = _split(Y.shape, n)
    shape = (*Y.shape[:n], U.shape[1], *Y.shape[n + 1:])
    if B == 1:
        out = Y.reshape(A, In) @ U
    elif A == 1:
        out = U.T @ Y.reshape(In, B)
    else:
        out = np.matmul(np.ascontiguousarray(U.T), Y.reshape(A, In, B))
    return out.reshape(shape)


def _contract(Y: NDArray[Any], mats: Sequence[NDArray[Any] | None]) -> NDArray[Any]:
    """``Y ×_n U_nᵀ`` for every mode with a matrix, largest reduction first."""
    order = sorted((n for n, U in enumerate(mats) if U is not None),
                   key=lambda n: mats[n].shape[1] / mats[n].shape[0])  # type: ignore[union-attr]
    for n in order:
        U = mats[n]
        assert U is not None
        Y = _mode_t(Y, U, n)
    return Y


def _leading(Y: NDArray[Any], n: int, r: int) -> NDArray[Any]:
    """The ``r`` leading left singular vectors of the mode-``n`` unfolding of ``Y``, from
    the smaller Gram matrix, in ``Y``'s dtype (signs fixed: largest entry positive).

    The ``I_n × I_n`` Gram is formed without an unfolding copy where the modes after
    ``n`` are many (a sum of per-slice SYRKs); the other side (``K × K``, then
    ``U = orth(Y_(n) V)``) needs the unfolding."""
    A, In, B = _split(Y.shape, n)
    K = A * B
    if K >= In:
        if A == 1:
            Y2 = Y.reshape(In, B)
            G = Y2 @ Y2.T
        elif B == 1:
            Y2 = Y.reshape(A, In)
            G = Y2.T @ Y2
        elif B >= 256:
            Y3 = Y.reshape(A, In, B)
            G = Y3[0] @ Y3[0].T
            for a in range(1, A):
                G += Y3[a] @ Y3[a].T
        else:
            M = unfold(Y, n)
            G = M @ M.T
        return _fix_signs(_top_eigvecs(G, r))
    M = unfold(Y, n) if A > 1 else Y.reshape(In, B)
    V = _top_eigvecs(M.T @ M, r)
    U, _ = np.linalg.qr(M @ V)
    return _fix_signs(U)


def _top_eigvecs(G: NDArray[Any], r: int) -> NDArray[Any]:
    """Eigenvectors of the ``r`` largest eigenvalues of the symmetric ``G``, largest first:
    Lanczos (ARPACK, fixed start vector) for a few of a large matrix, LAPACK otherwise."""
    k = G.shape[0]
    r = min(r, k)
    if k >= 1024 and r <= k // 16:
        import scipy.sparse.linalg as sla

        v0 = np.asarray(np.random.default_rng(0).standard_normal(k), dtype=G.dtype)
        try:
            w, V = sla.eigsh(G, r, which="LA", v0=v0)
            return np.ascontiguousarray(V[:, np.argsort(w)[::-1]])
        except sla.ArpackNoConvergence:
            pass
    return _eigvecs_lapack(G, r)


def _eigvecs_lapack(G: NDArray[Any], r: int) -> NDArray[Any]:
    import scipy.linalg

    k = G.shape[0]
    if r >= k // 2:
        return np.ascontiguousarray(np.linalg.eigh(G)[1][:, ::-1][:, :r])
    _, V = scipy.linalg.eigh(G, subset_by_index=[k - r, k - 1], driver="evr")
    return np.ascontiguousarray(V[:, ::-1])


def _fix_signs(U: NDArray[Any]) -> NDArray[Any]:
    idx = np.abs(U).argmax(axis=0)
    signs = np.sign(U[idx, np.arange(U.shape[1])])
    signs[signs == 0] = 1
    return np.ascontiguousarray(U * signs.astype(U.dtype))


def _st_hosvd(Xp: NDArray[Any], ranks: Sequence[int]
              ) -> tuple[NDArray[Any], list[NDArray[Any] | None]]:
    fp: list[NDArray[Any] | None] = [None] * Xp.ndim
    Y = Xp
    todo = [n for n in range(Xp.ndim) if ranks[n] < Xp.shape[n]]
    while todo:  # cheapest mode first: its Gram and product on the tensor as it is now
        n = min(todo, key=lambda n: _truncation_cost(Y.shape, n, ranks[n]))
        todo.remove(n)
        fp[n] = U = _leading(Y, n, ranks[n])
        Y = _mode_t(Y, U, n)
    return Y, fp


def _truncation_cost(shape: Sequence[int], n: int, r: int) -> float:
    """Multiply-adds of :func:`_leading` and the product on a tensor of ``shape``: the
    smaller Gram ``E · min(I_n, E / I_n)`` plus ``E · r``. A large mode whose Gram would
    be ``I_n²`` waits until the others have shrunk its unfolding (the 4096-texel mode of a
    64 × 64 × 4096 × 3 BTF: 10⁴ times less work after the angular modes)."""
    E = math.prod(shape)
    return E * (min(shape[n], E / shape[n]) + r)


def _sweep(T: NDArray[Any], modes: Sequence[int], fp: list[NDArray[Any] | None],
           ranks: Sequence[int]) -> NDArray[Any]:
    """One HOOI sweep over ``modes`` (Gauss-Seidel: each update sees the newest factors).
    ``T`` is the tensor with every other truncated mode already contracted. The mode of
    largest reduction goes first (its product with the others' factors), then the others
    recurse on ``T ×_m U_mᵀ``. Returns the core."""
    shape = T.shape
    m = min(modes, key=lambda n: ranks[n] / shape[n])
    rest = [n for n in modes if n != m]
    Y = _contract(T, [fp[n] if n in rest else None for n in range(T.ndim)])
    fp[m] = U = _leading(Y, m, ranks[m])
    if not rest:
        return _mode_t(Y, U, m)
    return _sweep(_mode_t(T, U, m), rest, fp, ranks)


def _rel_error(norm2: float, core: NDArray[Any]) -> float:
    c = core.reshape(-1).astype(np.float64)
    return float(np.sqrt(max(norm2 - float(np.dot(c, c)), 0.0) / norm2)) if norm2 > 0 else 0.0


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


#: the most floats :func:`access_cache` keeps (64 MB in float32)
ACCESS_CACHE_FLOATS = 1 << 24


def access_cache(core: NDArray[Any], factors: Sequence[NDArray[Any]], dtype: type[np.floating[Any]]
                 ) -> tuple[int, NDArray[Any]] | None:
    """Random-access cache: the core decoded in every mode but the largest (``big``),
    ``H = G ×_{m≠big} U_m`` as rows ``(Π_{m≠big} I_m) × r_big``, so one entry is the dot
    product of a row of ``H`` with row ``i_big`` of ``U_big``: ``r_big`` multiply-adds
    instead of ``Π r_n``. None where ``H`` would exceed :data:`ACCESS_CACHE_FLOATS`."""
    big = max(range(core.ndim), key=lambda n: factors[n].shape[0])
    floats = math.prod(U.shape[0] for n, U in enumerate(factors) if n != big) * core.shape[big]
    if floats > ACCESS_CACHE_FLOATS:
        return None
    H = np.asarray(core, dtype=dtype)
    for n in sorted((n for n in range(core.ndim) if n != big),
                    key=lambda m: factors[m].shape[0] / max(factors[m].shape[1], 1)):
        H = np.moveaxis(np.tensordot(np.asarray(factors[n], dtype=dtype), H, axes=(1, n)), 0, n)
    return big, np.ascontiguousarray(np.moveaxis(H, big, -1)).reshape(-1, core.shape[big])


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
        self._loaded()

    def _loaded(self) -> None:
        self._access: tuple[int, NDArray[Any]] | None = None  # built by the first _gather

    def _decompress(self) -> NDArray[Any]:
        dt = self.compute_dtype
        return tucker_to_tensor(self.core_.astype(dt), [U.astype(dt) for U in self.factors_])

    def _gather(self, idx: tuple[NDArray[np.intp], ...]) -> NDArray[Any]:
        if getattr(self, "_access", None) is None:  # (-1, empty): no cache, too large
            self._access = (access_cache(self.core_, self.factors_, self.compute_dtype)
                            or (-1, np.empty((0, 0), dtype=self.compute_dtype)))
        assert self._access is not None
        big, H = self._access
        if big < 0:
            return tucker_gather(self.core_, self.factors_, idx)
        U = np.asarray(self.factors_[big], dtype=H.dtype)
        others = [n for n in range(len(idx)) if n != big]
        lin = np.ravel_multi_index(tuple(idx[n] for n in others),
                                   tuple(self.factors_[n].shape[0] for n in others))
        return np.einsum("ij,ij->i", H[lin], U[idx[big]])
