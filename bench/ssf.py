"""Benchmark: one SSF ALS sweep over N samples against a streaming roofline.

    .venv/bin/python bench/ssf.py [--samples 10000000] [--texels 100000] [--components 8]
                                  [--backends numba,numpy] [--threads N]

Each backend of the sample passes (``fitting.ssf.kernels``: fused numba
kernels, or the numpy reference) runs the same sweep; one column each.

A sweep reads every sample D + 1 times (one spatial pass, one per angular
dimension). The roofline is the time numpy needs to stream the same sample
arrays (texel, wi, wo, value, weight) that many times (``np.add.reduce`` over
each array, chunk by chunk, best of three). Peak memory is what ``tracemalloc``
saw allocated during the sweep on top of the samples, next to T·C·3 float64
(the coefficients) for scale.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time
import tracemalloc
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


def roofline(chunks: list[Samples], passes: int) -> float:
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        acc = 0.0
        for _ in range(passes):
            for c in chunks:
                for arr in (c.texel, c.wi, c.wo, c.value, c.weight):
                    acc += float(np.add.reduce(arr, axis=None))
        best = min(best, time.perf_counter() - t0)
    return best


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
    args = ap.parse_args()
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    if args.threads is not None:
        kernels.set_threads(args.threads)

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
        with kernels.use_backend(b):
            sweep(state, chunks[:1], totals, args.block)
    roof = roofline(chunks, passes)

    results: dict[str, tuple[float, int]] = {}
    for b in backends:
        with kernels.use_backend(b):
            if args.profile:
                prof = cProfile.Profile()
                prof.enable()
                sweep(state, chunks, totals, args.block)
                prof.disable()
                print(f"--- {b}")
                pstats.Stats(prof).sort_stats("tottime").print_stats(12)
            t0 = time.perf_counter()
            sweep(state, chunks, totals, args.block)
            seconds = time.perf_counter() - t0
            tracemalloc.start()
            sweep(state, chunks, totals, args.block)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
        results[b] = (seconds, peak)

    mib = 2.0**20
    tc = args.texels * c * 3 * 8
    common = [
        ("samples N", f"{args.samples:,}"),
        ("texels T / components C / D", f"{args.texels:,} / {c} / {len(axes)}"),
        ("chunk / block", f"{args.chunk:,} / {args.block:,}"),
        ("numba threads", f"{kernels._threads}"),
        (f"roofline seconds ({passes} passes)", f"{roof:.3f}"),
        ("sample arrays MiB", f"{samples.nbytes / mib:.0f}"),
        ("T*C*3 float64 MiB (for scale)", f"{tc / mib:.0f}"),
    ]
    per = [
        ("sweep seconds", lambda r: f"{r[0]:.2f}"),
        ("samples/s", lambda r: f"{args.samples / r[0]:,.0f}"),
        ("ratio to roofline", lambda r: f"{r[0] / roof:.1f}x"),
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
