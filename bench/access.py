"""Benchmark: random access of the sample models (SSF, microfacet) against per-texel PCA.

    PYTHONPATH=$PWD .venv/bin/python bench/access.py [--texels 4096] [--queries 10000]

Issue 16's goal: a renderer's random access into a material, *SSF ≤ 2× PCA*. A PCA entry
is ``μ[j] + U[i]·V[j]`` (``PCA.decompress_at``, one scalar of the view × light × texel ×
RGB tensor); an SSF or microfacet query is one (texel, ωi, ωo) pair in RGB (``predict``:
angles, knot taps and C products of D factor lerps, or the GGX lobe), so its time per
*value* is the query's over 3. Every model is fitted on the same texel count in this run
(PCA at 1:50 on a 32 × 32 × T × RGB BTF-like tensor, ``bench.btf``; SSF with the job's
defaults, C = 4 with the φh axis, and microfacet on samples of that tensor's directions),
then queried at the same number of random points, best of 5, BLAS pinned to 1 thread.
"""

from __future__ import annotations

import argparse
import subprocess
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

from bench.btf import make_btf
from fitting.microfacet import Microfacet
from fitting.registry import SSF_DEFAULTS
from fitting.samples import Samples
from fitting.ssf import SSF
from fitting.tensor.pca import PCA


def best_of(fn: Callable[[], Any], n: int = 5) -> float:
    fn()
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return min(out)


def hemisphere(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.05
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--texels", type=int, default=4096, help="a square: side² texels")
    ap.add_argument("--queries", type=int, default=10_000)
    ap.add_argument("--samples-per-texel", type=int, default=40)
    args = ap.parse_args()
    print(subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    print("BLAS/OpenMP:", [(p["internal_api"], p.get("version"), p["num_threads"])
                           for p in threadpool_info()])
    rng = np.random.default_rng(0)
    t, q = args.texels, args.queries
    rows: list[tuple[str, str, float, float]] = []
    with threadpool_limits(1):
        side = int(round(np.sqrt(t)))
        X = make_btf(32, 32, side, seed=0).X.astype(np.float32)  # (32, 32, side², 3)
        t = X.shape[2]
        pca = PCA(ratio=1 / 50).fit(X)
        idx = tuple(rng.integers(0, s, q) for s in X.shape)
        t_pca = best_of(lambda: pca.decompress_at(idx))
        rows.append((f"pca r={pca.scores_.shape[1]} (1:50)", "entry", t_pca / q, t_pca / q))

        n = t * args.samples_per_texel
        texel = np.repeat(np.arange(t), args.samples_per_texel)
        wi, wo = hemisphere(rng, n), hemisphere(rng, n)
        h = wi + wo
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        value = (0.2 + 2.0 * np.exp(-((1 - h[:, 2]) / 0.05)))[:, None] * wi[:, 2:3] \
            * rng.uniform(0.5, 1.0, (t, 3))[texel]
        samples = Samples.from_arrays(texel, wi, wo, value.astype(np.float32))
        qt = rng.integers(0, t, q)
        qi, qo = hemisphere(rng, q).astype(np.float32), hemisphere(rng, q).astype(np.float32)
        ssf = SSF(**{**SSF_DEFAULTS, "max_iter": 2}).fit(samples, t)
        t_ssf = best_of(lambda: ssf.predict(qt, qi, qo))
        rows.append((f"ssf C={ssf.components} φh (job defaults)", "(texel, ωi, ωo) RGB",
                     t_ssf / q, t_ssf / q / 3))
        mf = Microfacet().fit(samples, t)
        t_mf = best_of(lambda: mf.predict(qt, qi, qo))
        rows.append(("microfacet", "(texel, ωi, ωo) RGB", t_mf / q, t_mf / q / 3))
    print(f"\n{t} texels, {q} random queries, best of 5, 1 thread\n")
    print("| model | query | µs/query | µs/value | ÷ PCA (per value) |")
    print("|---|---|---:|---:|---:|")
    for name, what, per_q, per_v in rows:
        print(f"| {name} | {what} | {per_q * 1e6:.3f} | {per_v * 1e6:.3f} | "
              f"{per_v / (t_pca / q):.1f}× |")


if __name__ == "__main__":
    main()
