"""Peak memory of a pca fit on a dense tensor, as the fit job runs it (bench/README.md,
*dense fit memory*).

    PYTHONPATH=. .venv/bin/python bench/dense_memory.py [VxLxTxC] [EM iterations]

Writes a random low-rank + noise ``X[view, light, texel, RGB]`` (10 % of the (view,
light, texel) entries unobserved, every fifth view × third light held out) as a dense
tensor store, then, under tracemalloc (numpy reports its buffers), reads it and builds
the masks as ``service.jobs.fits._DenseData`` does, fits ``pca`` on its defaults inside EM
(``registry.make_dense``; EM's iterations cut to the given count: every iteration holds
the same arrays) and evaluates the training and held-out errors. Prints the peak bytes
per tensor entry beside the job's admission estimate (``dense_fit`` without its fixed
256 MiB).
"""

from __future__ import annotations

import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import zarr


def build(root: Path, shape: tuple[int, int, int, int], seed: int = 0) -> zarr.Group:
    from acquisition.samples_store import DENSE_FORMAT

    V, L, T, c = shape
    rng = np.random.default_rng(seed)
    g = zarr.open_group(str(root), mode="w").create_group("dense")
    step = 4096
    X = g.create_array("X", shape=shape, chunks=(V, L, step, c), dtype=np.float32)
    M = g.create_array("mask", shape=(V, L, T), chunks=(V, L, step), dtype=np.bool_)
    wo = g.create_array("wo", shape=(V, T, 3), chunks=(V, step, 3), dtype=np.float32)
    wi = g.create_array("wi", shape=(L, T, 3), chunks=(L, step, 3), dtype=np.float32)
    a, b = rng.random((V * L * c, 5)), rng.random((5, T))
    for lo in range(0, T, step):
        hi = min(T, lo + step)
        x = (a @ b[:, lo:hi]).reshape(V, L, c, hi - lo).transpose(0, 1, 3, 2)
        x = x + 0.02 * rng.random(x.shape)
        m = rng.random((V, L, hi - lo)) > 0.1
        X[:, :, lo:hi] = np.where(m[..., None], x, 0).astype(np.float32)
        M[:, :, lo:hi] = m
        for arr, n in ((wo, V), (wi, L)):
            w = rng.normal(size=(n, hi - lo, 3))
            w[..., 2] = np.abs(w[..., 2]) + 0.5
            arr[:, lo:hi] = (w / np.linalg.norm(w, axis=-1, keepdims=True)).astype(np.float32)
    hold = np.zeros((V, L), bool)
    hold[::5, ::3] = True
    g.attrs.update({"format": DENSE_FORMAT, "views": [f"v{i}" for i in range(V)],
                    "lights": [f"l{i}" for i in range(L)], "holdout_pairs": hold.tolist(),
                    "image_ids": np.arange(V * L).reshape(V, L).tolist()})
    return g


def measure(shape: tuple[int, int, int, int], em_iter: int) -> dict[str, float]:
    """Peak traced bytes of reading, fitting and scoring; the estimate; seconds."""
    from acquisition.samples_store import DenseTensor
    from fitting import registry
    from fitting.metrics import Sums
    from service.jobs.fits import DENSE_EVAL_ENTRIES
    from service.jobs.resources import dense_fit

    with tempfile.TemporaryDirectory() as tmp:
        d = DenseTensor(build(Path(tmp) / "s.zarr", shape))
        est = registry.estimate("pca", {}, shape)
        assert est is not None
        tracemalloc.start()
        t0 = time.perf_counter()
        X, mask = d.read()
        hold3 = d.holdout_mask[:, :, None] & mask
        mask &= ~hold3
        model, wrapped = registry.make_dense("pca", {}, complete=False)
        assert wrapped
        model.max_iter = em_iter
        model.fit(X, mask=np.broadcast_to(mask[..., None], X.shape))
        for sel in (mask, hold3):  # the job's error passes (fits._DenseData._entries)
            sums = Sums()
            step = max(1, DENSE_EVAL_ENTRIES // (shape[0] * shape[1] * shape[3]))
            for t0_ in range(0, shape[2], step):
                v, li, t = np.nonzero(sel[:, :, t0_:t0_ + step])
                idx = (v[:, None], li[:, None], t[:, None] + t0_, np.arange(shape[3])[None])
                sums.add(model.decompress_at(idx), X[v, li, t + t0_])
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        E = int(np.prod(shape))
        return {"entries": E, "peak_per_entry": peak / E,
                "estimate_per_entry": (dense_fit("pca", {}, shape)[0].memory - (256 << 20)) / E,
                "seconds": time.perf_counter() - t0}


def main() -> None:
    shape = tuple(int(s) for s in (sys.argv[1] if len(sys.argv) > 1 else "36x16x20000x3")
                  .split("x"))
    em_iter = int(sys.argv[2]) if len(sys.argv) > 2 else 2
    assert len(shape) == 4
    r = measure(shape, em_iter)
    print(f"pca in EM ({em_iter} iterations) on {'×'.join(map(str, shape))} "
          f"({r['entries']} entries): peak {r['peak_per_entry']:.2f} B/entry, "
          f"estimate {r['estimate_per_entry']:.2f} B/entry, {r['seconds']:.1f} s")


if __name__ == "__main__":
    main()
