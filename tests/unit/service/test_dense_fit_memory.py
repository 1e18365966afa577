"""The admission estimate of a dense ``pca`` fit bounds what the fit job holds.

A random low-rank + noise ``X[view, light, texel, RGB]`` (36 × 16 × 2500 × 3, 17 MiB in
float32; 10 % of the (view, light, texel) entries unobserved, every fifth view × third
light held out) is written as a dense tensor store. In a process of its own (tracemalloc
counts every thread's allocations; the test session runs deployments in threads), under
a real job context on a fresh SQLite database, the fit job's own data path
(``service.jobs.fits._DenseData``) reads it, builds the fit the registry makes
(``pca`` on its defaults inside EM, three EM iterations: each holds the same arrays),
fits it with the job's callback (held-out error of every iterate, early stopping) and
sums the training and held-out errors. Its peak of traced allocations (numpy reports its
buffers) must be at most what admission counts for it beside the fixed 256 MiB
(``dense_fit``: ``DENSE_JOB_BYTES`` an entry, the model's estimated peak, two packages),
and that count at most 3× the measurement (an upper bound, not a wild one). Measured:
≈ 1.1 × below the estimate at this size (the fixed block work dominates; at 20 000 texels
see bench/README.md, *dense fit memory*).

Not covered: the directional refit that ``report`` runs afterwards
(``fitting.tensor.directional.refit``, ≈ 220 B per entry; not in the admission estimate).
"""

from __future__ import annotations

import multiprocessing
import tracemalloc
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

SHAPE = (36, 16, 2500, 3)


def _write_dense(root: Path) -> Any:
    import zarr

    from acquisition.samples_store import DENSE_FORMAT, DenseTensor

    V, L, T, c = SHAPE
    rng = np.random.default_rng(0)
    g = zarr.open_group(str(root), mode="w").create_group("dense")
    x = (rng.random((V * L * c, 5)) @ rng.random((5, T))).reshape(V, L, c, T).transpose(0, 1, 3, 2)
    m = rng.random((V, L, T)) > 0.1
    X = np.where(m[..., None], x + 0.02 * rng.random(x.shape), 0).astype(np.float32)
    g.create_array("X", data=X, chunks=(V, L, 1024, c))
    g.create_array("mask", data=m, chunks=(V, L, 1024))
    for name, n in (("wo", V), ("wi", L)):
        w = rng.normal(size=(n, T, 3))
        w[..., 2] = np.abs(w[..., 2]) + 0.5
        g.create_array(name, data=(w / np.linalg.norm(w, axis=-1, keepdims=True))
                       .astype(np.float32), chunks=(n, 1024, 3))
    hold = np.zeros((V, L), bool)
    hold[::5, ::3] = True
    g.attrs.update({"format": DENSE_FORMAT, "views": [f"v{i}" for i in range(V)],
                    "lights": [f"l{i}" for i in range(L)], "holdout_pairs": hold.tolist(),
                    "image_ids": np.arange(V * L).reshape(V, L).tolist()})
    return DenseTensor(g)


class _Store:
    """What ``_DenseData`` asks of a samples store: its dense tensor."""

    def __init__(self, dense: Any) -> None:
        self._dense = dense

    def dense(self) -> Any:
        return self._dense


def _measure(tmp: str) -> tuple[int, int, int, float]:
    """(peak traced bytes, admission bytes beside the base, entries, held-out SER)."""
    from fitting import registry
    from service.jobs import JobContext
    from service.jobs.context import WorkerConfig
    from service.jobs.fits import EarlyStopping, _callback, _DenseData
    from service.jobs.resources import MiB, dense_fit
    from storage import jobs as jobrepo
    from storage import migrate
    from storage.db import Database

    url = f"sqlite:///{Path(tmp) / 'matacq.db'}"
    migrate.upgrade(url)
    db = Database(url)
    with db.session() as s:
        job_id = jobrepo.create_job(s, "fit").id
    att = jobrepo.claim(db, job_id, 0, "tcp://w:1")
    assert att == 1
    with db.session() as s:
        job = jobrepo.get_job(s, job_id)
    cfg = WorkerConfig(database_url=url, data_dir=tmp, heartbeat_s=5.0, progress_interval_s=0.0,
                       retry_backoff_s=0.0)
    ctx = JobContext(job, att, cfg, db, "tcp://w:1", threads=1)
    store = _Store(_write_dense(Path(tmp) / "samples.zarr"))
    admitted = dense_fit("pca", {}, SHAPE)[0].memory - 256 * MiB

    tracemalloc.start()
    data = _DenseData(ctx, store, registry.entry("pca"))  # type: ignore[arg-type]
    model = data.make({})
    assert data.wrapped
    model.max_iter = 3
    data.fit(model, _callback(ctx, model, data, EarlyStopping(3)))
    _train, heldout = data.errors(model)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert heldout is not None and heldout["ser"] is not None
    return peak, admitted, int(np.prod(SHAPE)), heldout["ser"]


def test_admission_bounds_a_dense_pca_fit(tmp_path: Path) -> None:
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        peak, admitted, entries, heldout_ser = pool.submit(_measure, str(tmp_path)).result()
    print(f"peak {peak / entries:.2f} B/entry, admitted {admitted / entries:.2f} B/entry")
    assert heldout_ser < 0.2  # a real fit (measured 0.09 after three EM iterations)
    assert peak <= admitted <= 3 * peak, (peak, admitted)
