"""Benchmark: matacq's CP-ALS against pyttb and tensorly on the issue's tensor (issue 16).

    .venv/bin/pip install -r bench/requirements-compression.txt
    .venv/bin/python -m bench.cp [--views 64 --lights 64 --side 64] [--ratio 150]
        [--iters 15] [--threads 1] [--anchors pyttb,tensorly] [--before OLD_cp.py]
        [--scaling]

One BTF-like float32 tensor (``bench.btf``, the same generator and seed as
``bench/tucker.py``: views × lights × side² texels × RGB; side 64 is the issue's 201 MB
tensor), the rank matacq's CP takes from ``1:ratio`` of its float32 bytes
(``fitting.tensor.cp.cp_rank``: R = 79 at 1:150, the issue's), exactly ``--iters`` ALS
sweeps on every side (no early stop: pyttb ``stoptol=0``, tensorly ``tol=0``, matacq
``tol=0``) from each library's own start (matacq and tensorly: leading singular vectors;
pyttb: its default random start, ``np.random.seed(0)``), in one process, every BLAS pool
pinned to ``--threads`` (threadpoolctl). Every method computes in float64. SER (mean
squared error ÷ mean square) on the float32 reconstruction; peak: the largest numpy
allocation above the input during the fit (tracemalloc: numpy reports its buffers).
``anchor ÷ matacq``: the anchor's fit time over matacq's (> 1: matacq faster).

``--before`` times another checkout's ``fitting/tensor/cp.py`` (its ``cp_als``) on the same
tensor: the one-MTTKRP-per-mode ALS before the dimension tree. tensorly's parafac holds
≈ 10 GiB on this tensor: it is an anchor only when named. ``--scaling`` adds matacq's fit
at 2× and 4× the texels (other generator seeds appended along the texel mode, same rank):
time should grow linearly.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from bench.blas import module_before, uptime
from bench.tucker import btf, pinned_btf, tensor_args
from fitting.metrics import ser
from fitting.tensor import make_model
from fitting.tensor.cp import cp_rank, cp_to_tensor

Row = dict[str, Any]


def traced(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    """``fn()``, its wall time and its peak traced allocation (MiB)."""
    tracemalloc.start()
    t = time.perf_counter()
    try:
        out = fn()
        dt = time.perf_counter() - t
        peak = tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()
    return out, dt, peak


def score(X: np.ndarray, weights: Any, factors: Any) -> float:
    return ser(cp_to_tensor(np.asarray(weights, np.float32),
                            [np.asarray(U, np.float32) for U in factors]), X)


def before_als(path: str) -> Callable[..., Any]:
    """``cp_als`` of another checkout's ``fitting/tensor/cp.py``, loaded beside this one."""
    fn: Callable[..., Any] = module_before(path, "_cp_before").cp_als
    return fn


def run(X: np.ndarray, rank: int, iters: int, anchors: list[str], before: str
        ) -> Iterator[Row]:
    """Each method's row as soon as it is measured, matacq's first (``speedup``: the
    method's fit time over matacq's)."""
    spec = {"model": "cp", "rank": rank, "max_iter": iters, "tol": 0.0, "init": "svd"}
    model, base, peak = traced(lambda: make_model(spec).fit(X))
    yield {"method": "matacq CP (dimension tree)", "sweeps": len(model.errors_), "fit": base,
           "peak": peak, "ser": ser(model.decompress(), X), "speedup": 1.0}
    del model
    if before:
        als = before_als(before)
        (w, f, errs), t, peak = traced(lambda: als(X.astype(np.float64), rank, iters, 0.0, "svd",
                                                   np.random.default_rng(0)))
        yield {"method": "matacq CP before (one MTTKRP per mode)", "sweeps": len(errs),
               "fit": t, "peak": peak, "ser": score(X, w, f), "speedup": t / base}
    if "pyttb" in anchors:
        import pyttb as ttb

        T = ttb.tensor(X.astype(np.float64))
        np.random.seed(0)  # noqa: NPY002 (pyttb draws its random start from the global RNG)
        res, t, peak = traced(lambda: ttb.cp_als(T, rank, maxiters=iters, stoptol=0.0,
                                                 printitn=0))
        M = res[0]
        yield {"method": "pyttb cp_als (random start)", "sweeps": res[2].get("iters", iters),
               "fit": t, "peak": peak, "ser": score(X, M.weights, M.factor_matrices),
               "speedup": t / base}
        del T
    if "tensorly" in anchors:
        import tensorly as tl
        from tensorly.decomposition import parafac

        tl.set_backend("numpy")
        (w, f), t, peak = traced(lambda: parafac(tl.tensor(X.astype(np.float64)), rank=rank,
                                                 n_iter_max=iters, tol=0.0, init="svd"))
        yield {"method": "tensorly parafac (svd)", "sweeps": iters, "fit": t, "peak": peak,
               "ser": score(X, w, f), "speedup": t / base}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    tensor_args(ap, iters=15)
    ap.add_argument("--anchors", default="pyttb")
    ap.add_argument("--before", default="", help="cp.py of another checkout, timed as 'before'")
    ap.add_argument("--scaling", action="store_true")
    args = ap.parse_args(argv)
    anchors = [a for a in args.anchors.split(",") if a]

    with threadpool_limits(limits=args.threads):
        X = pinned_btf(args)
        rank = cp_rank(X.shape, None, 1 / args.ratio)
        print(f"tensor {list(X.shape)} float32, {X.nbytes / 1e6:.0f} MB, rank {rank} "
              f"(1:{args.ratio:g}), {args.iters} sweeps, no early stop\n")
        print("| method | sweeps | fit s | peak MiB | SER | anchor ÷ matacq |")
        print("|---|---:|---:|---:|---:|---:|")
        for r in run(X, rank, args.iters, anchors, args.before):
            print(f"| {r['method']} | {r['sweeps']} | {r['fit']:.2f} | {r['peak']:.0f} | "
                  f"{r['ser']:.4e} | {r['speedup']:.2f}× |", flush=True)
        if args.scaling:
            print("\n| texels | matacq fit s | ÷ 1× |")
            print("|---:|---:|---:|")
            parts, base = [X], None
            for k in (1, 2, 4):
                while len(parts) < k:
                    parts.append(btf(args.views, args.lights, args.side, seed=len(parts)))
                Xk = np.concatenate(parts, axis=2) if k > 1 else X
                spec = {"model": "cp", "rank": rank, "max_iter": args.iters, "tol": 0.0}

                def fit(Xk: np.ndarray = Xk, spec: dict[str, Any] = spec) -> Any:
                    return make_model(spec).fit(Xk)

                _, t, _p = traced(fit)
                base = base or t
                print(f"| {Xk.shape[2]} | {t:.2f} | {t / base:.2f} |", flush=True)
                del Xk
        print(f"\nuptime after: {uptime()}")


if __name__ == "__main__":
    main()
