"""Budgets and estimates of the dense models against measurement.

Each model is fitted on its defaults (the budget ``ratio``; iteration counts cut where a
model is slow, which changes neither its arrays nor its largest temporaries) to a small
(views, lights, texels, RGB) tensor, complete and with 20 % of its (view, light, texel)
entries missing (a compression model then runs inside EM, as ``make_dense`` builds it):

- the package (``nbytes`` of ``to_arrays()``) is within 1 % of the estimate (they count
  the same arrays: the estimate is exact up to the rounding of the shape);
- the peak memory ``fit`` allocates (tracemalloc: numpy reports its buffers) is below the
  estimate, and the estimate at most 6× the measurement (an upper bound, not a wild one);
- a fit with derived ranks reaches its budget ``ratio × entries × 4 B``: its package is
  within [0.7, 1.0] of it (plus 64 B: the shape and list counts) for the models whose ranks grow finely (pca, tucker, wtucker, cp,
  wcp, std, cta and kcta along texels), within [0.3, 1.0] for those with one coarse knob (halfdiff,
  ssf-complete: one component costs ``P`` or ``3T`` floats).
"""

from __future__ import annotations

import multiprocessing
import tracemalloc
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
import pytest

from fitting import registry
from fitting.tensor import REGISTRY, Tucker
from fitting.tensor.budget import DEFAULT_RATIO, grow_ranks

SHAPE = (6, 5, 240, 3)
FAST: dict[str, dict[str, Any]] = {  # fewer iterations: the same arrays, sooner
    "wcp": {"max_iter": 3, "n_init": 1},
    "wtucker": {"max_iter": 3},
    "kcta": {"max_iter": 2, "mode": 2},
    "cta": {"mode": 2},  # clustering the texels, as CTA is meant to
    "halrtc": {"max_iter": 20},
    "ssf-complete": {"max_iter": 3},
    "em": {"max_iter": 5}, "em-tucker": {"max_iter": 5}, "em-cp": {"max_iter": 5},
}
FINE = {"pca", "tucker", "wtucker", "cp", "wcp", "std", "cta", "kcta", "em", "em-tucker",
        "em-cp"}


def _data() -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(0)
    V, L, T, _ = SHAPE
    # a smooth low-rank-ish reflectance-like tensor plus noise, float32 as a capture's
    base = np.einsum("v,l,t,c->vltc", rng.random(V) + 0.5, rng.random(L) + 0.5,
                     rng.random(T) + 0.2, np.array([0.8, 0.6, 0.4]))
    X = (base + 0.05 * rng.random(SHAPE)).astype(np.float32)
    mask = rng.random(SHAPE[:3]) > 0.2

    def dirs(n: int) -> np.ndarray:
        w = rng.normal(size=(n, T, 3))
        w[..., 2] = np.abs(w[..., 2]) + 0.5
        return (w / np.linalg.norm(w, axis=-1, keepdims=True)).astype(np.float32)

    return X, mask, (dirs(V), dirs(L))


def _measure(name: str, complete: bool) -> tuple[Any, int, int]:
    """(estimate, peak, package bytes) of one fit, measured in a process of its own:
    tracemalloc counts every thread's allocations, and the test session runs deployments
    (uvicorn, the job runner, Dask) in threads of this process."""
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(_measure_here, name, complete).result()


def _measure_here(name: str, complete: bool) -> tuple[Any, int, int]:
    X, mask, directions = _data()
    params = FAST.get(name, {})
    est = registry.estimate(name, params, SHAPE, complete=complete)
    model, wrapped = registry.make_dense(name, params, complete=complete, directions=directions)
    if wrapped:
        model.max_iter = 3  # EM refits its inner model each sweep: three show its peak
    M = None if complete else np.broadcast_to(mask[..., None], SHAPE)
    if name == "ssf-complete":  # numba compiles on the first fit: not the model's memory
        registry.make_dense(name, params, complete=True, directions=directions)[0].fit(X)
    tracemalloc.start()
    try:
        model.fit(X, mask=M)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    package = sum(a.nbytes for a in model.to_arrays().values())
    return est, peak, package


@pytest.mark.parametrize("complete", [True, False], ids=["complete", "gaps"])
@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_estimate_bounds_the_fit(name: str, complete: bool) -> None:
    est, peak, package = _measure(name, complete)
    assert est is not None
    assert abs(package - est.package_bytes) <= 0.01 * package, (package, est)
    assert peak < est.peak_bytes <= 6 * peak, (name, peak, est)
    if name == "halrtc":  # no budget: it stores the completed tensor
        return
    budget = DEFAULT_RATIO * np.prod(SHAPE) * 4
    material = package - (4 * 3 * (SHAPE[0] + SHAPE[1]) * SHAPE[2]
                          if name == "ssf-complete" else 0)  # the directions are geometry
    lo = 0.7 if name in FINE else 0.3
    assert lo * budget <= material <= budget + 64, (name, material / budget, est.basis)


def test_explicit_ranks_win_over_the_budget() -> None:
    X, _, _ = _data()
    m = Tucker(ranks=[2, 2, 3, 1]).fit(X)
    assert [U.shape[1] for U in m.factors_] == [2, 2, 3, 1]
    full = Tucker(ranks=None, ratio=None)  # no budget: every mode full, as before
    assert full.estimate(SHAPE).package_bytes > 4 * np.prod(SHAPE)
    assert registry.estimate("pca", {"rank": 7}, SHAPE, complete=True).basis.startswith("rank 7")


def test_real_capture_defaults_fit_and_full_ranks_do_not() -> None:
    """The shapes of issue #14: a 256² dome capture's 695 k texels, 8 views × 8 lights."""
    shape = (8, 8, 695_000, 3)
    full = registry.estimate("tucker", {"ratio": None}, shape, complete=True)
    assert full is not None and full.peak_bytes > 3 << 40  # np.eye(texels) alone: 3.9 TB
    dflt = registry.estimate("tucker", {}, shape, complete=True)
    assert dflt is not None and dflt.peak_bytes < 8 << 30
    assert dflt.package_bytes <= DEFAULT_RATIO * np.prod(shape) * 4
    cta = registry.estimate("cta", {}, shape, complete=True)
    assert cta is not None and cta.package_bytes <= DEFAULT_RATIO * np.prod(shape) * 4


def test_grow_ranks_fills_the_budget_mode_by_mode() -> None:
    shape = (8, 8, 1000, 3)

    def cost(r: list[int]) -> float:
        return sum(s * x for s, x in zip(shape, r, strict=True)) + float(np.prod(r))

    r = grow_ranks([8, 8, 192, 3], cost, 12_000)
    assert cost(r) <= 12_000
    assert all(cost([x + (i == n) for i, x in enumerate(r)]) > 12_000 or r[n] == c
               for n, c in enumerate([8, 8, 192, 3]))  # no mode can grow any more
    assert grow_ranks([8, 8], lambda r: 1e9, 10) == [1, 1]  # the smallest model


def test_ratio_is_validated_and_shown_with_its_range() -> None:
    with pytest.raises(registry.InvalidParams) as e:
        registry.check_params("tucker", {"ratio": 2})
    assert e.value.param == "ratio"
    assert registry.entry("cp").param_bounds == {
        "ratio": {"exclusiveMinimum": 0.0, "maximum": 1.0}}
    assert registry.entry("cp").param_defaults()["ratio"] == DEFAULT_RATIO
    assert registry.estimate("ssf", {}, SHAPE) is None  # a model of the samples
