"""Benchmark: BLAS threads on this machine — the same work at 1 and at 2 BLAS threads.

    .venv/bin/python -m bench.blas [--n 1024] [--repeat 3] [--tucker 64,64,256,3]

Rows: ``eigh`` of an ``n × n`` symmetric matrix, and a Tucker fit (HOOI, every mode
truncated, float32 data) of a BTF-like tensor, each timed (best and median of
``repeat``) with threadpoolctl limiting every loaded BLAS/OpenMP pool to 1 and then to 2
threads, in the same process, alternating. The ratio is time(2 threads) / time(1 thread):
above 1, the second thread costs more than it gives (OpenBLAS threads that spin-wait for
a core another process holds). This is why workers and fits pin BLAS to the threads they
are given (``service.jobs.worker.pin_threads``; README, ``MATACQ_DASK_THREADS_PER_WORKER``).

The output starts with :func:`machine` (``uptime``, the BLAS pools threadpoolctl sees,
``OPENBLAS_CORETYPE``/``OPENBLAS_L2_SIZE`` as the machine sets them: never changed here).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import time
from collections.abc import Callable
from types import ModuleType
from typing import Any

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

#: environment the BLAS build reads at load time; printed, never set
BLAS_ENV = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
            "MKL_NUM_THREADS")


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        load = os.getloadavg() if hasattr(os, "getloadavg") else ()
        return f"load average: {', '.join(f'{x:.2f}' for x in load)}"


def machine() -> str:
    """What a benchmark's numbers depend on: load, cores, BLAS pools and their environment."""
    lines = [f"uptime: {uptime()}", f"cpus: {os.cpu_count()} (usable "
             f"{len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else '?'})"]
    lines.append("env: " + ", ".join(f"{k}={os.environ.get(k, '(unset)')}" for k in BLAS_ENV))
    for p in threadpool_info():
        lines.append(f"pool: {p.get('user_api')}/{p.get('internal_api')} {p.get('version')} "
                     f"arch={p.get('architecture', '-')} threads={p.get('num_threads')} "
                     f"{os.path.basename(str(p.get('filepath')))}")
    return "\n".join(lines)


def module_before(path: str, name: str) -> ModuleType:
    """Another checkout's ``fitting/tensor`` module at ``path``, loaded beside this one as
    ``fitting.tensor.<name>`` (its relative imports resolve to this ``fitting.tensor``): the
    "before" rows of the benchmarks' ``--before``."""
    spec = importlib.util.spec_from_file_location(f"fitting.tensor.{name}", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def time_at(fn: Callable[[], Any], threads: int) -> float:
    with threadpool_limits(limits=threads):
        t = time.perf_counter()
        fn()
        return time.perf_counter() - t


def compare(name: str, fn: Callable[[], Any], repeat: int) -> str:
    """``repeat`` runs at 1 and 2 threads, alternating (the load drifts alike for both)."""
    fn()  # warm up: page in, load libraries
    t1, t2 = [], []
    for _ in range(repeat):
        t1.append(time_at(fn, 1))
        t2.append(time_at(fn, 2))
    return (f"| {name} | {min(t1):.3f} | {statistics.median(t1):.3f} | {min(t2):.3f} | "
            f"{statistics.median(t2):.3f} | {statistics.median(t2) / statistics.median(t1):.2f}× |")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--tucker", default="64,64,256,3", help="views,lights,texels,rgb ('' skips)")
    args = ap.parse_args(argv)

    print(machine())
    rng = np.random.default_rng(0)
    A = rng.standard_normal((args.n, args.n))
    S = A @ A.T
    print("\n| work | 1 thread best s | median s | 2 threads best s | median s | 2 threads ÷ 1 |")
    print("|---|---:|---:|---:|---:|---:|")
    print(compare(f"numpy eigh {args.n}²", lambda: np.linalg.eigh(S), args.repeat), flush=True)
    if args.tucker:
        from bench.btf import make_btf
        from fitting.tensor import Tucker

        V, L, T, C = (int(s) for s in args.tucker.split(","))
        side = int(round(T ** 0.5))
        X = make_btf(views=V, lights=L, size=side, n_materials=12, seed=0).X[..., :C].astype(np.float32)
        ranks: list[int | None] = [max(1, V // 4), max(1, L // 4), max(1, side * side // 16), C]
        model = Tucker(ranks=ranks, max_iter=5, tol=0.0)
        print(compare(f"Tucker {list(X.shape)} ranks {ranks}, 5 sweeps", lambda: model.fit(X),
                      args.repeat), flush=True)
    print(f"\nuptime after: {uptime()}")


if __name__ == "__main__":
    main()
