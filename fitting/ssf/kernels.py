"""Per-chunk kernels of the SSF fit: pure functions of (state, chunk of samples).

These are the map side of the scale-out seam (see the package docstring). Each
one reads a chunk once, in blocks of ``block_size`` samples so that its
temporaries stay O(block · C), and returns a small result whose sum (or
concatenation) over chunks is what the driver needs.

Notation (ALGORITHMS.md §2): sample ``s`` with texel ``t_s``, weight ``w_s``,
value ``v_s`` (RGB), angles ``a_s`` and ``cos θi_s``; factor values
``F_{s,c,d} = f_{c,d}(a_{s,d})``; ``Φ_{s,c} = Π_d F_{s,c,d}``.

Angular normal equations for dimension ``d``. With ``g_{s,k,c} = √w_s cos θi_s
S[t_s,c,k] Π_{d'≠d} F_{s,c,d'}`` the model is ``Σ_c g_{s,k,c} ((1−α_s) x_{c,lo_s}
+ α_s x_{c,hi_s})`` in the unknown knot values ``x`` of dimension ``d``. The
row of sample ``s``, channel ``k`` has its 2C non-zeros at the columns
``(c, lo_s)`` and ``(c, hi_s)``, so samples that share an interval ``lo`` share
their column set: after a stable (radix) sort by ``lo``, each interval's
contribution is one dense (2C × 2C) Gram ``YᵀY`` of its rows ``Y = [(1−α) g,
α g]`` — a BLAS call — and the blocks are scattered into the (C·K)² matrix
with one ``bincount``.

Spatial normal equations: per texel ``H_t = Σ_{s∈t} w_s cos² θi_s Φ_s Φ_sᵀ``
(C × C, shared by the three channels) and ``r_t = Σ_{s∈t} w_s cos θi_s Φ_s v_sᵀ``
(C × 3), summed per texel over texel-sorted samples by a sparse 0/1 segment
matrix product.

Backends. The description above is the numpy reference implementation
(``"numpy"``). The default, ``"numba"`` when numba imports, runs the same
passes through the fused kernels of ``fused``: the knot taps of every sample
(``ChunkTaps``: uint16 interval index and weight per axis, and ``cos θi``),
computed once per fit where the fit's ``tap_cache`` holds them (22 B per
sample at D = 3, float32 directions; bounded by ``set_tap_cache_bytes``),
else block by block in each pass; then per sub-block of
``fused.SUB`` samples the factor values and rows ``q ∘ S_t[:, k]``
(``cos θi Φ`` for the spatial pass) in float64 scratch of O(SUB · C), then
per interval (per texel) the Gram block ``Σ (1−α, α)⊗(1−α, α) ⊗ (q qᵀ ∘
S_t S_tᵀ)`` (``H_t``, ``r_t``) as vectorised sums over its samples; nothing
of size n × C. A chunk is split into a fixed number of parts run on the fit's worker threads (the kernels release the
GIL), so results do not depend on the thread count; the backends agree up to
summation order (~1e-15 relative). A fit selects both with
``execution(backend, threads)`` (``SSF.fit(backend=…, threads=…)``), a
context of its own, so fits on two threads of one process do not race on a
global; the public signatures are the same.
"""

from __future__ import annotations

import os
import threading
import weakref
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from functools import partial
from typing import TypeVar

import numpy as np
import scipy.sparse
from numpy.typing import NDArray

from fitting.samples import Samples
from fitting.ssf.angles import Axis, half_difference

try:
    from fitting.ssf import fused as _fused
except ImportError:  # pragma: no cover - numba is a dependency; numpy is the fallback
    _fused = None  # type: ignore[assignment]

F64 = NDArray[np.float64]
R = TypeVar("R")
DEFAULT_BLOCK = 32768
DEFAULT_RIDGE = 1e-6

BACKENDS = ("numba", "numpy")
_default_backend = "numpy" if _fused is None else "numba"
_default_threads = max(1, os.cpu_count() or 1)
#: the (backend, threads) of the fit running in this context (None: the process default);
#: a context variable, so two fits on two threads of one worker do not race on it
_execution: ContextVar[tuple[str | None, int | None]] = ContextVar(
    "ssf_execution", default=(None, None))
