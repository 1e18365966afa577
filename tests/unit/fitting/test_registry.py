"""The model registry's contract, for every registered model of both families: one
vocabulary (``max_iter``, ``n_iter_``, ``NotFittedError``, ``from_arrays(arrays, params)``,
``check_params``), what each consumes and needs, and how a bad request is refused."""

from __future__ import annotations

import json
import threading
from functools import partial
from typing import Any

import numpy as np
import pytest

from fitting import registry
from fitting.base import InvalidParams, NotFittedError
from fitting.samples import Samples
from fitting.ssf import kernels
from fitting.tensor import REGISTRY as TENSOR_MODELS
from tests.unit.fitting.ssf import synthetic as sy
from tests.unit.fitting.tensor.test_interface import SMALL as SMALL_DENSE
from tests.unit.fitting.tensor.test_interface import _data

#: small, fast parameters for every model of the samples
SMALL_SAMPLES: dict[str, dict[str, Any]] = {
    "ssf": {"components": 2, "knots": [8, 5, 5, 6], "max_iter": 3, "landmarks": 8},
    "microfacet": {"roughness_grid": 6, "max_iter": 3},
}
#: models without an iterative fit (one SVD)
ONE_SHOT = {"pca"}


@pytest.fixture(scope="module")
def samples() -> tuple[Samples, Samples, int]:
    rng = np.random.default_rng(3)
    scene = sy.make_scene((sy.PLASTIC, sy.METAL), 4, 2, rng)  # 16 texels
    light, cam = sy.images(rng, 16)
    cap = sy.capture(scene, light, cam, rng, visible=0.8, noise=0.02)
    train, test = sy.split_images(cap, np.arange(0, 16, 4))
    return train.samples, test.samples, scene.n_texels


def test_every_model_is_registered_once_with_what_it_consumes() -> None:
    assert set(registry.model_names()) == {*TENSOR_MODELS, "ssf", "microfacet"}
    assert set(SMALL_SAMPLES) == {n for n, e in registry.MODELS.items() if e.consumes == "samples"}
    assert set(SMALL_DENSE) == {n for n, e in registry.MODELS.items() if e.consumes == "dense"}
    needs = {n for n, e in registry.MODELS.items() if "directions" in e.needs}
    assert needs == {"halfdiff", "ssf-complete"}
    assert [n for n, e in registry.MODELS.items() if e.chunked] == ["ssf"]


@pytest.mark.parametrize("name", registry.model_names())
def test_one_vocabulary(name: str) -> None:
    e = registry.entry(name)
    assert ("max_iter" in e.params) != (name in ONE_SHOT), e.params
    assert "n_iter" not in e.params
    model = registry.make_model(name, {})
    model.check_params()
    json.dumps(model.get_params())  # plain data (a job's parameter record)
    with pytest.raises(NotFittedError):
        model.nbytes  # noqa: B018
    with pytest.raises(NotFittedError):
        model.to_arrays()


@pytest.mark.parametrize("name", sorted(SMALL_SAMPLES))
def test_models_of_the_samples_round_trip(name: str, samples: tuple[Samples, Samples, int]
                                          ) -> None:
    train, test, n_texels = samples
    with pytest.raises(NotFittedError):
        registry.make_model(name, SMALL_SAMPLES[name]).predict(test.texel, test.wi, test.wo)
    calls: list[int] = []
    model = registry.make_model(name, SMALL_SAMPLES[name]).fit(
        train, n_texels=n_texels, callback=lambda it, info: calls.append(it), eval_set=test,
        backend="numpy", threads=1)
    assert calls and isinstance(model.n_iter_, int) and 0 <= model.n_iter_ <= len(calls)
    params = json.loads(json.dumps(registry.stored_params(model)))
    again = registry.load_model(name, model.to_arrays(), params)
    np.testing.assert_array_equal(again.predict(test.texel, test.wi, test.wo),
                                  model.predict(test.texel, test.wi, test.wo))
    assert again.nbytes == model.nbytes and again.get_params() == model.get_params()


@pytest.mark.parametrize("name", sorted(SMALL_DENSE))
def test_dense_models_round_trip_through_the_registry(name: str) -> None:
    X = _data()
    model = registry.make_model(name, SMALL_DENSE[name])
    mask = np.random.default_rng(2).random(X.shape) > 0.3 if model.handles_missing else None
    model.fit(X, mask)
    assert isinstance(model.n_iter_, int) and model.n_iter_ >= (name not in ONE_SHOT)
    params = json.loads(json.dumps(registry.stored_params(model)))
    again = registry.load_model(name, model.to_arrays(), params)
    np.testing.assert_array_equal(again.decompress(), model.decompress())


def test_unknown_model_and_parameters_are_refused_with_the_valid_ones() -> None:
    with pytest.raises(registry.UnknownModel, match="known: .*microfacet") as exc:
        registry.check_params("nope", {})
    assert exc.value.param == "model"
    with pytest.raises(InvalidParams, match="valid parameters: .*roughness_range") as bad:
        registry.check_params("microfacet", {"roughnes_range": [0.1, 1]})
    assert bad.value.param == "roughnes_range"
    with pytest.raises(InvalidParams, match="valid parameters: .*components") as bad:
        registry.check_params("ssf", {"rank": 3})
    assert bad.value.param == "rank"


