"""Benchmark: matacq's STD against scikit-learn dictionary learning + OMP and per-texel PCA (issue 16).

    .venv/bin/pip install -r bench/requirements-compression.txt
    .venv/bin/python -m bench.std [--size default|issue] [--tensor mixed|btf] [--ratio 50]
        [--iters 10] [--sk-alpha 1] [--threads 1] [--no-scaling] [--before PATH] [--max-signals N]
        [--seed 0] [--configs]

One float32 tensor, views × lights × texels × RGB, compressed to ``1:ratio`` of its float32
bytes by every method, in one process, every BLAS pool pinned to ``--threads``
(threadpoolctl; the pools are printed with ``uptime`` before and after).

**Bytes** (the same count for every method): 4 per float32 value, plus the smallest
unsigned type that holds an atom index (1 byte up to 256 atoms) per stored code.
scikit-learn's codes are stored as STD's are, ``k`` (value, index) pairs per texel;
PCA counts its scores, components and mean row.

**Methods** (signals are texels; an atom spans views × lights × RGB):

- ``std n=… k=…``: one-level STD, K-SVD with ``n`` atoms, ``k`` per texel, ``--iters``
  sweeps, data start — the same ``(n, k)`` as scikit-learn's: the algorithm comparison.
  ``(n, k)``: the most atoms per texel of (4, 2, 1) whose dictionary still has ``k``
  atoms, then the most atoms that fit. ``--max-signals N`` fits this checkout's STD rows
  with ``max_signals=N`` (each level's sweeps on at most ``N`` of its signals, then one
  coding of all), the model's default (None: all) otherwise.
- ``std2 n=n1,n2 k=k,k2``: two-level STD (level-1 atoms split along the views and coded
  over a level-2 dictionary of ``lights × RGB`` atoms), by the rule of :func:`two_level`
  (``n1 = 256``, ``n2 = 64``, the most texel atoms ``k`` of 8, 4, 2, 1 that leaves
  ``k2 ≥ 4``, ``k2 ≤ 16``; picked from a few configurations on the default tensor, seed 0;
  ``--configs`` compares eight around it, :func:`configurations`, on ``--seed``'s tensor).
  Where the cap leaves bytes unused, its package is the smaller (its ratio column says so).
- ``sklearn dict+omp``: ``MiniBatchDictionaryLearning`` (``n`` atoms, ``--iters`` epochs,
  batch 256, ``fit_algorithm="cd"``, ``alpha=--sk-alpha``) then ``sparse_encode`` with OMP
  and ``k`` non-zeros. Its time is dictionary learning plus coding, STD's its ``fit``.
- ``pca``: ``fitting.tensor`` PCA with texels as rows, the largest rank that fits.

The ratio columns are each method's SER ÷ the sklearn row's and fit time ÷ the sklearn
row's (the goal: STD ≤ ⅓ the SER in ≤ 1× the time). ``--before PATH`` also fits the
STD rows with another checkout's ``fitting/tensor/sparse.py`` (e.g. ``git show
f872e5c:fitting/tensor/sparse.py > /tmp/sparse_before.py``, main before the
batch-OMP/K-SVD rewrite). The scaling rows refit at 2×
the texels (``mixed``: a draw of twice the texels, same materials; ``btf``: the tensors
of seeds 0 and 1 side by side) with the 1× configurations (so only the codes grow:
the ratio passes 1:50, e.g. 1:87), and ``fit ÷ 1× texels`` (2: linear).

**Tensors.** ``mixed`` (default): the analytic generator below, built so that sparse
coding has something to win — ``n_materials`` GGX materials (roughness 0.03–0.25: sharp
lobes; each with its own tilted mean normal, so the highlights lie in different
directions; diffuse albedo, F0, tint), each texel a non-negative mix of ``per_texel`` of
them (a Dirichlet draw times a brightness in 0.5–1.5) under one per-texel normal jittered
by ``jitter`` degrees (the highlight moves from texel to texel, so a texel is close to,
not in, the span of its materials). ``btf``: ``bench.btf.make_btf`` (one material per
Voronoi patch, height-field normals and self-shadowing; 24 materials), the Tucker
bench's tensor. Sizes: ``default`` 24 × 24 × 4096 × 3 (28 MB), ``issue`` 64 × 64 × 4096
× 3 (201 MB).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from bench.blas import machine, module_before, uptime
from bench.btf import ggx_lobe, hemisphere, make_btf
from fitting.metrics import ser
from fitting.tensor import make_model
from fitting.tensor.base import TensorModel
from fitting.tensor.budget import index_bytes

Row = dict[str, Any]
SIZES = {"default": (24, 24, 4096), "issue": (64, 64, 4096)}


def mixed_btf(views: int, lights: int, texels: int, n_materials: int = 32, per_texel: int = 3,
              jitter: float = 3.0, seed: int = 0) -> np.ndarray:
    """``X[v, l, t, c] = Σ_m w_tm ρ_m(wi_l, wo_v; n_t)_c · max(n_t·wi_l, 0)`` (float32), see the module doc."""
    rng = np.random.default_rng(seed)
    wo, wi = hemisphere(views, 75.0, 0.0), hemisphere(lights, 75.0, 1.0)
    M = n_materials
    mat = np.random.default_rng(1000 + n_materials)  # the materials do not depend on seed
    kd = mat.uniform(0.02, 0.5, (M, 3))
    rough = np.exp(mat.uniform(np.log(0.03), np.log(0.25), M))
    f0 = mat.uniform(0.02, 0.9, M) ** 2
    tint = mat.uniform(0.5, 1.0, (M, 3))
    tint[mat.random(M) < 0.6] = 1.0
    ks = mat.uniform(0.3, 1.0, M)
    tilt, az = np.radians(mat.uniform(0.0, 25.0, M)), mat.uniform(0.0, 2 * np.pi, M)
    mean_n = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], 1)
    # texels: per_texel distinct materials, weights, one jittered normal
    chosen = np.argsort(rng.random((texels, M)), axis=1)[:, :per_texel]
    weights = rng.dirichlet(np.ones(per_texel), texels) * rng.uniform(0.5, 1.5, (texels, 1))
    n = mean_n[chosen[:, 0]] + np.radians(jitter) * rng.standard_normal((texels, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    hv = wo[:, None, :] + wi[None, :, :]
    hv /= np.linalg.norm(hv, axis=2, keepdims=True)  # (V, L, 3)
    cos_d = np.clip(np.einsum("vlk,lk->vl", hv, wi), 0, 1)
    X = np.zeros((views, lights, texels, 3), np.float32)
    for m in range(M):
        t, slot = np.nonzero(chosen == m)
        if t.size == 0:
            continue
        val, ni = ggx_lobe(n[t], wi, wo, hv, cos_d, kd[m], rough[m], f0[m], ks[m], tint[m])
        X[:, :, t, :] += (val * (ni.T[None, :, :, None] * weights[t, slot][None, None, :, None])).astype(np.float32)
    return X


def tensor(kind: str, views: int, lights: int, texels: int, seed: int = 0) -> np.ndarray:
    if kind == "mixed":
        return mixed_btf(views, lights, texels, seed=seed)
    side = int(round(np.sqrt(texels)))
    if side * side != texels:
        raise SystemExit(f"--tensor btf needs a square texel count, got {texels}")
    return make_btf(views=views, lights=lights, size=side, n_materials=24, seed=seed).X.astype(np.float32)


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def one_level(budget: int, d: int, S: int) -> tuple[int, int]:
    """``(n, k)`` of the one-level rows: the most atoms per texel (4, 2, 1) whose dictionary
    still has at least ``k`` atoms, then the most atoms that fit."""
    n, k = 1, 1
    for k in (4, 2, 1):
        n = (budget - S * k * (4 + 1)) // (4 * d)
        n = min(n, 256)  # one-byte indices
        if n >= k:
            break
    return int(n), k


def two_level(budget: int, V: int, LC: int, S: int) -> tuple[int, int, int, int, int] | None:
    """``(bytes, k, n1, n2, k2)`` of the two-level rows (views split off): ``n1`` texel atoms
    (256, the most with one-byte indices, halved until it fits), ``n2 = 64`` level-2 atoms,
    the most atoms per texel ``k`` of (8, 4, 2, 1) that leaves ``k2 ≥ 4`` level-2 atoms per
    level-1 column, and ``k2`` what fills the rest, at most 16 (batch OMP's cost grows as
    ``k2²``: on the issue's tensor ``k2 = 46`` filled the budget and took 5.8× scikit-learn's
    time for 0.18× its SER), so a large budget may be left partly unused."""
    n2 = min(64, LC)
    for n1 in (256, 128, 64, 32, 16, 8):
        for kb in (8, 4, 2, 1):
            rest = budget - 4 * LC * n2 - S * kb * (4 + index_bytes(n1))
            k2 = min(rest // (V * n1 * (4 + index_bytes(n2))), 16, n2, LC) if rest > 0 else 0
            if kb <= n1 and k2 >= 4:
                size = 4 * LC * n2 + V * n1 * k2 * (4 + index_bytes(n2)) + S * kb * (4 + index_bytes(n1))
                return size, kb, n1, n2, int(k2)
    return None


def configurations(budget: int, V: int, LC: int, S: int) -> list[tuple[int, int, int, int, int]]:
    """The two-level configurations ``--configs`` compares with :func:`two_level`'s choice:
    ``n1`` of (256, 128), ``n2`` of (64, 32), ``k`` of (8, 4), ``k2`` filling the budget
    up to 16 (at least 4), as ``(bytes, k, n1, n2, k2)``."""
    out = []
    for n1 in (256, 128):
        for n2 in (64, 32):
            for kb in (8, 4):
                rest = budget - 4 * LC * n2 - S * kb * (4 + index_bytes(n1))
                k2 = min(rest // (V * n1 * (4 + index_bytes(n2))), 16, n2, LC) if rest > 0 else 0
                if k2 >= 4:
                    size = 4 * LC * n2 + V * n1 * k2 * (4 + index_bytes(n2)) + S * kb * (4 + index_bytes(n1))
                    out.append((size, kb, n1, n2, int(k2)))
    return out


def compare_configurations(X: np.ndarray, ratio: float, iters: int) -> None:
    """``--configs``: SER and fit time of each of :func:`configurations` on ``X`` (the rule's
    choice starred), SER ÷ the rule's."""
    V, L, T, C = X.shape
    budget = int(X.nbytes / ratio)
    rule = two_level(budget, V, L * C, T)
    rows = []
    for size, kb, n1, n2, k2 in configurations(budget, V, L * C, T):
        params = {"n_atoms": n1, "k": kb, "signal_modes": [2], "split_mode": 0, "n_atoms_2": n2, "k_2": k2,
                  "max_iter": iters, "init": "data"}
        row = fit_row(f"std2 n={n1},{n2} k={kb},{k2}" + (" *" if rule == (size, kb, n1, n2, k2) else ""),
                      make_model({"model": "std", **params}), X)
        rows.append(row)
    best = next((r for r in rows if r["method"].endswith("*")), rows[0])
    print("| configuration | bytes | ratio | SER | fit s | SER ÷ rule's |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['method']} | {r['bytes']} | 1:{X.nbytes / r['bytes']:.0f} | {r['ser']:.4e} | {r['fit']:.2f} | "
              f"{r['ser'] / best['ser']:.3f} |", flush=True)