_pools: dict[int, ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()


def _check_backend(name: str) -> str:
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")
    if name == "numba" and _fused is None:
        raise RuntimeError("the numba backend needs numba installed")
    return name


def available_backends() -> tuple[str, ...]:
    """The backends this process can run (``numpy`` always)."""
    return BACKENDS if _fused is not None else ("numpy",)


def get_backend() -> str:
    """The backend of the sample passes here: ``"numba"`` (fused kernels) or ``"numpy"``."""
    return _execution.get()[0] or _default_backend


def _thread_count() -> int:
    return _execution.get()[1] or _default_threads


def set_backend(name: str) -> str:
    """Select the default backend of the sample passes for this process; returns the
    previous default.

    ``"numpy"`` is the reference implementation (and the fallback without
    numba); ``"numba"`` (the default when numba imports) runs the fused
    kernels of ``fused``. Results agree up to floating-point rounding. A fit
    chooses its own with :func:`execution` (``SSF.fit(backend=…)``), which
    overrides this default in its context only.
    """
    global _default_backend
    previous, _default_backend = _default_backend, _check_backend(name)
    return previous


def set_threads(n: int) -> int:
    """Default worker threads of one numba pass (initially the CPU count); returns the
    previous default. A fit chooses its own with :func:`execution`.

    A pass splits its chunk into a fixed number of parts (``fused.PARTS``),
    so the result does not depend on this.
    """
    global _default_threads
    previous, _default_threads = _default_threads, max(1, int(n))
    return previous


@contextmanager
def execution(backend: str | None = None, threads: int | None = None) -> Iterator[None]:
    """``with execution("numpy", 2): ...`` runs the passes of this context (this thread, or
    this task) on that backend and thread count, then restores; None keeps the default."""
    token = _execution.set((None if backend is None else _check_backend(backend),
                            None if not threads else max(1, int(threads))))
    try:
        yield
    finally:
        _execution.reset(token)


@dataclass(frozen=True)
class Execution:
    """A fit's backend and threads, carried by every chunk function it maps (picklable, so
    the passes run the same way on any Dask worker): ``Execution(b, t)(fn, chunk)``."""

    backend: str | None = None
    threads: int | None = None

    def __call__(self, fn: Callable[[Samples], R], chunk: Samples) -> R:
        with execution(self.backend, self.threads):
            return fn(chunk)


def _map_parts(fn: Callable[[int], R], parts: int) -> list[R]:
    """``[fn(p) for p in range(parts)]``, on the worker threads (the kernels release the GIL)."""
    threads = _thread_count()
    if threads == 1 or parts == 1:
        return [fn(p) for p in range(parts)]
    with _pools_lock:
        pool = _pools.get(threads)
        if pool is None:
            pool = _pools[threads] = ThreadPoolExecutor(threads, thread_name_prefix="ssf")
    return list(pool.map(fn, range(parts)))


@contextmanager
def use_backend(name: str) -> Iterator[str]:
    """``with use_backend("numpy"): ...`` runs the passes of this context on that backend."""
    with execution(name):
        yield name


@dataclass(frozen=True)
class SSFState:
    """What a chunk kernel needs: axes, angular factors and spatial coefficients.

    ``factors[d]`` is (C, K_d); ``coefficients`` is (T, C, 3). Small enough to
    ship to every worker once per ALS step (O(T·C)).
    """

    axes: tuple[Axis, ...]
    factors: tuple[F64, ...]
    coefficients: F64
    _st: F64 = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        c = self.coefficients.shape[1]
        if self.coefficients.ndim != 3 or self.coefficients.shape[2] != 3:
            raise ValueError(f"coefficients must be (T, C, 3), got {self.coefficients.shape}")
        if len(self.factors) != len(self.axes):
            raise ValueError("one factor array per axis")
        for ax, f in zip(self.axes, self.factors, strict=True):
            if f.shape != (c, ax.knots):
                raise ValueError(f"factor {ax.name} must be ({c}, {ax.knots}), got {f.shape}")
        # (T, 3, C) copy: the layout the angular kernel gathers from
        object.__setattr__(
            self, "_st", np.ascontiguousarray(self.coefficients.transpose(0, 2, 1))
        )

    @property
    def anisotropic(self) -> bool:
        return len(self.axes) == 4

    @property
    def components(self) -> int:
        return int(self.coefficients.shape[1])

    @property
    def n_texels(self) -> int:
        return int(self.coefficients.shape[0])


def blocks(n: int, block_size: int) -> Iterator[slice]:
    for start in range(0, n, block_size):
        yield slice(start, min(n, start + block_size))


def _taps(
    axes: tuple[Axis, ...], wi: NDArray[np.floating], wo: NDArray[np.floating]
) -> tuple[list[tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.floating]]], F64]:
    ang = half_difference(wi, wo, len(axes) == 4)
    taps = [ax.taps(a) for ax, a in zip(axes, ang[:-1], strict=True)]
    return taps, np.asarray(ang[-1], dtype=np.float64)


