"""The estimator contract, for every model in the registry."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from fitting.tensor import REGISTRY, load_model, make_model, model_spec

from ._synth import hemisphere, low_rank_tucker

SHAPE = (6, 5, 10, 3)  # views, lights, texels, channels
WO = hemisphere(SHAPE[0], 70.0, 0).tolist()
WI = hemisphere(SHAPE[1], 70.0, 1).tolist()
# per-texel local directions (V × T × 3, L × T × 3) for ssf-complete: jittered copies
_jit = [np.asarray(w)[:, None, :] + 0.05 * np.random.default_rng(k).standard_normal((len(w), SHAPE[2], 3))
        for k, w in ((4, WO), (5, WI))]
WO_T, WI_T = ((w / np.linalg.norm(w, axis=2, keepdims=True)).tolist() for w in _jit)

#: small, fast parameters for every registered model
SMALL: dict[str, dict[str, Any]] = {
    "pca": {"rank": 3, "row_modes": [2]},
    "tucker": {"ranks": [3, 3, 4, 2]},
    "cp": {"rank": 4, "max_iter": 30},
    "cta": {"n_clusters": 3, "mode": 2, "ranks": [2, 2, 2, 2]},
    "kcta": {"n_clusters": 3, "k": 2, "mode": 2, "ranks": [2, 2, 2, 2]},
    "std": {"n_atoms": 8, "k": 3, "signal_modes": [2], "split_mode": 0, "n_atoms_2": 6, "k_2": 2, "max_iter": 3},
    "wcp": {"rank": 3, "max_iter": 10, "n_init": 2},
    "wtucker": {"ranks": [2, 2, 3, 2], "max_iter": 5},
    "halrtc": {"max_iter": 30},
    "em": {"inner": "pca", "inner_params": {"rank": 2, "row_modes": [2]}, "max_iter": 5},
    "em-tucker": {"inner_params": {"ranks": [2, 2, 3, 2]}, "max_iter": 5},
    "em-cp": {"inner_params": {"rank": 3, "max_iter": 5}, "max_iter": 5},
    "halfdiff": {"wo": WO, "wi": WI, "rank": 3, "knots": [6, 5], "max_iter": 5},
    "ssf-complete": {"wo": WO_T, "wi": WI_T, "components": 2, "knots": [6, 4, 4], "max_iter": 5},
}


def _data() -> np.ndarray:
    X = low_rank_tucker(SHAPE, (3, 3, 4, 2), 0)
    return X + 0.05 * np.random.default_rng(1).standard_normal(SHAPE)


def _fit(name: str, X: np.ndarray, dtype: str = "float32") -> Any:
    model = make_model({"model": name, **SMALL[name], "dtype": dtype})
    mask = None
    if model.handles_missing:
        mask = np.random.default_rng(2).random(X.shape) > 0.3
    return model.fit(X, mask)


def test_every_registered_model_is_covered() -> None:
    assert set(SMALL) == set(REGISTRY)


@pytest.mark.parametrize("name", sorted(SMALL))
def test_decompress_at_equals_decompress(name: str) -> None:
    # tolerance: float32 evaluation in a different summation order, 1e-5 of the data range
    X = _data()
    model = _fit(name, X)
    full = model.decompress()
    assert full.shape == X.shape
    rng = np.random.default_rng(3)
    idx = tuple(rng.integers(0, s, 200) for s in X.shape)
    tol = 1e-5 * float(np.abs(full).max())
    np.testing.assert_allclose(model.decompress_at(idx), full[idx], rtol=0, atol=tol)
    arr = np.stack(idx, axis=1)
    np.testing.assert_allclose(model.decompress_at(arr), full[idx], rtol=0, atol=tol)
    grid = np.ix_(range(2), range(3), range(4), range(3))
    np.testing.assert_allclose(model.decompress_at(grid), full[grid], rtol=0, atol=tol)


@pytest.mark.parametrize("name", sorted(SMALL))
def test_c_and_f_order_agree(name: str) -> None:
    X = _data()
    a = _fit(name, X).decompress()
    b = _fit(name, np.asfortranarray(X)).decompress()
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-6 * float(np.abs(a).max()))


@pytest.mark.parametrize("name", sorted(SMALL))
def test_serialisation_round_trip(name: str) -> None:
    X = _data()
    model = _fit(name, X)
    spec = json.loads(json.dumps(model_spec(model)))  # JSON-able parameters
    arrays = {k: v.copy() for k, v in model.to_arrays().items()}
    again = load_model(arrays, spec)
    np.testing.assert_array_equal(again.decompress(), model.decompress())
    assert again.nbytes == model.nbytes


@pytest.mark.parametrize("name", ["tucker", "cp", "pca", "std", "kcta"])
def test_float16_halves_the_float_bytes(name: str) -> None:
    X = _data()
    m32, m16 = _fit(name, X, "float32"), _fit(name, X, "float16")
    floats32 = sum(a.nbytes for k, a in m32.to_arrays().items() if a.dtype == np.float32)
    ints = m32.nbytes - floats32
    assert m16.nbytes == ints + floats32 // 2
    # float16 storage error stays at the float16 quantisation level (2^-11 relative)
    d = np.abs(m16.decompress().astype(np.float64) - m32.decompress()).max()
    assert d < 5e-3 * float(np.abs(m32.decompress()).max())


@pytest.mark.parametrize("name", ["tucker", "cp", "wcp", "wtucker", "halrtc", "em-tucker", "cta", "kcta", "std", "halfdiff", "ssf-complete"])
def test_callback_can_stop(name: str) -> None:
    calls: list[tuple[int, dict[str, Any]]] = []

    def cb(it: int, info: dict[str, Any]) -> bool:
        calls.append((it, info))
        return True

    X = _data()
    model = make_model({"model": name, **SMALL[name]})
    mask = np.random.default_rng(2).random(X.shape) > 0.3 if model.handles_missing else None
    model.fit(X, mask, callback=cb)
    assert len(calls) == 1 and "error" in calls[0][1]


def test_bad_input_is_refused() -> None:
    X = _data()
    with pytest.raises(ValueError, match="unknown model"):
        make_model({"model": "nope"})
    with pytest.raises(ValueError, match="bad parameters"):
        make_model({"model": "tucker", "rank": 3})
    with pytest.raises(ValueError, match="completion model"):
        make_model({"model": "tucker"}).fit(X, mask=X > 0)
    with pytest.raises(ValueError, match="dtype"):
        make_model({"model": "tucker", "dtype": "int8"}).fit(X)
    model = make_model({"model": "tucker", "ranks": 2}).fit(X)
    with pytest.raises(IndexError):
        model.decompress_at((np.array([6]), np.array([0]), np.array([0]), np.array([0])))


#: models whose fit ends on the state of its last callback (wcp keeps the best of its
#: starts, which need not be the last; pca fits in one step and a two-level std's
#: iterates are no STD yet: neither passes a snapshot)
ENDS_ON_LAST_ITERATE = ["cp", "cta", "em", "em-cp", "em-tucker", "halfdiff", "halrtc", "kcta",
                        "ssf-complete", "tucker", "wtucker"]


@pytest.mark.parametrize("name", [*ENDS_ON_LAST_ITERATE, "wcp", "pca", "std"])
def test_every_iterate_offers_a_snapshot(name: str) -> None:
    """``info["snapshot"]`` of each iteration rebuilds (``from_arrays``) a model of the
    same class in the storage dtype; the last one is the fitted model where the fit ends
    on its last iterate (the published best iterate of early stopping is such a
    snapshot)."""
    snaps: list[dict[str, np.ndarray]] = []

    def cb(it: int, info: dict[str, Any]) -> bool:
        if "snapshot" in info:
            snaps.append(info["snapshot"]())
        return False

    X = _data()
    model = make_model({"model": name, **SMALL[name]})
    mask = np.random.default_rng(2).random(X.shape) > 0.3 if model.handles_missing else None
    model.fit(X, mask, callback=cb)
    if name in ("pca", "std"):
        assert snaps == []
        return
    assert snaps
    for arrays in snaps:
        state = type(model).from_arrays(arrays, model.get_params())
        assert state.nbytes == model.nbytes
        assert all(a.dtype != np.float64 for a in arrays.values())  # float32 as stored
    if name in ENDS_ON_LAST_ITERATE:
        last = type(model).from_arrays(snaps[-1], model.get_params())
        np.testing.assert_array_equal(last.decompress(), model.decompress())
