"""Benchmark: matacq's Tucker against pyttb, tensorly and a plain numpy ST-HOSVD (issue 16).

    .venv/bin/pip install -r bench/requirements-compression.txt
    .venv/bin/python -m bench.tucker [--views 64 --lights 64 --side 64] [--ratio 150]
        [--iters 10] [--tol 1e-6] [--threads 1] [--anchors pyttb,pyttb-random,tensorly,numpy]
        [--scaling] [--access]

One BTF-like float32 tensor (``bench.btf``: views × lights × side² texels × RGB; side 64
is the issue's 201 MB tensor), two rank sets at ``1:ratio`` of its float32 bytes: the
compression bench's greedy HOSVD-energy ranks (``bench.compression.tucker_ranks``) and
the ranks the model picks itself from ``ratio`` (``fitting.tensor.tucker.budget_ranks``).
Every method gets the same tensor, ranks, sweep count (``--iters``) and stopping rule
(stop when the relative error ‖X − X̃‖/‖X‖ improves by less than ``--tol``: pyttb's
``stoptol`` on its fit 1 − error, tensorly's ``tol`` on its error, matacq's ``tol``), in
the same process, with every BLAS pool pinned to ``--threads`` (threadpoolctl). SER
(mean squared error ÷ mean square) is measured on the reconstruction. ``speed-up`` is the
anchor's fit time ÷ matacq's on the same ranks (> 1: matacq faster).

Anchors: pyttb ``tucker_als`` from its ``nvecs`` (HOSVD) start and from its default
random start (``np.random.seed(0)``); tensorly ``tucker`` (``init="svd"``); a plain numpy
ST-HOSVD (unfolding copies, Gram ``eigh``, ``tensordot``), one pass, no iterations.

``--scaling`` adds matacq's fit at 2× and 4× the texels (tensors of other generator seeds
appended along the texel mode; the budget ranks of each size): time should grow
linearly. ``--access`` times random access of 10,000 random entries, PCA per texel at
the same ratio against Tucker at each rank set (after a first query, which builds
Tucker's access cache: the core decoded in every mode but the texels).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from bench.blas import machine, module_before, uptime
from bench.btf import make_btf
from bench.compression import tucker_ranks
from fitting.metrics import ser
from fitting.tensor import make_model
from fitting.tensor.ops import unfold
from fitting.tensor.tucker import budget_ranks, tucker_floats, tucker_gather, tucker_to_tensor

Row = dict[str, Any]


def btf(views: int, lights: int, side: int, seed: int = 0) -> np.ndarray:
    return make_btf(views=views, lights=lights, size=side, n_materials=24, seed=seed).X.astype(np.float32)


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def score(X: np.ndarray, core: Any, factors: Any) -> float:
    core = np.asarray(core, np.float32)
    factors = [np.asarray(U, np.float32) for U in factors]
    return ser(tucker_to_tensor(core, factors), X)


def numpy_st_hosvd(X: np.ndarray, ranks: list[int]) -> tuple[np.ndarray, list[np.ndarray]]:
    """The textbook ST-HOSVD in plain numpy: per mode (largest reduction first) the Gram of
    the unfolding, its leading eigenvectors, then the truncation by ``tensordot``."""
    Y = X
    factors: list[np.ndarray] = [np.eye(s, dtype=X.dtype) for s in X.shape]
    for n in sorted(range(X.ndim), key=lambda m: ranks[m] / X.shape[m]):
        if ranks[n] >= X.shape[n]:
            continue
        M = unfold(Y, n)
        w, V = np.linalg.eigh(M @ M.T)
        U = V[:, ::-1][:, :ranks[n]]
        factors[n] = U
        Y = np.moveaxis(np.tensordot(U.T, Y, axes=(1, n)), 0, n)
    return Y, factors


def old_hooi(path: str) -> Callable[..., Any]:
    """``hooi`` of another checkout's ``fitting/tensor/tucker.py`` (``git archive`` of main),
    loaded beside this one: its relative imports resolve to this ``fitting.tensor``."""
    fn: Callable[..., Any] = module_before(path, "_tucker_before").hooi
    return fn


def run(X: np.ndarray, ranks: list[int], label: str, iters: int, tol: float,
        anchors: list[str], before: str = "") -> list[Row]:
    rows: list[Row] = []
    model, t = timed(lambda: make_model({"model": "tucker", "ranks": ranks, "max_iter": iters,
                                         "tol": tol}).fit(X))
    rows.append({"set": label, "method": "matacq Tucker", "ranks": ranks, "sweeps": model.n_iter_ - 1,
                 "fit": t, "ser": ser(model.decompress(), X)})
    base = t
    if before:  # what Tucker.fit did before: the float64 copy, then hooi
        hooi = old_hooi(before)
        (core, facs, errs), t = timed(lambda: hooi(X.astype(np.float64), ranks, iters, tol))
        rows.append({"set": label, "method": "matacq Tucker before", "ranks": ranks, "sweeps": len(errs) - 1,
                     "fit": t, "ser": score(X, core, facs)})
    if "pyttb" in anchors or "pyttb-random" in anchors:
        import pyttb as ttb

        T = ttb.tensor(X.astype(np.float64))  # pyttb computes in float64
        for init in ("nvecs", "random"):
            if (init == "nvecs" and "pyttb" not in anchors) or (init == "random" and "pyttb-random" not in anchors):
                continue
            np.random.seed(0)  # noqa: NPY002 (pyttb draws its random start from the global RNG)

            def als(init: Any = init) -> Any:
                return ttb.tucker_als(T, list(ranks), maxiters=iters, stoptol=tol, init=init, printitn=0)

            with contextlib.redirect_stdout(io.StringIO()):  # nvecs prints per factor
                res, t = timed(als)
            M = res[0]
            rows.append({"set": label, "method": f"pyttb tucker_als ({init})", "ranks": ranks,
                         "sweeps": res[2]["iters"] + 1, "fit": t,
                         "ser": score(X, M.core.data, M.factor_matrices)})
        del T
    if "tensorly" in anchors:
        import tensorly as tl
        from tensorly.decomposition import tucker

        tl.set_backend("numpy")
        out, t = timed(lambda: tucker(tl.tensor(X.astype(np.float64)), rank=ranks, n_iter_max=iters,
                                      tol=tol, init="svd"))
        rows.append({"set": label, "method": "tensorly tucker (svd)", "ranks": ranks, "sweeps": "≤" + str(iters),
                     "fit": t, "ser": score(X, out[0], out[1])})
    if "numpy" in anchors:
        (core, facs), t = timed(lambda: numpy_st_hosvd(X, ranks))
        rows.append({"set": label, "method": "numpy ST-HOSVD (1 pass)", "ranks": ranks, "sweeps": 0,
                     "fit": t, "ser": score(X, core, facs)})
    for r in rows:
        r["speedup"] = r["fit"] / base
    return rows


def access(X: np.ndarray, ratio: float, sets: dict[str, list[int]], n: int = 10_000) -> list[str]:
    V, L, T, C = X.shape
    F = X.size // ratio
    cols = V * L * C
    r_pca = max(1, int((F - cols) // (T + cols)))
    rng = np.random.default_rng(1)
    idx = tuple(rng.integers(0, s, n) for s in X.shape)
    out = []
    times = {}
    specs: list[tuple[str, dict[str, Any]]] = [("pca", {"model": "pca", "rank": r_pca, "row_modes": [2]})]
    specs += [(f"tucker {label} {ranks}", {"model": "tucker", "ranks": ranks, "max_iter": 2})
              for label, ranks in sets.items()]
    for name, spec in specs:
        m = make_model(spec).fit(X)
        m.decompress_at(idx)  # builds the access cache, as a renderer's first query would

        def once(m: Any = m) -> Any:
            return m.decompress_at(idx)

        best = min(timed(once)[1] for _ in range(5))
        times[name] = best
        ratio_pca = "" if name == "pca" else f"{best / times['pca']:.1f}×"
        label = f"pca r={r_pca}" if name == "pca" else name
        out.append(f"| {label} | {best * 1e3:.2f} | {best / n * 1e6:.3f} | {ratio_pca} |")
        if name != "pca":  # the per-entry core formula Tucker used before its cache

            def formula(m: Any = m) -> Any:
                return tucker_gather(m.core_, m.factors_, idx)

            old = min(timed(formula)[1] for _ in range(5))
            out.append(f"| {label}, per-entry core formula (before) | {old * 1e3:.2f} | "
                       f"{old / n * 1e6:.3f} | {old / times['pca']:.1f}× |")
    return out


def tensor_args(ap: argparse.ArgumentParser, iters: int) -> None:
    """The options of the issue's tensor and run that ``tucker.py`` and ``cp.py`` share:
    its size, the compression ratio, the sweep count and the BLAS threads."""
    ap.add_argument("--views", type=int, default=64)
    ap.add_argument("--lights", type=int, default=64)
    ap.add_argument("--side", type=int, default=64, help="texels = side²")
    ap.add_argument("--ratio", type=float, default=150)
    ap.add_argument("--iters", type=int, default=iters)
    ap.add_argument("--threads", type=int, default=1)


def pinned_btf(args: argparse.Namespace) -> np.ndarray:
    """The machine line, the BLAS pinning line and the tensor of ``tensor_args``' options
    (call it inside ``threadpool_limits(args.threads)``)."""
    print(machine())
    print(f"BLAS threads pinned to {args.threads} for every method")
    return btf(args.views, args.lights, args.side)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    tensor_args(ap, iters=10)
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--anchors", default="pyttb,pyttb-random,tensorly,numpy")
    ap.add_argument("--sets", default="greedy,budget")
    ap.add_argument("--greedy-ranks", default="",
                    help="the greedy ranks, e.g. 64,64,19,3 (skips their HOSVD spectra: minutes on 201 MB)")
    ap.add_argument("--scaling", action="store_true")
    ap.add_argument("--access", action="store_true")
    ap.add_argument("--before", default="", help="tucker.py of another checkout, timed as 'before'")
    args = ap.parse_args(argv)
    anchors = [a for a in args.anchors.split(",") if a]

    with threadpool_limits(limits=args.threads):
        X = pinned_btf(args)
        print(f"tensor {list(X.shape)} float32, {X.nbytes / 1e6:.0f} MB, ratio 1:{args.ratio:g}, "
              f"{args.iters} sweeps max, tol {args.tol:g}\n")
        sets = {}
        if "greedy" in args.sets:
            sets["greedy"] = ([int(r) for r in args.greedy_ranks.split(",")] if args.greedy_ranks
                              else tucker_ranks(X.astype(np.float64), int(X.size / args.ratio)))
        if "budget" in args.sets:
            sets["budget"] = budget_ranks(X.shape, None, 1 / args.ratio)
        print("| ranks | method | sweeps | fit s | SER | anchor ÷ matacq |")
        print("|---|---|---:|---:|---:|---:|")
        for label, ranks in sets.items():
            for r in run(X, ranks, label, args.iters, args.tol, anchors, args.before):
                print(f"| {label} {r['ranks']} (1:{X.size / tucker_floats(X.shape, r['ranks']):.0f}) | "
                      f"{r['method']} | {r['sweeps']} | {r['fit']:.2f} | {r['ser']:.4e} | "
                      f"{r['speedup']:.2f}× |", flush=True)
        if args.scaling:
            print("\n| texels | ranks (budget) | matacq fit s | ÷ 1× |")
            print("|---:|---|---:|---:|")
            parts = [X]
            base = None
            for k in (1, 2, 4):
                while len(parts) < k:
                    parts.append(btf(args.views, args.lights, args.side, seed=len(parts)))
                Xk = np.concatenate(parts, axis=2) if k > 1 else X
                ranks = budget_ranks(Xk.shape, None, 1 / args.ratio)
                spec = {"model": "tucker", "ranks": ranks, "max_iter": args.iters, "tol": args.tol}

                def fit(Xk: np.ndarray = Xk, spec: dict[str, Any] = spec) -> Any:
                    return make_model(spec).fit(Xk)

                _, t = timed(fit)
                base = base or t
                print(f"| {Xk.shape[2]} | {ranks} | {t:.2f} | {t / base:.2f} |", flush=True)
                del Xk
        if args.access:
            print("\n| random access, 10,000 entries (best of 5) | ms | µs/entry | ÷ PCA |")
            print("|---|---:|---:|---:|")
            print("\n".join(access(X, args.ratio, sets)))
        print(f"\nuptime after: {uptime()}")


if __name__ == "__main__":
    main()