def _values(
    factor: F64, tap: tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.floating]]
) -> F64:
    """Factor values at the samples, (n, C): ``(1−α) f[lo] + α f[hi]``."""
    lo, hi, alpha = tap
    ft = factor.T  # (K, C)
    a = alpha.astype(np.float64)[:, None]
    flo = ft[lo]
    return flo + a * (ft[hi] - flo)


def component_values(
    state: SSFState, wi: NDArray[np.floating], wo: NDArray[np.floating]
) -> tuple[F64, F64]:
    """``Φ`` (n, C) and ``cos θi`` (n,) for direction pairs."""
    taps, cos_i = _taps(state.axes, wi, wo)
    phi = _values(state.factors[0], taps[0])
    for f, tap in zip(state.factors[1:], taps[1:], strict=True):
        phi *= _values(f, tap)
    return phi, cos_i


def predict_values(
    state: SSFState,
    texel: NDArray[np.integer],
    wi: NDArray[np.floating],
    wo: NDArray[np.floating],
    *,
    brdf: bool = False,
    block_size: int = DEFAULT_BLOCK,
) -> F64:
    """Model value ``cos θi · ρ̃(t, a)`` (or ``ρ̃`` when ``brdf``) per sample, (n, 3)."""
    texel = np.asarray(texel)
    n = texel.shape[0]
    out = np.empty((n, 3), dtype=np.float64)
    for b in blocks(n, block_size):
        phi, cos_i = component_values(state, wi[b], wo[b])
        if not brdf:
            phi *= cos_i[:, None]
        out[b] = np.einsum("nc,nck->nk", phi, state.coefficients[texel[b]])
    return out


@dataclass(frozen=True)
class ChunkSummary:
    """First pass over a chunk: texel range, totals and Lambertian albedo sums."""

    texel_lo: int
    texel_hi: int  # one past the largest texel
    n: int
    weight_sum: float
    value_power: float  # Σ w ‖v‖²
    texels: NDArray[np.int64]  # unique texels of the chunk
    albedo_num: F64  # (u, 3) Σ w cos v
    albedo_den: F64  # (u,) Σ w cos²
    count: NDArray[np.int64]  # (u,) samples with weight > 0


def _sorted_by_texel(texel: NDArray[np.integer]) -> NDArray[np.intp] | None:
    """Permutation that sorts the texels (None when already sorted)."""
    if texel.shape[0] < 2 or bool(np.all(texel[1:] >= texel[:-1])):
        return None
    return np.argsort(texel, kind="stable")


def _segments(texel: NDArray[np.integer]) -> tuple[NDArray[np.int64], NDArray[np.intp]]:
    """Unique values and segment starts of a sorted texel array."""
    starts = np.flatnonzero(np.concatenate(([True], texel[1:] != texel[:-1])))
    return texel[starts].astype(np.int64), starts


def _segment_matrix(starts: NDArray[np.intp], n: int) -> scipy.sparse.csr_matrix:
    """(segments × n) 0/1 CSR matrix: ``seg @ x`` sums the rows of each segment.

    Ten times faster than ``np.add.reduceat`` on (n, C²) rows, whose inner
    loop is only C² long.
    """
    indptr = np.append(starts, n)
    return scipy.sparse.csr_matrix(
        (np.ones(n), np.arange(n), indptr), shape=(starts.shape[0], n)
    )


def chunk_summary(chunk: Samples) -> ChunkSummary:
    n = len(chunk)
    if n == 0:
        e = np.zeros(0)
        return ChunkSummary(0, 0, 0, 0.0, 0.0, np.zeros(0, np.int64), e.reshape(0, 3), e, e.astype(np.int64))
    order = _sorted_by_texel(chunk.texel)
    take = (lambda x: x) if order is None else (lambda x: x[order])
    texel = take(chunk.texel)
    w = take(chunk.weight).astype(np.float64)
    v = take(chunk.value).astype(np.float64)
    cos_i = np.maximum(take(chunk.wi[:, 2]).astype(np.float64), 0.0)
    uniq, starts = _segments(texel)
    wc = w * cos_i
    num = np.add.reduceat(wc[:, None] * v, starts, axis=0)
    den = np.add.reduceat(wc * cos_i, starts)
    cnt = np.add.reduceat((w > 0).astype(np.int64), starts)
    return ChunkSummary(
        texel_lo=int(texel[0]),
        texel_hi=int(texel[-1]) + 1,
        n=n,
        weight_sum=float(w.sum()),
        value_power=float((w[:, None] * v * v).sum()),
        texels=uniq,
        albedo_num=num,
        albedo_den=den,
        count=cnt,
    )


