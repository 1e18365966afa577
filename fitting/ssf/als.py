"""Alternating least squares for the SSF: the functional core behind ``SSF.fit``.

One iteration (a sweep) is: the spatial update (all coefficients ``S`` with
the angular factors fixed), then the angular update of each dimension ``d`` in
turn (all C·K_d knot values of that dimension, everything else fixed). Each
update is a linear least-squares problem solved exactly, so the data term never
increases except by the regularisers' trade-off.

Angular regulariser: for component ``c`` in dimension ``d`` the penalty is
``μ_c ‖Δ² f_{c,d}‖²`` (circular second differences on periodic axes) with
``μ_c = λ_a · mean diag`` of that component's block of the normal matrix, so
``λ_a`` does not depend on the sample count or on how the scale of a component
is split between its factors. After each angular update every ``f_{c,d}`` is
scaled to unit RMS over its knots (largest-magnitude knot positive) and the
scale moves into ``S[:, c, :]``, which fixes the CP scale ambiguity and keeps
the systems well conditioned.

Initialisation (deterministic, not random): component 0 has constant factors
and per-texel Lambertian albedo coefficients; component ``c ≥ 1`` starts as one
cosine basis function ``cos(m π u)`` (``cos(2 m π u)`` on periodic axes) on
one axis — θh first, then θd, φd, φh, with rising ``m`` — and zero
coefficients, which the first spatial update fills in.

Every ALS step is a map over chunks plus a reduce (a sum, or a concatenation
of disjoint texel blocks), see the package docstring.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Protocol, TypeVar

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from fitting import metrics
from fitting.samples import Samples
from fitting.ssf.affinity import LowRankAffinity, nystrom_affinity, solve_spatial_cg
from fitting.ssf.angles import Axis
from fitting.ssf.kernels import (
    DEFAULT_BLOCK,
    DEFAULT_RIDGE,
    ChunkSummary,
    SpatialBlock,
    SpatialSystem,
    SSFState,
    angular_normal_equations,
    chunk_summary,
    predict_values,
    solve_texels,
    spatial_normal_equations,
    spatial_update_chunk,
    tap_cache,
)

F64 = NDArray[np.float64]
R = TypeVar("R")


class ChunkMapper(Protocol):
    """``map_chunks(fn, chunks)``: apply ``fn`` to the samples of every chunk, in order.

    ``chunks`` are opaque handles (``Samples`` for the default mapper; e.g.
    keys of a sample store on Dask). The mapper loads each handle's samples
    where it runs and returns ``[fn(samples) for each chunk]`` in input order.
    """

    def __call__(self, fn: Callable[[Samples], R], chunks: Sequence[Any], /) -> list[R]: ...


def sequential_map(fn: Callable[[Samples], R], chunks: Sequence[Any], /) -> list[R]:
    """The default mapper: chunks are ``Samples``, applied one after another here."""
    return [fn(chunk) for chunk in chunks]


Callback = Callable[[int, dict[str, Any]], "bool | None"]


def second_difference(axis: Axis) -> F64:
    """``Δ²`` as a matrix (rows: interior knots, or all knots circularly)."""
    k = axis.knots
    eye = np.eye(k)
    if axis.periodic:
        return np.roll(eye, -1, axis=1) - 2 * eye + np.roll(eye, 1, axis=1)
    return eye[:-2] - 2 * eye[1:-1] + eye[2:]


def initial_factors(axes: tuple[Axis, ...], components: int) -> tuple[F64, ...]:
    factors = [np.ones((components, ax.knots)) for ax in axes]
    order = [0, 1, 0, 2, 0, 1, 3, 0, 2, 1, 0, 3] if len(axes) == 4 else [0, 1, 0, 2, 0, 1, 0, 2, 1]
    freq = [0] * len(axes)
    for c in range(1, components):
        d = order[(c - 1) % len(order)]
        freq[d] += 1
        ax = axes[d]
        u = np.arange(ax.knots) / (ax.knots if ax.periodic else ax.knots - 1)
        m = freq[d] * (2 if ax.periodic else 1)
        f = np.cos(m * np.pi * u)
        factors[d][c] = f / np.sqrt(np.mean(f * f))
    return tuple(factors)


@dataclass
class FitResult:
    state: SSFState
    history: list[dict[str, float]] = field(default_factory=list)
    converged: bool = False
    stopped: bool = False
    landmarks: NDArray[np.int64] | None = None

    @property
    def n_iter(self) -> int:
        return len(self.history)


@dataclass(frozen=True)
class Totals:
    n_texels: int
    n: int
    weight_sum: float
    value_power: float
    albedo: F64  # (T, 3)
    observed: NDArray[np.int64]  # texels with at least one weighted sample
    ranges: list[tuple[int, int]]
    disjoint: bool


def reduce_summaries(summaries: list[ChunkSummary], n_texels: int | None) -> Totals:
    nonempty = [s for s in summaries if s.n > 0]
    if not nonempty:
        raise ValueError("no samples to fit")
    top = max(s.texel_hi for s in nonempty)
    if n_texels is None:
        n_texels = top
    elif top > n_texels:
        raise ValueError(f"texel index {top - 1} out of range for n_texels={n_texels}")
    num = np.zeros((n_texels, 3))
    den = np.zeros(n_texels)
    cnt = np.zeros(n_texels, dtype=np.int64)
    for s in nonempty:
        num[s.texels] += s.albedo_num
        den[s.texels] += s.albedo_den
        cnt[s.texels] += s.count
    albedo = np.divide(num, den[:, None], out=np.zeros_like(num), where=den[:, None] > 0)
    ranges = sorted((s.texel_lo, s.texel_hi) for s in nonempty)
    disjoint = all(a[1] <= b[0] for a, b in zip(ranges[:-1], ranges[1:], strict=True))
    weight_sum = sum(s.weight_sum for s in nonempty)
    if not weight_sum > 0:
        raise ValueError("weights sum to zero")
    return Totals(
        n_texels=n_texels,
        n=sum(s.n for s in nonempty),
        weight_sum=weight_sum,
        value_power=sum(s.value_power for s in nonempty),
        albedo=albedo,
        observed=np.flatnonzero(cnt > 0).astype(np.int64),
        ranges=ranges,
        disjoint=disjoint,
    )


def spatial_step(
    state: SSFState,
    chunks: Sequence[Any],
    map_chunks: ChunkMapper,
    totals: Totals,
    lambda_spatial: float,
    affinity: LowRankAffinity | None,
    ridge: float,
    block_size: int,
) -> F64:
    """New coefficients (T, C, 3) with the angular factors fixed."""
    t, c = totals.n_texels, state.components
    if affinity is None and totals.disjoint:
        parts: list[SpatialBlock] = map_chunks(
            partial(spatial_update_chunk, state, ridge=ridge, block_size=block_size), chunks
        )
        out = np.zeros((t, c, 3))
        for p in parts:
            out[p.texel_lo : p.texel_lo + p.coefficients.shape[0]] = p.coefficients
        return out
    systems: list[SpatialSystem] = map_chunks(
        partial(spatial_normal_equations, state, block_size=block_size), chunks
    )
    gram = np.zeros((t, c, c))
    rhs = np.zeros((t, c, 3))
    for s in systems:
        gram[s.texels] += s.gram
        rhs[s.texels] += s.rhs
    if affinity is None or lambda_spatial <= 0:
        return solve_texels(gram, rhs, ridge)
    x, _ = solve_spatial_cg(gram, rhs, affinity, lambda_spatial, state.coefficients, ridge=ridge)
    return x


def angular_step(
    state: SSFState,
    d: int,
    chunks: Sequence[Any],
    map_chunks: ChunkMapper,
    lambda_angular: float,
    block_size: int,
) -> tuple[SSFState, float]:
    """Update dimension ``d``; returns the new state and ``xᵀAx − 2xᵀb`` at the solution."""
    parts = map_chunks(partial(angular_normal_equations, state, d=d, block_size=block_size), chunks)
    a = np.sum([p[0] for p in parts], axis=0)
    b = np.sum([p[1] for p in parts], axis=0)
    axis = state.axes[d]
    c, k = state.components, axis.knots
    diag = np.diag(a).reshape(c, k).mean(axis=1)
    d2 = second_difference(axis)
    penalty = np.kron(np.diag(lambda_angular * diag), d2.T @ d2)
    ridge = 1e-10 * float(diag.mean()) + 1e-300
    system = a + penalty + ridge * np.eye(c * k)
    try:
        x = scipy.linalg.cho_solve(scipy.linalg.cho_factor(system), b)
    except np.linalg.LinAlgError:
        x = np.linalg.lstsq(system, b, rcond=None)[0]
    fit_part = float(x @ (a @ x) - 2.0 * (x @ b))
    f = x.reshape(c, k)
    norm = np.sqrt(np.mean(f * f, axis=1))
    peak = f[np.arange(c), np.argmax(np.abs(f), axis=1)]
    sign = np.where(peak < 0, -1.0, 1.0)
    alive = norm > 1e-300
    scale = np.where(alive, norm * sign, 1.0)
    new_f = np.where(alive[:, None], f / scale[:, None], state.factors[d])
    coefficients = state.coefficients * scale[None, :, None]
    factors = tuple(new_f if i == d else f_i for i, f_i in enumerate(state.factors))
    return SSFState(state.axes, factors, coefficients), fit_part


def checkpoint_arrays(result: FitResult) -> dict[str, NDArray[Any]]:
    """The resumable state of a fit as a plain dict of arrays."""
    out: dict[str, NDArray[Any]] = {
        "coefficients": result.state.coefficients.copy(),
        "converged": np.array(result.converged),
    }
    for ax, f in zip(result.state.axes, result.state.factors, strict=True):
        out[f"factor_{ax.name}"] = f.copy()
    keys = sorted({k for h in result.history for k in h})
    out["history_keys"] = np.array(keys)
    out["history"] = np.array([[h.get(k, np.nan) for k in keys] for h in result.history]).reshape(
        len(result.history), len(keys)
    )
    return out


def state_from_arrays(axes: tuple[Axis, ...], arrays: dict[str, NDArray[Any]]) -> SSFState:
    factors = tuple(np.array(arrays[f"factor_{ax.name}"], dtype=np.float64) for ax in axes)
    return SSFState(axes, factors, np.array(arrays["coefficients"], dtype=np.float64))


def history_from_arrays(arrays: dict[str, NDArray[Any]]) -> list[dict[str, float]]:
    keys = [str(k) for k in arrays["history_keys"]]
    return [dict(zip(keys, map(float, row), strict=True)) for row in np.asarray(arrays["history"])]


def fit_ssf(
    chunks: Sequence[Any],
    *,
    axes: tuple[Axis, ...],
    components: int,
    lambda_angular: float = 1e-3,
    lambda_spatial: float = 0.0,
    landmarks: int = 64,
    max_iter: int = 30,
    tol: float = 1e-4,
    seed: int = 0,
    n_texels: int | None = None,
    map_chunks: ChunkMapper = sequential_map,
    callback: Callback | None = None,
    warm_start: dict[str, NDArray[Any]] | None = None,
    eval_set: Samples | None = None,
    ridge: float = DEFAULT_RIDGE,
    block_size: int = DEFAULT_BLOCK,
) -> FitResult:
    """Fit an SSF to chunks of samples by ALS (see the module docstring)."""
    if components < 1:
        raise ValueError("components must be >= 1")
    totals = reduce_summaries(map_chunks(chunk_summary, chunks), n_texels)
    affinity = None
    if lambda_spatial > 0:
        rng = np.random.default_rng(seed)
        affinity = nystrom_affinity(totals.albedo, landmarks, rng, candidates=totals.observed)
    if warm_start is not None:
        state = state_from_arrays(axes, warm_start)
        if state.components != components or state.n_texels != totals.n_texels:
            raise ValueError(
                f"warm start has C={state.components}, T={state.n_texels}; "
                f"expected C={components}, T={totals.n_texels}"
            )
        history = history_from_arrays(warm_start)
        result = FitResult(state, history, bool(warm_start["converged"]))
    else:
        coefficients = np.zeros((totals.n_texels, components, 3))
        coefficients[:, 0, :] = totals.albedo
        result = FitResult(SSFState(axes, initial_factors(axes, components), coefficients))
    result.landmarks = None if affinity is None else affinity.landmarks
    n_values = 3.0 * totals.weight_sum
    prev = result.history[-1]["loss"] if result.history else np.inf
    with tap_cache():  # the chunks' knot taps: computed by the first pass, kept for the fit
        while not result.converged and result.n_iter < max_iter:
            t0 = time.perf_counter()
            state = result.state
            state = SSFState(
                axes,
                state.factors,
                spatial_step(
                    state, chunks, map_chunks, totals, lambda_spatial, affinity, ridge, block_size
                ),
            )
            fit_part = 0.0
            for d in range(len(axes)):
                state, fit_part = angular_step(state, d, chunks, map_chunks, lambda_angular, block_size)
            loss = max(totals.value_power + fit_part, 0.0)
            result.state = state
            delta = (prev - loss) / max(loss, 1e-300) if np.isfinite(prev) else np.inf
            prev = loss
            iteration = result.n_iter + 1
            entry = {
                "iteration": float(iteration),
                "loss": loss,
                "ser": loss / totals.value_power if totals.value_power > 0 else 0.0,
                "rms": float(np.sqrt(loss / n_values)),
                "delta": float(delta),
                "seconds": time.perf_counter() - t0,
            }
            if eval_set is not None:
                entry.update(evaluate(state, eval_set, block_size))
            result.history.append(entry)
            result.converged = bool(abs(delta) < tol)
            if callback is not None:
                info: dict[str, Any] = dict(entry)
                info["converged"] = result.converged
                info["checkpoint"] = partial(checkpoint_arrays, result)
                if callback(iteration, info):
                    result.stopped = True
                    break
    return result


def evaluate(state: SSFState, samples: Samples, block_size: int = DEFAULT_BLOCK) -> dict[str, float]:
    """Held-out SER and RMS of the model value (weighted by the samples' weights)."""
    pred = predict_values(state, samples.texel, samples.wi, samples.wo, block_size=block_size)
    w = samples.weight[:, None]
    return {
        "eval_ser": metrics.ser(pred, samples.value, w),
        "eval_rms": metrics.rms(pred, samples.value, w),
    }
