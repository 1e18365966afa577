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
158 B an entry against 255 admitted, the directional refit's capped working set
dominating at this size (the fit alone: 19.1 against 45.2; at 20 000 texels 11.3
against 12.6: bench/README.md, *dense fit memory*).

Then the directional refit ``report`` runs afterwards (``fitting.tensor.directional.refit``:
its tables on at most ``MAX_REFIT_ENTRIES`` entries, every texel's coefficients in chunks),
which admission counts as the larger of it and the model's fit (``refit_peak_bytes``).
"""

from __future__ import annotations

import multiprocessing
import tracemalloc
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest

SHAPE = (36, 16, 2500, 3)


def _write_dense(root: Path, shape: tuple[int, int, int, int] = SHAPE) -> Any:
    import zarr

    from acquisition.samples_store import DENSE_FORMAT, DenseTensor

    V, L, T, c = shape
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


def _context(tmp: str) -> Any:
    """A running fit job's context on a fresh SQLite database."""
    from storage import migrate
    from storage.db import Database
    from tests.support.jobctx import running_ctx

    url = f"sqlite:///{Path(tmp) / 'matacq.db'}"
    migrate.upgrade(url)
    return running_ctx(Database(url), url, Path(tmp), heartbeat_s=5.0, kind="fit")


def _measure(tmp: str) -> tuple[int, int, int, float]:
    """(peak traced bytes, admission bytes beside the base, entries, held-out SER)."""
    from fitting import registry
    from service.jobs.fits import EarlyStopping, _callback, _DenseData
    from service.jobs.resources import MiB, dense_fit

    ctx = _context(tmp)
    store = _Store(_write_dense(Path(tmp) / "samples.zarr"))
    admitted = dense_fit("pca", {}, SHAPE)[0].memory - 256 * MiB

    tracemalloc.start()
    data = _DenseData(ctx, store, registry.entry("pca"))  # type: ignore[arg-type]
    model = data.make({})
    assert data.wrapped
    model.max_iter = 3
    data.fit(model, _callback(ctx, model, data, EarlyStopping(3)))
    _train, heldout = data.errors(model)
    directional = data._directional(model, heldout)  # what the viewer draws, as report() runs it
    assert "error" not in directional, directional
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


def _report(tmp: str) -> tuple[Any, Any]:
    """The job's report of a small pca fit, and the same errors from the whole
    reconstruction and boolean-mask copies (how the job computed them before)."""
    from fitting import registry
    from fitting.metrics import per_group_errors, rms, ser
    from service.jobs.fits import EarlyStopping, _callback, _DenseData

    ctx = _context(tmp)
    store = _Store(_write_dense(Path(tmp) / "small.zarr", (6, 5, 300, 3)))
    data = _DenseData(ctx, store, registry.entry("pca"))  # type: ignore[arg-type]
    model = data.make({})
    model.max_iter = 3
    data.fit(model, _callback(ctx, model, data, EarlyStopping(3)))
    train, heldout, facts = data.report(model, [], None)
    X, Xh = data.X, model.decompress()
    hold, fitted = np.array(data.hold), np.array(data.train)
    image = np.broadcast_to(data.dense.image_ids[:, :, None, None], X.shape)
    whole = {"train": {"ser": ser(Xh[fitted], X[fitted]), "rms": rms(Xh[fitted], X[fitted])},
             "heldout": {"ser": ser(Xh[hold], X[hold]), "rms": rms(Xh[hold], X[hold]),
                         "entries": int(hold.sum()),
                         "per_image": per_group_errors(Xh[hold][:, None], X[hold][:, None],
                                                       image[hold])}}
    assert "error" not in facts["directional"], facts["directional"]
    return {"train": train, "heldout": heldout}, whole


def test_the_report_sums_the_same_errors_slab_by_slab(tmp_path: Path) -> None:
    """The job's errors, summed over slabs of texels, equal those of the whole
    reconstruction to 1e-6 relative (float64 sums in another order, over float32 values
    that decompress_at and decompress round differently: measured 9e-9)."""
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        got, want = pool.submit(_report, str(tmp_path)).result()
    assert got["train"] == pytest.approx(want["train"], rel=1e-6)
    per, per_want = got["heldout"].pop("per_image"), want["heldout"].pop("per_image")
    assert got["heldout"].pop("interpolated")["ser"] > 0  # the directional material's
    assert got["heldout"] == pytest.approx(want["heldout"], rel=1e-6)
    groups, groups_want = per.pop("groups"), per_want.pop("groups")
    assert per == pytest.approx(per_want, rel=1e-6)
    assert [g["group"] for g in groups] == [g["group"] for g in groups_want]
    for g, w in zip(groups, groups_want, strict=True):
        assert g == pytest.approx(w, rel=1e-6)