def sklearn_row(Xt: np.ndarray, n: int, k: int, iters: int, alpha: float) -> tuple[np.ndarray, int, float]:
    """scikit-learn's reconstruction (S × d), bytes and time: dictionary learning, then OMP."""
    from sklearn.decomposition import MiniBatchDictionaryLearning, sparse_encode

    def fit() -> np.ndarray:
        dl = MiniBatchDictionaryLearning(n_components=n, alpha=alpha, fit_algorithm="cd", batch_size=256,
                                         max_iter=iters, random_state=0).fit(Xt)
        D = dl.components_
        codes = sparse_encode(Xt, D, algorithm="omp", n_nonzero_coefs=k)
        return np.asarray(codes @ D, np.float32)

    Y, t = timed(fit)
    return Y, 4 * n * Xt.shape[1] + Xt.shape[0] * k * (4 + index_bytes(n)), t


def load_before(path: str) -> type[TensorModel]:
    """``STD`` of another checkout's sparse.py, loaded beside this one (its relative imports
    resolve to this ``fitting.tensor``); the registry keeps this checkout's ``std``."""
    keep = dict(TensorModel._by_name)
    mod = module_before(path, "_sparse_before")
    TensorModel._by_name.clear()
    TensorModel._by_name.update(keep)
    cls: type[TensorModel] = mod.STD
    return cls


