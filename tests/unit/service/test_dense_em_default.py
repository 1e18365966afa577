"""The default ``pca`` fit of a tensor with gaps runs one EM iteration (``PCA.em_defaults``).

A fit job's held-out entries are whole images: whole columns ``(view, light, ·)`` of the
PCA's texel-row unfolding, missing for every texel, which EM's refills cannot inform. The
tensor of ``test_dense_fit_memory`` (rank 5 + noise, 12 × 8 × 800 × RGB, 10 % of the
(view, light, texel) entries unobserved, every fifth view × third light held out) is fitted
through the job's own data path (``_DenseData``, its callback, early stopping on
``DEFAULT_PATIENCE``) on the registry's defaults, and again with EM's own default of 50
iterations (what the job ran before: early stopping went on while the held-out SER kept
falling by 1e-6, to iteration 10). Measured: held-out SER 0.087092 after one iteration,
0.087084 after eleven (0.01 % apart); training SER 5.8e-5 against 1.7e-5 (both far below
the held-out error: the later iterations fit the training entries' gaps, not the images
the fit never saw).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.unit.service.test_dense_fit_memory import _context, _Store, _write_dense


def test_the_default_pca_em_runs_one_iteration_with_whole_images_held_out(
        tmp_path: Path) -> None:
    from fitting import registry
    from service.jobs.fits import DEFAULT_PATIENCE, EarlyStopping, _callback, _DenseData

    ctx = _context(str(tmp_path))
    store = _Store(_write_dense(tmp_path / "s.zarr", (12, 8, 800, 3)))
    data = _DenseData(ctx, store, registry.entry("pca"))  # type: ignore[arg-type]
    assert data.dense.holdout_mask.any()

    def run(max_iter: int | None) -> tuple[object, EarlyStopping]:
        model = data.make({})
        if max_iter is not None:
            model.max_iter = max_iter
        stopping = EarlyStopping(DEFAULT_PATIENCE)
        data.fit(model, _callback(ctx, model, data, stopping))
        if stopping.keeps_best and stopping.best_arrays is not None:
            model = type(model).from_arrays(dict(stopping.best_arrays), model.get_params())
        return model, stopping

    model, stopping = run(None)
    assert data.wrapped and model.max_iter == 1  # type: ignore[attr-defined]
    assert model.n_iter_ == 1 and len(stopping.curve) == 1  # type: ignore[attr-defined]
    longer, long_stop = run(50)  # EM's own default, as the job ran it before
    assert len(long_stop.curve) > 3
    curve = [p["heldout_ser"] for p in long_stop.curve]
    # the held-out error cannot move: every later iterate within 0.1 % of the first
    assert max(curve) - min(curve) < 1e-3 * curve[0], curve
    train, held = data.errors(model)
    train_long, held_long = data.errors(longer)
    assert held is not None and held_long is not None
    assert held["ser"] == pytest.approx(held_long["ser"], rel=1e-3)
    assert held["ser"] == pytest.approx(curve[0], rel=1e-6)  # the first iterate's, published
    # the training error stays far below the held-out one (the later iterations refine
    # the training entries' gaps: 5.8e-5 against 1.7e-5 measured)
    assert train["ser"] is not None and train_long["ser"] is not None
    assert train["ser"] < 0.01 * held["ser"] and train["ser"] < 10 * train_long["ser"]
