"""``ssf-complete``: SSF completion from per-texel local directions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fitting.metrics import ser
from fitting.tensor import load_model, make_model, model_spec

from ._synth import grazing_mask, local_frame_brdf

PARAMS = {"components": 4, "lambda_angular": 1e-2, "max_iter": 30}


@pytest.fixture(scope="module")
def data() -> tuple[np.ndarray, ...]:
    return local_frame_brdf(10, 10, 40, 0)


def _missing_ser(spec: dict, X: np.ndarray, M: np.ndarray) -> float:
    Y = make_model(spec).fit(X, M).decompress()
    return ser(Y[~M], X[~M])


def test_grazing_completion_beats_low_rank(data: tuple[np.ndarray, ...]) -> None:
    # every (view, light) pair with θo or θi ≥ 60° (plane frame) is missing, so each
    # texel's local grazing configurations are unseen. Measured SER on the missing
    # entries (seeds 0, 1, 2): ssf-complete 0.014, 0.012, 0.013; em-tucker 1.95, 1.55,
    # 1.69; halfdiff (one global frame) 60, 33, 87.
    X, wo, wi, wo_l, wi_l = data
    M = grazing_mask(wo, wi, X.shape)
    ours = _missing_ser({"model": "ssf-complete", "wo": wo_l, "wi": wi_l, **PARAMS}, X, M)
    em = _missing_ser({"model": "em-tucker", "inner_params": {"ranks": [4, 4, 3, 3]}}, X, M)
    assert ours < 0.05
    assert ours < 0.5 * em


def test_global_frame_directions_are_broadcast(data: tuple[np.ndarray, ...]) -> None:
    X, wo, wi, _, _ = data
    a = make_model({"model": "ssf-complete", "wo": wo, "wi": wi, "components": 2, "max_iter": 3}).fit(X)
    b = make_model({"model": "ssf-complete", "wo": np.repeat(wo[:, None], X.shape[2], 1),
                    "wi": np.repeat(wi[:, None], X.shape[2], 1), "components": 2, "max_iter": 3}).fit(X)
    np.testing.assert_array_equal(a.decompress(), b.decompress())


def test_decompress_at_and_round_trip(data: tuple[np.ndarray, ...]) -> None:
    X, wo, wi, wo_l, wi_l = data
    M = grazing_mask(wo, wi, X.shape)
    model = make_model({"model": "ssf-complete", "wo": wo_l.tolist(), "wi": wi_l.tolist(),
                        "components": 3, "max_iter": 5}).fit(X, M)
    full = model.decompress()
    rng = np.random.default_rng(0)
    idx = tuple(rng.integers(0, s, 500) for s in X.shape)
    np.testing.assert_allclose(model.decompress_at(idx), full[idx], rtol=0, atol=1e-6 * float(np.abs(full).max()))
    # JSON spec without the (large) directions: the arrays carry them
    spec = json.loads(json.dumps({**model_spec(model), "wo": None, "wi": None}))
    again = load_model({k: v.copy() for k, v in model.to_arrays().items()}, spec)
    np.testing.assert_array_equal(again.decompress(), full)
    np.testing.assert_array_equal(again.decompress_at(idx), model.decompress_at(idx))
    # the material only: coefficients T × C × 3 and factors C × (24 + 12 + 12), float32
    assert model.nbytes == 4 * (X.shape[2] * 3 * 3 + 3 * 48)


def test_bad_input_is_refused(data: tuple[np.ndarray, ...]) -> None:
    X, wo, wi, _, _ = data
    with pytest.raises(ValueError, match="directions"):
        make_model({"model": "ssf-complete"}).fit(X)
    with pytest.raises(ValueError, match="wo must be"):
        make_model({"model": "ssf-complete", "wo": wo[:3], "wi": wi}).fit(X)
    with pytest.raises(ValueError, match="texels, 3"):
        make_model({"model": "ssf-complete", "wo": wo, "wi": wi}).fit(X[..., :2])
