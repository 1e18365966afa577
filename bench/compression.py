"""Compression and completion benchmark for fitting.tensor (issue 7). Prints tables.

    .venv/bin/pip install -r bench/requirements-compression.txt
    .venv/bin/python -m bench.compression --size small

For every method at compressed sizes near 1:50, 1:150 and 1:400 of the float32
tensor: SER, RMS, fit time, whole-tensor decompression time and random-access
time per entry (10,000 random entries). Sizes count float32 values and
smallest-type indices. Baselines (tensorly ``tucker``/``parafac``, pyttb
``tucker_als``/``cp_als``, scikit-learn dictionary learning + OMP) run in the
same process at the same ranks / bytes; their random access uses the same
numpy gather formula on their factors. Then the structured-mask completion
comparison (60 % of whole (view, light) images missing; every pair at θ ≥ 60°
missing), SER on the missing entries.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bench.btf import SIZES, make_btf
from fitting.metrics import rms, ser
from fitting.tensor import make_model
from fitting.tensor.cp import cp_gather, cp_to_tensor
from fitting.tensor.ops import unfold
from fitting.tensor.tucker import tucker_gather, tucker_to_tensor

RATIOS = (50, 150, 400)
N_RANDOM = 10_000


def tucker_ranks(X: np.ndarray, budget_floats: int) -> list[int]:
    """Greedy per-mode ranks: add the rank with the largest HOSVD energy gain per float."""
    spectra = [np.sort(np.linalg.eigvalsh(unfold(X, n) @ unfold(X, n).T))[::-1] for n in range(X.ndim)]
    r = [1] * X.ndim

    def size(rr: list[int]) -> int:
        return int(np.prod(rr)) + sum(s * q for s, q in zip(X.shape, rr, strict=True))

    while True:
        best, best_gain = None, 0.0
        for n in range(X.ndim):
            if r[n] >= X.shape[n]:
                continue
            cand = r.copy()
            cand[n] += 1
            cost = size(cand) - size(r)
            if size(cand) > budget_floats:
                continue
            gain = spectra[n][r[n]] / cost
            if gain > best_gain:
                best, best_gain = n, gain
        if best is None:
            return r
        r[best] += 1


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


Row = dict[str, Any]


def measure(name: str, X: np.ndarray, nbytes: int, fit: float, full: Callable[[], np.ndarray],
            at: Callable[[tuple[np.ndarray, ...]], np.ndarray], idx: tuple[np.ndarray, ...]) -> Row:
    Y, t_full = timed(full)
    best = min(timed(lambda: at(idx))[1] for _ in range(3))
    assert np.allclose(at(idx), Y[idx], atol=1e-4 * float(np.abs(Y).max()))
    return {"method": name, "bytes": nbytes, "ratio": X.size * 4 / nbytes, "ser": ser(Y, X), "rms": rms(Y, X),
            "fit": fit, "full": t_full, "access": best / len(idx[0])}


def ours(spec: dict[str, Any], X: np.ndarray, idx: tuple[np.ndarray, ...], label: str) -> Row:
    model, t = timed(lambda: make_model(spec).fit(X))
    return measure(label, X, model.nbytes, t, model.decompress, model.decompress_at, idx)


def run_compression(X: np.ndarray, ratio: int, idx: tuple[np.ndarray, ...], baselines: bool) -> list[Row]:
    V, L, T, C = X.shape
    budget = X.size * 4 // ratio
    F = budget // 4
    rows: list[Row] = []
    # PCA, texels as rows (the classic BTF layout)
    cols = V * L * C
    r_pca = max(1, (F - cols) // (T + cols))
    rows.append(ours({"model": "pca", "rank": int(r_pca), "row_modes": [2]}, X, idx, f"pca r={r_pca}"))
    # Tucker
    ranks = tucker_ranks(X, F)
    rows.append(ours({"model": "tucker", "ranks": ranks, "max_iter": 10, "tol": 1e-6}, X, idx, f"tucker {ranks}"))
    # CP
    R = max(1, F // (V + L + T + C + 1))
    rows.append(ours({"model": "cp", "rank": int(R), "max_iter": 25, "tol": 1e-7}, X, idx, f"cp R={R}"))
    rows.append(ours({"model": "cp", "rank": int(R), "max_iter": 25, "tol": 1e-7, "line_search": True}, X, idx,
                     f"cp+ls R={R}"))
    # CTA / K-CTA along texels
    for name, k, n in (("cta", 1, 8), ("kcta", 2, 8)):
        cfg = None
        for q in range(1, V + 1):
            for rt in range(1, 17):
                size = n * (q * q * rt * C + (V + L) * q + C * C) + T * k * rt + T * k // 4
                if size <= F:
                    if cfg is None or q * q * rt > cfg[0] * cfg[0] * cfg[1]:
                        cfg = (q, rt)
        if cfg is None:
            continue
        q, rt = cfg
        spec: dict[str, Any] = {"model": name, "n_clusters": n, "mode": 2, "ranks": [q, q, rt, C], "max_iter": 4,
                                "tucker_iter": 3}
        if name == "kcta":
            spec["k"] = k
        rows.append(ours(spec, X, idx, f"{name} n={n} k={k} r=[{q},{q},{rt},{C}]"))
    # STD, one level (signals = texels, atoms over (view, light, rgb)) and two levels (split views)
    d = V * L * C
    k1, n1 = 1, 1
    for k1 in (4, 2, 1):
        n1 = (budget - T * k1 * 5) // (4 * d)
        if n1 >= k1:
            break
    if n1 >= 1:
        rows.append(ours({"model": "std", "n_atoms": int(n1), "k": k1, "signal_modes": [2], "max_iter": 5,
                          "init": "svd"}, X, idx, f"std n={n1} k={k1}"))
    best = None  # two levels: the configuration that fills the budget, most signal atoms first
    for kb in (1, 2, 4, 8):
        for n1b in (8, 16, 32, 64):
            for n2 in (8, 16, 32, 48):
                for k2 in (1, 2, 4, 8):
                    size = 4 * L * C * n2 + V * n1b * k2 * 5 + T * kb * 5
                    if kb <= n1b and k2 <= n2 and size <= budget and (best is None or size > best[0]):
                        best = (size, kb, n1b, n2, k2)
    if best is not None:
        _, kb, n1b, n2, k2 = best
        rows.append(ours({"model": "std", "n_atoms": n1b, "k": kb, "signal_modes": [2], "split_mode": 0,
                          "n_atoms_2": n2, "k_2": k2, "max_iter": 5, "init": "svd"}, X, idx,
                         f"std2 n={n1b},{n2} k={kb},{k2}"))
    if baselines:
        rows += run_baselines(X, ranks, int(R), int(n1), k1, idx)
    return rows


def run_baselines(X: np.ndarray, ranks: list[int], R: int, n1: int, k1: int,
                  idx: tuple[np.ndarray, ...]) -> list[Row]:
    import pyttb as ttb
    import tensorly as tl
    from sklearn.decomposition import MiniBatchDictionaryLearning
    from tensorly.decomposition import parafac, tucker

    rows: list[Row] = []
    nb = lambda arrs: sum(int(np.asarray(a).size) * 4 for a in arrs)  # noqa: E731
    (core, facs), t = timed(lambda: tucker(tl.tensor(X), rank=ranks, n_iter_max=10, tol=1e-6, init="svd"))
    core, facs = np.asarray(core, np.float32), [np.asarray(U, np.float32) for U in facs]
    rows.append(measure("tensorly tucker", X, nb([core, *facs]), t, lambda: tucker_to_tensor(core, facs),
                        lambda i: tucker_gather(core, facs, i), idx))
    (w, cf), t = timed(lambda: parafac(tl.tensor(X), rank=R, n_iter_max=25, tol=1e-7, init="svd"))
    w, cf = np.asarray(w, np.float32), [np.asarray(U, np.float32) for U in cf]
    rows.append(measure("tensorly parafac", X, nb([w, *cf]), t, lambda: cp_to_tensor(w, cf),
                        lambda i: cp_gather(w, cf, i), idx))
    T = ttb.tensor(X)
    res, t = timed(lambda: ttb.tucker_als(T, list(ranks), maxiters=10, stoptol=1e-6, printitn=0))
    M = res[0]
    core = np.asarray(M.core.data, np.float32)
    facs = [np.asarray(U, np.float32) for U in M.factor_matrices]
    rows.append(measure("pyttb tucker_als", X, nb([core, *facs]), t, lambda: tucker_to_tensor(core, facs),
                        lambda i: tucker_gather(core, facs, i), idx))
    res, t = timed(lambda: ttb.cp_als(T, R, maxiters=25, stoptol=1e-7, printitn=0))
    K = res[0]
    w = np.asarray(K.weights, np.float32)
    cf = [np.asarray(U, np.float32) for U in K.factor_matrices]
    rows.append(measure(f"pyttb cp_als ({res[2]['iters']} it)" if isinstance(res[2], dict) and "iters" in res[2]
                        else "pyttb cp_als", X, nb([w, *cf]), t, lambda: cp_to_tensor(w, cf),
                        lambda i: cp_gather(w, cf, i), idx))
    # scikit-learn dictionary learning + OMP, same layout and bytes as one-level STD
    if n1 < 1:
        return rows
    V, L, Tn, C = X.shape
    Y = X.transpose(0, 1, 3, 2).reshape(V * L * C, Tn)

    def sk() -> tuple[np.ndarray, np.ndarray]:
        dl = MiniBatchDictionaryLearning(n_components=n1, transform_algorithm="omp",
                                         transform_n_nonzero_coefs=k1, fit_algorithm="cd", batch_size=256,
                                         max_iter=5, random_state=0)
        codes = dl.fit(Y.T).transform(Y.T)  # signals are texels
        return dl.components_.astype(np.float32), codes.astype(np.float32)

    (D, codes), t = timed(sk)
    nbytes = D.size * 4 + Tn * k1 * 5
    full = lambda: (codes @ D).T.reshape(V, L, C, Tn).transpose(0, 1, 3, 2)  # noqa: E731
    top = np.argsort(-np.abs(codes), axis=1)[:, :k1]
    vals = np.take_along_axis(codes, top, axis=1)

    def at(i: tuple[np.ndarray, ...]) -> np.ndarray:
        r = (i[0] * L + i[1]) * C + i[3]
        return np.einsum("nk,nk->n", D.T[r[:, None], top[i[2]]], vals[i[2]])

    rows.append(measure("sklearn dict+omp", X, nbytes, t, full, at, idx))
    return rows


#: ssf-complete's parameters, chosen on a tensor of generator seed 3 (components 2–6,
#: lambda_angular 1e-3–1e-1, lambda_spatial 0–1e-1, knots 16–32 along θh)
SSF_COMPLETE = {"components": 4, "lambda_angular": 1e-2, "lambda_spatial": 1e-2, "max_iter": 30}


def run_completion(size: str, seed: int, only: list[str] | None = None) -> list[tuple[str, str, float, float]]:
    import tensorly as tl
    from tensorly.decomposition import parafac, tucker

    b = make_btf(**SIZES[size], seed=seed + 1)
    X = b.X
    V, L, T, C = X.shape
    rng = np.random.default_rng(seed)
    images = rng.random((V, L)) >= 0.6
    cos60 = np.cos(np.radians(60))
    grazing = (b.wo[:, 2] > cos60)[:, None] & (b.wi[:, 2] > cos60)[None, :]
    wo_local, wi_local = b.local_directions()  # per-texel frames, as DenseTensor.directions()
    out = []
    ranks = [6, 6, 16, 3]
    for mask_name, pair in (("60% images", images), ("grazing>=60", grazing)):
        M = np.broadcast_to(pair[:, :, None, None], X.shape).copy()
        miss = ~M
        cands: list[tuple[str, Callable[[], np.ndarray]]] = [
            ("slice mean", lambda M=M: make_model({"model": "em-tucker", "inner_params": {"ranks": ranks},
                                                    "max_iter": 0, "fill_modes": [2, 3]}).fit(X, M).decompress()),
            ("halrtc", lambda M=M: make_model({"model": "halrtc", "max_iter": 150, "tol": 1e-5}).fit(X, M).decompress()),
            ("em-tucker", lambda M=M: make_model({"model": "em-tucker", "inner_params": {"ranks": ranks},
                                                   "max_iter": 40, "fill_modes": [2, 3]}).fit(X, M).decompress()),
            ("wtucker", lambda M=M: make_model({"model": "wtucker", "ranks": ranks, "max_iter": 20}).fit(X, M).decompress()),
            ("wcp", lambda M=M: make_model({"model": "wcp", "rank": 16, "max_iter": 30, "n_init": 1}).fit(X, M).decompress()),
            ("halfdiff", lambda M=M: make_model({"model": "halfdiff", "wo": b.wo.tolist(), "wi": b.wi.tolist(),
                                                  "rank": 12, "knots": [16, 10], "smoothness": 1e-3,
                                                  "max_iter": 40}).fit(X, M).decompress()),
            # SSF parameters tuned on generator seed 3 (this table uses seed + 1 = 1)
            ("ssf-complete", lambda M=M: make_model({"model": "ssf-complete", "wo": wo_local, "wi": wi_local,
                                                      **SSF_COMPLETE}).fit(X, M).decompress()),
            ("tensorly masked tucker", lambda M=M: np.asarray(tl.tucker_to_tensor(
                tucker(tl.tensor(X * M), rank=ranks, mask=tl.tensor(M.astype(float)), n_iter_max=40, init="random",
                       random_state=0)))),
            ("tensorly masked parafac", lambda M=M: np.asarray(tl.cp_to_tensor(
                parafac(tl.tensor(X * M), rank=16, mask=tl.tensor(M.astype(float)), n_iter_max=40, init="random",
                        random_state=0)))),
        ]
        for name, fn in cands:
            if only and name not in only:
                continue
            Y, t = timed(fn)
            out.append((mask_name, name, ser(Y[miss], X[miss]), t))
            print(f"  {mask_name:12s} {name:24s} SER(missing) {out[-1][2]:.3f}  {t:6.1f} s", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", choices=sorted(SIZES), default="small")
    ap.add_argument("--completion-size", choices=sorted(SIZES), default="small")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-baselines", action="store_true")
    ap.add_argument("--skip-completion", action="store_true")
    ap.add_argument("--completion-only", action="store_true", help="only the structured-mask completion")
    ap.add_argument("--methods", nargs="*", help="completion methods to run (default: all)")
    args = ap.parse_args()
    if args.completion_only:
        print("### structured-mask completion (SER on the missing entries)\n")
        run_completion(args.completion_size, args.seed, args.methods)
        return
    b = make_btf(**SIZES[args.size], seed=args.seed)
    X = b.X
    print(f"BTF-like tensor {X.shape} ({X.size * 4 / 1e6:.1f} MB as float32), seed {args.seed}")
    rng = np.random.default_rng(123)
    idx = tuple(rng.integers(0, s, N_RANDOM) for s in X.shape)
    for ratio in RATIOS:
        print(f"\n### target 1:{ratio}\n")
        print("| method | bytes | ratio | SER | RMS | fit s | decompress s | access µs/entry |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        for r in run_compression(X, ratio, idx, not args.no_baselines):
            print(f"| {r['method']} | {r['bytes']} | 1:{r['ratio']:.0f} | {r['ser']:.4f} | {r['rms']:.4f} | "
                  f"{r['fit']:.2f} | {r['full']:.3f} | {r['access'] * 1e6:.2f} |", flush=True)
    if not args.skip_completion:
        print("\n### structured-mask completion (SER on the missing entries)\n")
        run_completion(args.completion_size, args.seed, args.methods)


if __name__ == "__main__":
    main()
