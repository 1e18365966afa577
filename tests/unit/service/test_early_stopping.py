"""The fit job's early stopping: counts held-out evaluations of keepable iterates only,
stops after ``patience`` without a new best, keeps the best iterate's arrays."""

from __future__ import annotations

import pytest

from service.jobs import JobInputError
from service.jobs.fits import DEFAULT_PATIENCE, EarlyStopping, _patience


def feed(stop: EarlyStopping, errors: list[float], iterate: bool = True) -> list[bool]:
    return [stop.update(i, e, (lambda i=i: {"it": i}) if iterate else None)
            for i, e in enumerate(errors, len(stop.curve) + 1)]


def test_stops_after_patience_and_keeps_the_best() -> None:
    stop = EarlyStopping(patience=2)
    assert feed(stop, [1.0, 0.5, 0.6, 0.4, 0.45, 0.5]) == [False] * 5 + [True]
    assert stop.best_iteration == 4 and stop.best_ser == 0.4 and stop.best_arrays == {"it": 4}
    assert stop.keeps_best and stop.stopped_at == 6
    rep = stop.report()
    assert rep["stopped_early"] and rep["best_heldout_ser"] == 0.4
    assert [p["heldout_ser"] for p in rep["curve"]] == [1.0, 0.5, 0.6, 0.4, 0.45, 0.5]


def test_grid_values_are_recorded_but_neither_kept_nor_counted() -> None:
    stop = EarlyStopping(patience=1)
    assert feed(stop, [0.1, 0.9, 0.9], iterate=False) == [False] * 3
    assert stop.best_iteration is None and not stop.keeps_best
    assert feed(stop, [0.5, 0.4]) == [False, False]
    assert stop.best_iteration == 5 and not stop.keeps_best  # the last is the best
    assert [p["iterate"] for p in stop.report()["curve"]] == [False] * 3 + [True] * 2


def test_patience_zero_never_stops_nor_restores() -> None:
    stop = EarlyStopping(patience=0)
    assert not any(feed(stop, [0.1, 0.2, 0.3, 0.4]))
    assert not stop.keeps_best and stop.report()["best_iteration"] is None
    assert len(stop.report()["curve"]) == 4


def test_patience_from_the_job_params() -> None:
    assert _patience({}) == DEFAULT_PATIENCE
    assert _patience({"early_stopping": {"patience": 0}}) == 0
    for bad in (-1, 1.5, True, "3"):
        with pytest.raises(JobInputError, match="patience"):
            _patience({"early_stopping": {"patience": bad}})


def test_the_state_survives_a_restart_through_the_checkpoint() -> None:
    """A fit resumed from its checkpoint judges the next iterates as an uninterrupted one:
    the same decisions, the same best iterate."""
    import numpy as np

    errors = [1.0, 0.5, 0.6, 0.4, 0.45, 0.5, 0.55]
    whole = EarlyStopping(patience=3)
    whole_stops = [whole.update(i, e, lambda i=i: {"x": np.full(3, i)})
                   for i, e in enumerate(errors, 1)]
    first = EarlyStopping(patience=3)
    for i, e in enumerate(errors[:4], 1):
        first.update(i, e, lambda i=i: {"x": np.full(3, i)})
    saved = {"model_state": np.zeros(2), **first.to_checkpoint()}
    again = EarlyStopping(patience=3)
    again.restore(saved)
    assert EarlyStopping.model_part(saved).keys() == {"model_state"}
    rest = [again.update(i, e, lambda i=i: {"x": np.full(3, i)})
            for i, e in enumerate(errors[4:], 5)]
    assert rest == whole_stops[4:]
    assert again.report() == whole.report()
    assert again.best_arrays is not None and whole.best_arrays is not None
    assert np.array_equal(again.best_arrays["x"], whole.best_arrays["x"])


def test_an_overfitting_dense_fit_stops_early_and_keeps_its_best_iterate() -> None:
    """Weighted CP at rank 8 on a noisy rank-2 tensor, half observed: the held-out error
    of its iterates (from the ``snapshot`` every iteration passes) bottoms out after a
    couple of sweeps and then rises as the extra components fit the noise. Early
    stopping ends the fit and the best iterate, rebuilt from its snapshot, has the
    curve's best held-out SER and is closer to the noiseless truth on the entries the fit
    never saw than the last iterate of the same fit run to its end (measured: held-out
    SER 0.019 at sweep 1, stop at 4; run on, 0.032 after 60 sweeps)."""
    import numpy as np

    from fitting.metrics import ser
    from fitting.tensor import WeightedCP
    from tests.unit.fitting.tensor._synth import low_rank_cp

    shape = (8, 8, 24, 3)
    truth = low_rank_cp(shape, 2, 0)
    rng = np.random.default_rng(1)
    X = truth + 0.1 * float(np.std(truth)) * rng.standard_normal(shape)
    observed = rng.random(shape) < 0.5
    held = observed & (rng.random(shape) < 0.25)
    idx = np.nonzero(held)

    def run(patience: int) -> tuple[WeightedCP, EarlyStopping]:
        model = WeightedCP(rank=8, max_iter=60, tol=0.0, n_init=1, seed=0)
        stop = EarlyStopping(patience)

        def callback(it: int, info: dict[str, object]) -> bool:
            snapshot = info["snapshot"]
            assert callable(snapshot)
            state = WeightedCP.from_arrays(snapshot(), model.get_params())
            return stop.update(it, ser(state.decompress_at(idx), X[idx]), snapshot)

        model.fit(X, observed & ~held, callback=callback)
        return model, stop

    _, stopped = run(3)
    rep = stopped.report()
    assert rep["stopped_early"] and rep["stopped_at"] is not None and rep["stopped_at"] < 59
    assert rep["restored_best"] and stopped.best_arrays is not None
    best = WeightedCP.from_arrays(dict(stopped.best_arrays), WeightedCP(rank=8).get_params())
    best_ser = ser(best.decompress_at(idx), X[idx])
    curve = [p["heldout_ser"] for p in rep["curve"]]
    assert best_ser == pytest.approx(min(curve), rel=1e-9) and rep["best_heldout_ser"] == min(curve)
    whole, ran_on = run(0)
    assert best.nbytes == whole.nbytes  # cast to float32 as a finished fit stores its state
    assert not ran_on.report()["stopped_early"] and len(ran_on.curve) == 60
    last_ser = ser(whole.decompress_at(idx), X[idx])
    assert best_ser < 0.8 * last_ser, (best_ser, last_ser)
    # against the noiseless truth on the unseen entries: the kept iterate is the better one
    assert ser(best.decompress_at(idx), truth[idx]) < 0.8 * ser(whole.decompress_at(idx), truth[idx])