def angular_normal_equations(
    state: SSFState, chunk: Samples, d: int, *, block_size: int = DEFAULT_BLOCK
) -> tuple[F64, F64]:
    """Normal equations ``(A, b)`` of the C·K_d knot values of dimension ``d``.

    ``A`` is (C·K_d, C·K_d), ``b`` is (C·K_d,), index ``c·K_d + j``. The data
    term of the chunk is ``Σ w‖v‖² − 2 xᵀb + xᵀAx``; sums over chunks add.
    """
    if get_backend() == "numba":
        return _angular_numba(state, chunk, d, block_size)
    return _angular_numpy(state, chunk, d, block_size)


class _FusedChunk:
    """A chunk's columns as the fused kernels take them, and per-block angle terms.

    Columns are C order; ``wi``/``wo`` in their common float dtype (what numpy
    computes the angles in), other columns float32 or float64. A copy is made
    only for unusual layouts or dtypes (e.g. Fortran-order columns).
    """

    def __init__(self, chunk: Samples, axes: tuple[Axis, ...], block_size: int) -> None:
        assert _fused is not None
        dtype = np.result_type(chunk.wi.dtype, chunk.wo.dtype)
        if dtype not in (np.float32, np.float64):
            dtype = np.dtype(np.float64)
        self.texel = np.ascontiguousarray(chunk.texel, dtype=np.int64)
        self.wi = np.ascontiguousarray(chunk.wi, dtype=dtype)
        self.wo = np.ascontiguousarray(chunk.wo, dtype=dtype)
        self.value = self._column(chunk.value)
        self.weight = self._column(chunk.weight)
        self.n = int(self.texel.shape[0])
        self.anisotropic = len(axes) == 4
        self.block_size = max(1, int(block_size))
        self.cst = _fused.scalars(dtype)
        self.kinds, self.consts, self.knots = _fused.axis_arrays(axes, dtype)
        self.dtype = dtype

    @staticmethod
    def _column(x: NDArray[np.generic]) -> NDArray[np.floating]:
        if x.dtype not in (np.float32, np.float64):
            x = x.astype(np.float64)
        return np.ascontiguousarray(x)

    def buffer(self) -> NDArray[np.floating]:
        """Scratch for ``angles`` (one per worker)."""
        assert _fused is not None
        return np.empty(_fused.TERMS * min(self.n, self.block_size), dtype=self.dtype)

    def scratch(self, c: int, n_intervals: int, dtype: type) -> _fused.Scratch:
        """Scratch of the accumulate kernels (one per worker): O(``fused.SUB`` · C)."""
        assert _fused is not None
        return _fused.scratch(c, n_intervals, dtype)

    def angles(
        self, buf: NDArray[np.floating], order: NDArray[np.int64], start: int, stop: int
    ) -> NDArray[np.floating]:
        """(TERMS, stop − start): θh, θd, atan2 of φd (unfolded), dy, atan2 of φh, cx, cos θi."""
        assert _fused is not None
        out = buf[: _fused.TERMS * (stop - start)].reshape(_fused.TERMS, stop - start)
        _fused.direction_terms(self.wi, self.wo, order, start, stop, self.cst, out)
        # numpy's SIMD arccos/arctan2: fast, and the very ones half_difference calls
        np.arccos(out[0], out=out[0])
        np.arccos(out[1], out=out[1])
        np.arctan2(out[3], out[2], out=out[2])
        if self.anisotropic:
            np.arctan2(out[4], out[5], out=out[4])
        return out

    def empty_taps(self, n: int) -> ChunkTaps:
        nd = int(self.kinds.shape[0])
        return ChunkTaps(np.empty((nd, n), dtype=np.uint16), np.empty((nd, n), dtype=self.dtype),
                         np.empty(n, dtype=self.dtype))

    def block_taps(self, buf: NDArray[np.floating], taps: ChunkTaps, order: NDArray[np.int64],
                   start: int, stop: int, o0: int = 0) -> ChunkTaps:
        """Taps of the samples at positions ``start .. stop − 1`` (through ``order``) into
        ``taps`` at ``o0 ..``."""
        assert _fused is not None
        ang = self.angles(buf, order, start, stop)
        _fused.sample_taps(ang, stop - start, self.cst, self.kinds, self.consts, self.knots,
                           taps.lo, taps.alpha, taps.cos_i, o0)
        return taps

    def all_taps(self) -> ChunkTaps:
        """Taps of every sample of the chunk, in sample order (``ChunkTaps``): one pass
        over ``wi``/``wo``, in parts on the worker threads."""
        taps = self.empty_taps(self.n)
        parts = max(1, min(_fused.PARTS if _fused is not None else 1, -(-self.n // self.block_size)))

        def part(p: int) -> None:
            buf = self.buffer()
            lo, hi = p * self.n // parts, (p + 1) * self.n // parts
            for start in range(lo, hi, self.block_size):
                stop = min(hi, start + self.block_size)
                self.block_taps(buf, taps, _NO_ORDER, start, stop, start)

        if self.n:
            _map_parts(part, parts)
        return taps


_NO_ORDER = np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class ChunkTaps:
    """The knot taps of samples, structure of arrays (``fused.sample_taps``).

    ``lo`` (D, n) uint16 interval index per axis (``hi`` = ``lo + 1``, or 0 past the
    last knot of a periodic axis), ``alpha`` (D, n) interpolation weight and ``cos_i``
    (n,) ``max(cos θi, 0)``, both in the dtype the angles are computed in (float32 for
    float32 directions): exactly the taps of ``Axis.taps``. 2 + 4 B per axis and 4 B
    (float32 directions): 22 B per sample for D = 3, 28 B for D = 4 (float64
    directions: 34 / 44 B).
    """

    lo: NDArray[np.uint16]
    alpha: NDArray[np.floating]
    cos_i: NDArray[np.floating]

    @property
    def nbytes(self) -> int:
        return int(self.lo.nbytes + self.alpha.nbytes + self.cos_i.nbytes)


def tap_bytes(n: int, nd: int, itemsize: int = 4) -> int:
    """Bytes of the ``ChunkTaps`` of ``n`` samples on ``nd`` axes (``itemsize``: the angles')."""
    return n * (nd * (2 + itemsize) + itemsize)


#: default byte budget of one fit's tap cache (``tap_cache``): 1 GiB, i.e. the taps of
#: ≈ 48 M samples at D = 3 (float32 directions); chunks beyond it compute taps per pass
DEFAULT_TAP_CACHE_BYTES = 1 << 30


class TapCache:
    """The taps of a fit's chunks, computed once per fit instead of once per pass.

    Keyed by the chunk object (``Samples``; its identity, held by a weak reference,
    so an entry goes when its chunk does) and the axes. Bounded: a chunk whose taps
    would take the cache past ``limit`` bytes is not cached (its passes compute the
    taps block by block, as without a cache). Results are the same either way
    (bit for bit: same taps, same summation order).
    """

    def __init__(self, limit: int) -> None:
        self.limit = int(limit)
        self.used = 0
        self.hits = 0
        self._entries: dict[int, tuple[weakref.ref[Samples], tuple[Axis, ...], ChunkTaps]] = {}
        # re-entrant: a weak-reference callback (``_drop``) may run inside a locked
        # section of this thread when the garbage collector frees a chunk there
        self._lock = threading.RLock()

    def get(self, chunk: Samples, fc: _FusedChunk, axes: tuple[Axis, ...]) -> ChunkTaps | None:
        key = id(chunk)
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None and entry[0]() is chunk and entry[1] == axes:
                self.hits += 1
                return entry[2]
            need = tap_bytes(fc.n, len(axes), fc.dtype.itemsize)
            if self.used + need > self.limit:
                return None
            self.used += need  # reserved before building (another thread may ask)
        try:
            taps = fc.all_taps()
        except BaseException:
            with self._lock:
                self.used -= need
            raise
        with self._lock:
            old = self._entries.pop(key, None)
            if old is not None:
                self.used -= old[2].nbytes
            ref = weakref.ref(chunk, partial(self._drop, key))
            self._entries[key] = (ref, axes, taps)
        return taps

    def _drop(self, key: int, ref: weakref.ref[Samples]) -> None:
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None and entry[0] is ref:
                del self._entries[key]
                self.used -= entry[2].nbytes

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
            self.used = 0


_tap_cache: ContextVar[TapCache | None] = ContextVar("ssf_tap_cache", default=None)
_default_tap_cache_bytes = DEFAULT_TAP_CACHE_BYTES


def set_tap_cache_bytes(n: int) -> int:
    """Default byte budget of a fit's tap cache (0: no cache); returns the previous one."""
    global _default_tap_cache_bytes
    previous, _default_tap_cache_bytes = _default_tap_cache_bytes, max(0, int(n))
    return previous


@contextmanager
def tap_cache(limit: int | None = None) -> Iterator[TapCache]:
    """``with tap_cache(): ...``: the numba passes of this context (this thread or task)
    take the taps of a chunk they saw before from the cache (see ``TapCache``); on exit
    the cache is dropped. ``fit_ssf`` opens one per fit. Chunks mapped elsewhere (e.g. a
    Dask worker loading each chunk per task) are not cached: they compute the taps per
    pass, as without a cache."""
    cache = TapCache(_default_tap_cache_bytes if limit is None else limit)
    token = _tap_cache.set(cache)
    try:
        yield cache
    finally:
        _tap_cache.reset(token)
        cache.clear()


def _cached_taps(chunk: Samples, fc: _FusedChunk, axes: tuple[Axis, ...]) -> ChunkTaps | None:
    cache = _tap_cache.get()
    if cache is None or cache.limit <= 0 or fc.n == 0:
        return None
    return cache.get(chunk, fc, axes)


def cached_taps(chunk: Samples, axes: tuple[Axis, ...], block_size: int = DEFAULT_BLOCK
                ) -> ChunkTaps | None:
    """The chunk's taps from this context's ``tap_cache`` (computed now if not there yet);
    None without a cache, or where its budget is spent."""
    if _fused is None:
        return None
    return _cached_taps(chunk, _FusedChunk(chunk, axes, block_size), axes)


def _angular_numba(state: SSFState, chunk: Samples, d: int, block_size: int) -> tuple[F64, F64]:
    assert _fused is not None
    axis = state.axes[d]
    c = state.components
    k = axis.knots
    ni = axis.intervals
    n = len(chunk)
    parts = max(1, min(_fused.PARTS, -(-n // block_size)))
    blk_a = np.zeros((parts, ni, 2 * c, 2 * c))
    blk_b = np.zeros((parts, ni, 2 * c))
    if n:
        fc = _FusedChunk(chunk, state.axes, block_size)
        cached = _cached_taps(chunk, fc, state.axes)
        coefficients = np.ascontiguousarray(state.coefficients, dtype=np.float64)
        factors = _fused.pack_factors(state.factors)

        def part(p: int) -> None:
            assert _fused is not None
            if cached is None:
                buf = fc.buffer()
                block = fc.empty_taps(min(n, fc.block_size))
            scratch = fc.scratch(c, ni, _fused.ANGULAR_ROWS)
            lo, hi = p * n // parts, (p + 1) * n // parts
            for start in range(lo, hi, fc.block_size):
                stop = min(hi, start + fc.block_size)
                if cached is None:
                    taps, tap0 = fc.block_taps(buf, block, _NO_ORDER, start, stop), start
                else:
                    taps, tap0 = cached, 0
                _fused.angular_accumulate(
                    taps.lo, taps.alpha, taps.cos_i, tap0, start, stop - start, fc.texel,
                    fc.value, fc.weight, coefficients, factors, d, blk_a[p],
                    blk_b[p], scratch,
                )  # fmt: skip

        _map_parts(part, parts)
    a_sum = blk_a.sum(axis=0)
    a_sum[:, c:, :c] = a_sum[:, :c, c:]  # the lower-left block is the upper-right one (symmetric)
    return _assemble(a_sum, blk_b.sum(axis=0), axis, c, k)


def _angular_numpy(state: SSFState, chunk: Samples, d: int, block_size: int) -> tuple[F64, F64]:
    """The reference implementation: per-interval BLAS Grams of materialised rows."""
    axis = state.axes[d]
    c = state.components
    k = axis.knots
    ni = axis.intervals
    blk_a = np.zeros((ni, 2 * c, 2 * c))
    blk_b = np.zeros((ni, 2 * c))
    for b in blocks(len(chunk), block_size):
        taps, cos_i = _taps(state.axes, chunk.wi[b], chunk.wo[b])
        sw = np.sqrt(chunk.weight[b].astype(np.float64))
        scale = sw * cos_i
        p: F64 | None = None
        for dd, (f, tap) in enumerate(zip(state.factors, taps, strict=True)):
            if dd != d:
                vals = _values(f, tap)
                p = vals if p is None else p * vals
        lo, _, alpha = taps[d]
        order = np.argsort(lo.astype(np.int16), kind="stable")
        lo_s = lo[order]
        pw = scale[order, None] if p is None else p[order] * scale[order, None]
        g = state._st[chunk.texel[b][order]] * pw[:, None, :]  # (n, 3, C)
        y = np.empty((g.shape[0], 3, 2 * c))
        np.multiply(g, alpha.astype(np.float64)[order, None, None], out=y[:, :, c:])
        np.subtract(g, y[:, :, c:], out=y[:, :, :c])
        rhs = chunk.value[b][order].astype(np.float64) * sw[order, None]  # (n, 3)
        counts = np.bincount(lo_s, minlength=ni)
        bounds = np.concatenate(([0], np.cumsum(counts)))
        for i in np.flatnonzero(counts):
            yi = y[bounds[i] : bounds[i + 1]].reshape(-1, 2 * c)
            blk_a[i] += yi.T @ yi
            blk_b[i] += yi.T @ rhs[bounds[i] : bounds[i + 1]].reshape(-1)
    return _assemble(blk_a, blk_b, axis, c, k)


def _assemble(blk_a: F64, blk_b: F64, axis: Axis, c: int, k: int) -> tuple[F64, F64]:
    """Scatter per-interval (2C × 2C) blocks into the (C·K)² normal matrix."""
    lo = np.arange(axis.intervals)
    hi = (lo + 1) % k
    comp = np.arange(c) * k
    cols = np.concatenate((comp[None, :] + lo[:, None], comp[None, :] + hi[:, None]), axis=1)
    flat = (cols[:, :, None] * (c * k) + cols[:, None, :]).ravel()
    a: F64 = np.bincount(flat, weights=blk_a.ravel(), minlength=(c * k) ** 2).astype(np.float64)
    rhs: F64 = np.bincount(cols.ravel(), weights=blk_b.ravel(), minlength=c * k).astype(np.float64)
    return a.reshape(c * k, c * k), rhs


@dataclass(frozen=True)
class SpatialSystem:
    """Per-texel normal equations of the spatial coefficients of one chunk."""

    texels: NDArray[np.int64]  # (u,) unique
    gram: F64  # (u, C, C)
    rhs: F64  # (u, C, 3)


def spatial_normal_equations(
    state: SSFState, chunk: Samples, *, block_size: int = DEFAULT_BLOCK
) -> SpatialSystem:
    """``H_t`` and ``r_t`` for the texels of a chunk (texels may repeat across chunks: add)."""
    if get_backend() == "numba":
        return _spatial_numba(state, chunk, block_size)
    return _spatial_numpy(state, chunk, block_size)


def _spatial_numba(state: SSFState, chunk: Samples, block_size: int) -> SpatialSystem:
    assert _fused is not None
    c = state.components
    n = len(chunk)
    if n == 0:
        return SpatialSystem(np.zeros(0, np.int64), np.zeros((0, c, c)), np.zeros((0, c, 3)))
    fc = _FusedChunk(chunk, state.axes, block_size)
    cached = _cached_taps(chunk, fc, state.axes)
    perm = _sorted_by_texel(fc.texel)
    order = _NO_ORDER if perm is None else perm.astype(np.int64)
    uniq, starts = _segments(fc.texel if perm is None else fc.texel[perm])
    bounds = np.append(starts, n).astype(np.int64)
    factors = _fused.pack_factors(state.factors)
    u = uniq.shape[0]
    gram = np.zeros((u, c, c))
    rhs = np.zeros((u, c, 3))
    parts = max(1, min(_fused.PARTS, u, -(-n // fc.block_size)))

    def part(p: int) -> None:  # whole texels: parts write disjoint rows
        assert _fused is not None
        if cached is None:
            buf = fc.buffer()
            block = fc.empty_taps(min(n, fc.block_size))
        scratch = fc.scratch(c, 0, np.float64)
        g_lo, g_hi = p * u // parts, (p + 1) * u // parts
        for start in range(int(bounds[g_lo]), int(bounds[g_hi]), fc.block_size):
            stop = min(int(bounds[g_hi]), start + fc.block_size)
            if cached is None:  # taps of these positions
                taps, tap_order, tap0 = fc.block_taps(buf, block, order, start, stop), _NO_ORDER, start
            else:  # taps of every sample, in sample order
                taps, tap_order, tap0 = cached, order, 0
            g0 = int(np.searchsorted(bounds, start, side="right")) - 1
            g1 = int(np.searchsorted(bounds, stop - 1, side="right"))
            _fused.spatial_accumulate(
                taps.lo, taps.alpha, taps.cos_i, tap_order, tap0, start, stop - start,
                fc.value, fc.weight, order, bounds, g0, g1, factors, gram, rhs,
                scratch,
            )  # fmt: skip

    _map_parts(part, parts)
    return SpatialSystem(uniq, gram, rhs)


def _spatial_numpy(state: SSFState, chunk: Samples, block_size: int) -> SpatialSystem:
    """The reference implementation: sparse segment sums of materialised outer products."""
    c = state.components
    order = _sorted_by_texel(chunk.texel)
    parts_t: list[NDArray[np.int64]] = []
    parts_h: list[F64] = []
    parts_r: list[F64] = []
    for b in blocks(len(chunk), block_size):
        idx = np.arange(b.start, b.stop) if order is None else order[b]
        texel = chunk.texel[idx]
        phi, cos_i = component_values(state, chunk.wi[idx], chunk.wo[idx])
        w = chunk.weight[idx].astype(np.float64)
        q = phi * (w * cos_i)[:, None]  # √w cos Φ times √w
        uniq, starts = _segments(texel)
        outer = q[:, :, None] * (phi * cos_i[:, None])[:, None, :]
        seg = _segment_matrix(starts, texel.shape[0])
        parts_h.append((seg @ outer.reshape(-1, c * c)).reshape(-1, c, c))
        rv = q[:, :, None] * chunk.value[idx].astype(np.float64)[:, None, :]
        parts_r.append((seg @ rv.reshape(-1, c * 3)).reshape(-1, c, 3))
        parts_t.append(uniq)
    if not parts_t:
        return SpatialSystem(np.zeros(0, np.int64), np.zeros((0, c, c)), np.zeros((0, c, 3)))
    texels = np.concatenate(parts_t)
    gram = np.concatenate(parts_h)
    rhs = np.concatenate(parts_r)
    if len(parts_t) > 1:  # a texel may straddle two blocks
        uniq, starts = _segments(texels)
        if uniq.shape[0] != texels.shape[0]:
            gram = np.add.reduceat(gram, starts, axis=0)
            rhs = np.add.reduceat(rhs, starts, axis=0)
            texels = uniq
    return SpatialSystem(texels, gram, rhs)


def solve_texels(gram: F64, rhs: F64, ridge: float = DEFAULT_RIDGE) -> F64:
    """Batched per-texel solves ``(H_t + ε_t I) S_t = r_t``, ``ε_t = ridge · trace(H_t) / C``.

    The relative ridge bounds each texel's condition number, which keeps
    near-collinear components (the CP degeneracy of sparse texels) from
    cancelling with large coefficients.
    """
    c = gram.shape[-1]
    if gram.shape[0] == 0:
        return np.zeros((0, c, 3))
    eps = ridge * np.trace(gram, axis1=1, axis2=2) / c + 1e-30
    h = gram + eps[:, None, None] * np.eye(c)
    return np.linalg.solve(h, rhs)


@dataclass(frozen=True)
class SpatialBlock:
    """Coefficients solved locally for texels ``texel_lo .. texel_lo + len − 1``."""

    texel_lo: int
    coefficients: F64  # (hi − lo, C, 3)


def spatial_update_chunk(
    state: SSFState,
    chunk: Samples,
    texel_range: tuple[int, int] | None = None,
    *,
    ridge: float = DEFAULT_RIDGE,
    block_size: int = DEFAULT_BLOCK,
) -> SpatialBlock:
    """Spatial update without the spatial term, solved where the chunk lives.

    Valid when every sample of the texels in ``texel_range`` (default: the
    chunk's own range) is in this chunk. Texels of the range without samples
    get zero coefficients, as in the gathered solve. The numba backend solves
    with ``fused.solve_texels`` (same ridge, partial-pivoting elimination).
    """
    system = spatial_normal_equations(state, chunk, block_size=block_size)
    if texel_range is None:
        lo = int(system.texels[0]) if system.texels.size else 0
        hi = int(system.texels[-1]) + 1 if system.texels.size else 0
    else:
        lo, hi = texel_range
    out = np.zeros((hi - lo, state.components, 3))
    if get_backend() == "numba" and system.texels.size:
        assert _fused is not None
        rows = (system.texels - lo).astype(np.int64)
        u = rows.shape[0]
        parts = max(1, min(_thread_count(), u // 256))

        def solve(p: int) -> None:  # disjoint texels per part
            assert _fused is not None
            a, b = p * u // parts, (p + 1) * u // parts
            _fused.solve_texels(system.gram[a:b], system.rhs[a:b], float(ridge), rows[a:b], out)

        _map_parts(solve, parts)
    else:
        out[system.texels - lo] = solve_texels(system.gram, system.rhs, ridge)
    return SpatialBlock(lo, out)