@pytest.mark.parametrize(("name", "params", "param"), [
    ("microfacet", {"roughness_range": [1.0, 0.1]}, "roughness_range"),
    ("microfacet", {"roughness_range": "rough"}, "roughness_range"),
    ("microfacet", {"roughness_grid": 2}, "roughness_grid"),
    ("microfacet", {"max_reflectance": -1}, "max_reflectance"),
    ("microfacet", {"residual_components": 2, "residual_params": {"max_iter": -1}},
     "residual_params"),
    ("ssf", {"components": 0}, "components"),
    ("ssf", {"lambda_spatial": -1.0}, "lambda_spatial"),
    ("tucker", {"dtype": "int8"}, "dtype"),
    ("em", {"inner": "nope"}, "inner"),
    ("em", {"inner": "pca", "inner_params": {"bogus": 1}}, "inner_params"),
])
def test_each_models_own_validation_runs_before_a_fit(name: str, params: dict[str, Any],
                                                      param: str) -> None:
    with pytest.raises(InvalidParams, match=param) as exc:
        registry.check_params(name, params)
    assert exc.value.param == param


def test_the_job_defaults_are_the_registrys() -> None:
    ssf = registry.make_model("ssf", {"components": 3})
    assert ssf.components == 3 and ssf.lambda_spatial == registry.SSF_DEFAULTS["lambda_spatial"]
    assert registry.entry("ssf").param_defaults()["lambda_angular"] == 0.1
    # a capture's texels have tangents: the φh axis is on unless the request turns it off
    assert ssf.anisotropic and len(ssf._axes()) == 4
    iso = registry.make_model("ssf", {"anisotropic": False, "knots": [8, 5, 5]})
    assert len(iso._axes()) == 3
    with pytest.raises(InvalidParams, match="anisotropic=false takes 3"):
        registry.check_params("ssf", {"knots": [8, 5, 5]})


def test_a_compression_model_with_gaps_is_wrapped_in_em_and_fits() -> None:
    """std through EM used to fail: 'STD' object has no attribute '_decoded'."""
    X = _data()
    mask = np.random.default_rng(2).random(X.shape) > 0.3
    model, wrapped = registry.make_dense("std", SMALL_DENSE["std"], complete=False)
    assert wrapped and model.name == "em"
    model.fit(X, mask)
    full = model.decompress()
    assert np.isfinite(full).all()
    err = np.linalg.norm((full - X)[mask]) / np.linalg.norm(X[mask])
    assert err < 0.5
    again = registry.load_model("em", model.to_arrays(), registry.stored_params(model))
    np.testing.assert_array_equal(again.decompress(), full)
    same, wrapped = registry.make_dense("std", SMALL_DENSE["std"], complete=True)
    assert not wrapped and same.name == "std"


def test_directions_reach_the_models_that_need_them() -> None:
    V, L, T = 3, 4, 5
    rng = np.random.default_rng(0)
    wo, wi = (rng.normal(size=(n, T, 3)) for n in (V, L))
    hd, _ = registry.make_dense("halfdiff", {}, complete=True, directions=(wo, wi))
    np.testing.assert_allclose(hd.wo, wo.mean(axis=1))  # one frame for the whole sample
    sc, _ = registry.make_dense("ssf-complete", {}, complete=True, directions=(wo, wi))
    assert sc.wo is wo and "wo" not in registry.stored_params(sc)  # kept among the arrays
    given, _ = registry.make_dense("halfdiff", {"wo": [[0, 0, 1]] * V, "wi": [[0, 0, 1]] * L},
                                   complete=True, directions=(wo, wi))
    assert given.wo == [[0, 0, 1]] * V


def test_kernel_backend_is_per_context_not_per_process() -> None:
    """Two fits on two threads of one worker each keep the backend they were given."""
    default = kernels.get_backend()
    barrier = threading.Barrier(2)
    seen: dict[str, str] = {}

    def run(backend: str) -> None:
        with kernels.execution(backend, 1):
            barrier.wait()
            seen[backend] = kernels.get_backend()
            barrier.wait()

    threads = [threading.Thread(target=run, args=(b,)) for b in kernels.available_backends()]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert seen == {b: b for b in kernels.available_backends()}
    assert kernels.get_backend() == default


def test_every_chunk_function_carries_the_fits_backend(samples: tuple[Samples, Samples, int]
                                                       ) -> None:
    """A mapper that runs each pass on a thread of its own (as a Dask worker does, with
    none of the driver's context) still runs it on the fit's backend and threads."""
    train, test, n_texels = samples
    got: list[Any] = []

    def elsewhere(fn: Any, chunks: Any) -> list[Any]:
        assert isinstance(fn, partial) and fn.func == kernels.Execution("numpy", 1)
        out: list[Any] = []
        for c in chunks:
            t = threading.Thread(target=lambda c=c: out.append(fn(c)))
            t.start()
            t.join()
        got.append(len(chunks))
        return out

    params = {**SMALL_SAMPLES["ssf"], "chunk_size": 200}
    ref = registry.make_model("ssf", params).fit(train, n_texels=n_texels, backend="numpy",
                                                 threads=1)
    out = registry.make_model("ssf", params).fit(train, n_texels=n_texels, backend="numpy",
                                                 threads=1, map_chunks=elsewhere)
    assert got
    np.testing.assert_array_equal(out.predict(test.texel, test.wi, test.wo),
                                  ref.predict(test.texel, test.wi, test.wo))
