"""Benchmark: one SSF ALS sweep over N samples against a streaming roofline.

    .venv/bin/python bench/ssf.py [--samples 10000000] [--texels 100000] [--components 8]
                                  [--backends numba,numpy] [--threads N] [--no-tap-cache]

Each backend of the sample passes (``fitting.ssf.kernels``: fused numba
kernels, or the numpy reference) runs the same sweep; one column each. The
sweeps run inside ``kernels.tap_cache()`` as ``fit_ssf``'s do: the numba
backend computes the knot taps of every sample once (the first pass, timed
apart as "tap precompute") and then reads them (``ChunkTaps``) instead of
``wi``/``wo`` (``--no-tap-cache``: taps recomputed every pass).

A sweep reads every sample D + 1 times (one spatial pass, one per angular
dimension). The roofline is the time numpy needs to stream the arrays the
sweep actually reads that many times (``np.add.reduce`` over each array, chunk
by chunk, best of three), split over the same number of threads as the numba
passes: texel, value, weight and the taps (lo, alpha, cos θi) with the cache,
texel, wi, wo, value, weight without (the numpy reference reads the latter;
its ratio is to the roofline of its own bytes). Each array is reduced in its
own dtype (no casting loop), so the roofline is numpy's reduction speed, which
here (≈ 2 G elements/s per thread) binds before the memory bandwidth does; its
GB/s is printed beside it. Peak memory is what
``tracemalloc`` saw allocated during the sweep on top of the samples (and the
taps), next to T·C·3 float64 (the coefficients) for scale. CPU/wall is the
process CPU time over the wall time of the timed sweep.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import pstats
import time
import tracemalloc
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from fitting.samples import Samples
from fitting.ssf import kernels
from fitting.ssf.als import angular_step, reduce_summaries, sequential_map, spatial_step
from fitting.ssf.angles import make_axes
from fitting.ssf.estimator import split_samples
from fitting.ssf.kernels import DEFAULT_BLOCK, SSFState, chunk_summary


def make_samples(n: int, texels: int, rng: np.random.Generator) -> Samples:
    def hemi(m: int) -> np.ndarray:
        v = rng.standard_normal((m, 3), dtype=np.float32)
        v[:, 2] = np.abs(v[:, 2]) + 0.05
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    texel = np.sort(rng.integers(0, texels, n))
    value = rng.random((n, 3), dtype=np.float32)
    return Samples(texel, hemi(n), hemi(n), value, np.ones(n, dtype=np.float32))


def roofline(arrays: list[list[np.ndarray]], passes: int, threads: int) -> float:
    """Best of 3: ``np.add.reduce`` over every array of every chunk ``passes`` times, each
    array cut into ``threads`` pieces reduced on as many threads (numpy releases the GIL)."""
    pool = ThreadPoolExecutor(threads) if threads > 1 else None
    pieces = [p for chunk in arrays for arr in chunk
              for p in np.array_split(arr.reshape(-1), threads)]

    def reduce(x: np.ndarray) -> float:  # in the array's own dtype: no casting loop
        return float(np.add.reduce(x, axis=None, dtype=x.dtype))

    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        acc = 0.0
        for _ in range(passes):
            for i in range(0, len(pieces), threads):
                group = pieces[i : i + threads]
                acc += sum(pool.map(reduce, group) if pool is not None else map(reduce, group))
        best = min(best, time.perf_counter() - t0)
    if pool is not None:
        pool.shutdown()
    return best


def read_arrays(chunk: Samples, taps: kernels.ChunkTaps | None) -> list[np.ndarray]:
    """The arrays of a chunk a pass reads: with cached taps, those instead of wi/wo."""
    if taps is None:
        return [chunk.texel, chunk.wi, chunk.wo, chunk.value, chunk.weight]
    return [chunk.texel, chunk.value, chunk.weight, taps.lo, taps.alpha, taps.cos_i]


def sweep(state: SSFState, chunks: list[Samples], totals: Any, block: int) -> SSFState:
    coeffs = spatial_step(state, chunks, sequential_map, totals, 0.0, None, 1e-6, block)
    state = SSFState(state.axes, state.factors, coeffs)
    for d in range(len(state.axes)):
        state, _ = angular_step(state, d, chunks, sequential_map, 1e-3, block)
    return state


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=10_000_000)
    ap.add_argument("--texels", type=int, default=100_000)
    ap.add_argument("--components", type=int, default=8)
    ap.add_argument("--anisotropic", action="store_true")
    ap.add_argument("--chunk", type=int, default=1 << 20, help="samples per chunk")
    ap.add_argument("--block", type=int, default=DEFAULT_BLOCK, help="samples per vectorised block")
    ap.add_argument("--profile", action="store_true", help="print the top of a cProfile of the sweep")
    ap.add_argument("--backends", default="numba,numpy", help="comma-separated, columns in this order")
    ap.add_argument("--threads", type=int, default=None, help="numba backend worker threads")
    ap.add_argument("--no-tap-cache", action="store_true", help="recompute the taps every pass")
    args = ap.parse_args()
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    if args.threads is not None:
        kernels.set_threads(args.threads)
    threads = kernels._thread_count()

    rng = np.random.default_rng(0)
    samples = make_samples(args.samples, args.texels, rng)
    chunks = split_samples(samples, args.chunk)
    axes = make_axes(None, args.anisotropic)
    c = args.components
    totals = reduce_summaries([chunk_summary(ch) for ch in chunks], args.texels)
    state = SSFState(
        axes,
        tuple(1.0 + 0.1 * rng.standard_normal((c, ax.knots)) for ax in axes),
        rng.random((args.texels, c, 3)),
    )
    passes = len(axes) + 1
    for b in backends:  # warm-up (imports, numba compilation or cache load, BLAS threads)
        with kernels.use_backend(b), kernels.tap_cache():
            sweep(state, chunks[:1], totals, args.block)

    results: dict[str, tuple[float, int, float, float, float, float]] = {}
    for b in backends:
        cache_on = b == "numba" and not args.no_tap_cache
        with contextlib.ExitStack() as stack:
            stack.enter_context(kernels.use_backend(b))
            cache = stack.enter_context(kernels.tap_cache(None if cache_on else 0))
            t0 = time.perf_counter()
            taps = [kernels.cached_taps(ch, axes, args.block) for ch in chunks] if cache_on else None
            precompute = time.perf_counter() - t0
            read = [read_arrays(ch, None if taps is None else taps[i]) for i, ch in enumerate(chunks)]
            roof = roofline(read, passes, threads)
            per_sample = sum(a.nbytes for arrs in read for a in arrs) / args.samples
            if args.profile:
                prof = cProfile.Profile()
                prof.enable()
                sweep(state, chunks, totals, args.block)
                prof.disable()
                print(f"--- {b}")
                pstats.Stats(prof).sort_stats("tottime").print_stats(12)
            c0 = time.process_time()
            t0 = time.perf_counter()
            sweep(state, chunks, totals, args.block)
            seconds = time.perf_counter() - t0
            cpu = (time.process_time() - c0) / seconds
            tracemalloc.start()
            sweep(state, chunks, totals, args.block)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            assert (cache.used > 0) == cache_on
        results[b] = (seconds, peak, roof, precompute if cache_on else float("nan"), cpu, per_sample)

    mib = 2.0**20
    tc = args.texels * c * 3 * 8
    tap_mib = kernels.tap_bytes(args.samples, len(axes)) / mib
    common = [
        ("samples N", f"{args.samples:,}"),
        ("texels T / components C / D", f"{args.texels:,} / {c} / {len(axes)}"),
        ("chunk / block", f"{args.chunk:,} / {args.block:,}"),
        ("numba threads", f"{threads}"),
        ("sample arrays MiB", f"{samples.nbytes / mib:.0f}"),
        ("T*C*3 float64 MiB (for scale)", f"{tc / mib:.0f}"),
    ]
    per = [
        ("sweep seconds", lambda r: f"{r[0]:.2f}"),
        ("samples/s", lambda r: f"{args.samples / r[0]:,.0f}"),
        ("CPU/wall during the sweep", lambda r: f"{r[4]:.2f}"),
        ("ratio to roofline", lambda r: f"{r[0] / r[2]:.1f}x"),
        (f"roofline seconds ({passes} passes)", lambda r: f"{r[2]:.3f}"),
        ("bytes read per sample and pass", lambda r: f"{r[5]:.0f}"),
        ("roofline read GB/s", lambda r: f"{r[5] * args.samples * passes / r[2] / 1e9:.1f}"),
        ("tap precompute seconds (once per fit)", lambda r: "-" if r[3] != r[3] else f"{r[3]:.2f}"),
        ("tap cache MiB (kept for the fit)", lambda r: "-" if r[3] != r[3] else f"{tap_mib:.0f}"),
        ("peak extra during sweep MiB", lambda r: f"{r[1] / mib:.0f}"),
    ]
    rows = [(k, [v] * len(backends)) for k, v in common[:4]]
    rows += [(k, [f(results[b]) for b in backends]) for k, f in per]
    rows += [(k, [v] * len(backends)) for k, v in common[4:]]
    width = max(len(k) for k, _ in rows)
    cols = [max(len(b), *(len(v[i]) for _, v in rows)) for i, b in enumerate(backends)]
    print("| " + "quantity".ljust(width) + " | " + " | ".join(b.ljust(w) for b, w in zip(backends, cols, strict=True)) + " |")
    print("|" + "-" * (width + 2) + "|" + "|".join("-" * (w + 2) for w in cols) + "|")
    for k, vals in rows:
        print("| " + k.ljust(width) + " | " + " | ".join(v.ljust(w) for v, w in zip(vals, cols, strict=True)) + " |")


if __name__ == "__main__":
    main()