def fit_row(label: str, model: TensorModel, X: np.ndarray) -> Row:
    m, t = timed(lambda: model.fit(X))
    return {"method": label, "bytes": m.nbytes, "fit": t, "ser": ser(m.decompress(), X)}


def run(X: np.ndarray, ratio: float, iters: int, alpha: float, before: type[TensorModel] | None,
        config_texels: int | None = None, max_signals: int | None = None) -> list[Row]:
    """The rows on ``X``, every method configured for ``1:ratio`` of a tensor of
    ``config_texels`` texels (default ``X``'s: the scaling rows keep the 1× configuration)."""
    V, L, T, C = X.shape
    d = V * L * C
    Tc = config_texels or T
    budget = int(X.nbytes * Tc / T / ratio)
    rows: list[Row] = []
    Xt = np.ascontiguousarray(X.transpose(2, 0, 1, 3).reshape(T, d))
    n, k = one_level(budget, d, Tc)
    Y, nb, t = sklearn_row(Xt, n, k, iters, alpha)
    rows.append({"method": f"sklearn dict+omp n={n} k={k}", "bytes": nb, "fit": t,
                 "ser": ser(Y.reshape(T, V, L, C).transpose(1, 2, 0, 3), X)})
    del Y
    specs: list[tuple[str, dict[str, Any]]] = [
        (f"std n={n} k={k}", {"n_atoms": n, "k": k, "signal_modes": [2], "max_iter": iters, "init": "data"})]
    two = two_level(budget, V, L * C, Tc)
    if two is not None:
        _, kb, n1, n2, k2 = two
        specs.append((f"std2 n={n1},{n2} k={kb},{k2}", {"n_atoms": n1, "k": kb, "signal_modes": [2], "split_mode": 0,
                                                       "n_atoms_2": n2, "k_2": k2, "max_iter": iters, "init": "data"}))
    for label, params in specs:
        mine = params if max_signals is None else {**params, "max_signals": max_signals}
        rows.append(fit_row(label, make_model({"model": "std", **mine}), X))
        if before is not None:
            rows.append(fit_row(label + " (before)", before(**params), X))
    r = max(1, (budget // 4 - d) // (Tc + d))
    rows.append(fit_row(f"pca r={r}", make_model({"model": "pca", "rank": int(r), "row_modes": [2]}), X))
    base = rows[0]
    for row in rows:
        row["ser_ratio"] = row["ser"] / base["ser"]
        row["time_ratio"] = row["fit"] / base["fit"]
    return rows


def print_rows(rows: list[Row], nbytes: int, texels: int, first: list[Row] | None = None) -> None:
    at1 = {r["method"]: r["fit"] for r in first or []}
    for r in rows:
        scale = f"{r['fit'] / at1[r['method']]:.2f}" if r["method"] in at1 else ""
        print(f"| {texels} | {r['method']} | {r['bytes']} | 1:{nbytes / r['bytes']:.0f} | {r['ser']:.4e} | "
              f"{r['fit']:.2f} | {r['ser_ratio']:.3f} | {r['time_ratio']:.2f} | {scale} |", flush=True)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", choices=sorted(SIZES), default="default")
    ap.add_argument("--tensor", choices=("mixed", "btf"), default="mixed")
    ap.add_argument("--ratio", type=float, default=50)
    ap.add_argument("--iters", type=int, default=10, help="K-SVD sweeps per level = scikit-learn epochs")
    ap.add_argument("--sk-alpha", type=float, default=1.0,
                    help="scikit-learn's sparsity penalty while learning (its default)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-scaling", action="store_true")
    ap.add_argument("--before", default="", help="sparse.py of another checkout, timed as 'before'")
    ap.add_argument("--seed", type=int, default=0, help="the tensor's draw (mixed: the texels' mixes and normals)")
    ap.add_argument("--configs", action="store_true",
                    help="compare two-level configurations around two_level's choice instead of the methods")
    ap.add_argument("--max-signals", type=int, default=None,
                    help="STD's max_signals for this checkout's STD rows (K-SVD on at most that many texels)")
    args = ap.parse_args(argv)
    before = load_before(args.before) if args.before else None
    import sklearn.decomposition  # noqa: F401 (loaded before the pools are pinned and listed: its OpenMP too)
    V, L, T = SIZES[args.size]
    with threadpool_limits(limits=args.threads):
        print(machine())
        print(f"BLAS threads pinned to {args.threads} for every method")
        X = tensor(args.tensor, V, L, T, seed=args.seed)
        print(f"tensor {args.tensor} seed {args.seed} {list(X.shape)} float32, {X.nbytes / 1e6:.0f} MB, "
              f"ratio 1:{args.ratio:g}, {args.iters} sweeps / epochs\n")
        if args.configs:
            compare_configurations(X, args.ratio, args.iters)
            print(f"\nuptime after: {uptime()}")
            return
        print("| texels | method | bytes | ratio | SER | fit s | SER ÷ sklearn | time ÷ sklearn | fit ÷ 1× texels |")
        print("|---:|---|---:|---:|---:|---:|---:|---:|---:|")
        first = run(X, args.ratio, args.iters, args.sk_alpha, before, max_signals=args.max_signals)
        print_rows(first, X.nbytes, T)
        if not args.no_scaling:
            del X
            X2 = (tensor("mixed", V, L, 2 * T, seed=1) if args.tensor == "mixed" else  # btf: two draws side by side
                  np.concatenate([tensor("btf", V, L, T), tensor("btf", V, L, T, seed=1)], axis=2))
            print_rows(run(X2, args.ratio, args.iters, args.sk_alpha, None, config_texels=T,
                           max_signals=args.max_signals), X2.nbytes, 2 * T, first)
        print(f"\nuptime after: {uptime()}")


if __name__ == "__main__":
    main()
