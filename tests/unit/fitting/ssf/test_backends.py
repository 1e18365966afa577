"""The numba backend (fused kernels) against the numpy reference implementation.

Both compute the angles with numpy's arccos/arctan2 from the same floats, so
the taps are identical and the passes differ only by summation order (BLAS
Grams vs per-sample accumulation): ~1e-15 relative on the systems.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from fitting.samples import Samples
from fitting.ssf import (
    SSF,
    SSFState,
    angular_normal_equations,
    spatial_normal_equations,
    spatial_update_chunk,
)
from fitting.ssf import kernels as K
from fitting.ssf.angles import make_axes
from tests.unit.fitting.ssf.conftest import Split

pytestmark = pytest.mark.skipif(K._fused is None, reason="numba not installed")

SYSTEM_RTOL = 1e-13  # normal equations / spatial systems: summation order only (measured <= 4e-16)
FIT_RTOL = 1e-11  # six ALS sweeps amplify that a little (measured <= 6e-14)


def both(fn: Callable[[], Any]) -> tuple[Any, Any]:
    with K.use_backend("numpy"):
        ref = fn()
    with K.use_backend("numba"):
        out = fn()
    return ref, out


def close(a: np.ndarray, b: np.ndarray, rtol: float) -> None:
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * float(np.abs(b).max()))


def random_state(rng: np.random.Generator, texels: int, c: int, anisotropic: bool) -> SSFState:
    axes = make_axes((9, 7, 6, 8) if anisotropic else (9, 7, 6), anisotropic)
    return SSFState(
        axes,
        tuple(1.0 + 0.3 * rng.standard_normal((c, ax.knots)) for ax in axes),
        rng.standard_normal((texels, c, 3)),
    )


def random_samples(rng: np.random.Generator, n: int, texels: int, dtype: type, sort: bool) -> Samples:
    def hemi() -> np.ndarray:
        v = rng.standard_normal((n, 3))
        v[:, 2] = np.abs(v[:, 2])
        v[:8] = [0.0, 0.0, 1.0]  # retro-reflection at the pole: θh = 0, flat frame
        return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(dtype)

    texel = rng.integers(0, texels, n)
    if sort:
        texel = np.sort(texel)
    wi = hemi()
    wo = hemi()
    wo[8:16] = wi[8:16] * [-1.0, -1.0, 1.0]  # mirror pairs: φd on the fold
    weight = rng.random(n).astype(np.float32)
    weight[::7] = 0.0
    return Samples(texel, wi, wo, rng.random((n, 3)).astype(np.float32), weight)


@pytest.mark.parametrize("anisotropic", [False, True])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("sort", [True, False])
def test_normal_equations_agree(anisotropic: bool, dtype: type, sort: bool) -> None:
    rng = np.random.default_rng(3)
    state = random_state(rng, 50, 4, anisotropic)
    s = random_samples(rng, 3000, 50, dtype, sort)
    for d in range(len(state.axes)):
        (a0, b0), (a1, b1) = both(lambda d=d: angular_normal_equations(state, s, d, block_size=700))
        close(a1, a0, SYSTEM_RTOL)
        close(b1, b0, SYSTEM_RTOL)
        np.testing.assert_array_equal(a1, a1.T)
    ref, out = both(lambda: spatial_normal_equations(state, s, block_size=700))
    np.testing.assert_array_equal(out.texels, ref.texels)
    close(out.gram, ref.gram, SYSTEM_RTOL)
    close(out.rhs, ref.rhs, SYSTEM_RTOL)
    if sort:
        r, o = both(lambda: spatial_update_chunk(state, s, (0, 50)))
        assert o.texel_lo == r.texel_lo == 0
        close(o.coefficients, r.coefficients, 1e-10)


def test_empty_and_tiny_chunks() -> None:
    rng = np.random.default_rng(4)
    state = random_state(rng, 5, 3, False)
    s = random_samples(rng, 3, 5, np.float32, True)
    for chunk in (s.take(slice(0, 0)), s.take(slice(0, 1)), s):
        (a0, b0), (a1, b1) = both(lambda chunk=chunk: angular_normal_equations(state, chunk, 1))
        close(a1, a0, SYSTEM_RTOL)
        close(b1, b0, SYSTEM_RTOL)
        ref, out = both(lambda chunk=chunk: spatial_normal_equations(state, chunk))
        np.testing.assert_array_equal(out.texels, ref.texels)
        assert out.gram.shape == ref.gram.shape


def test_result_independent_of_threads() -> None:
    rng = np.random.default_rng(5)
    state = random_state(rng, 40, 4, False)
    s = random_samples(rng, 5000, 40, np.float32, False)
    with K.use_backend("numba"):
        previous = K.set_threads(1)
        try:
            one = angular_normal_equations(state, s, 0, block_size=300), spatial_normal_equations(state, s, block_size=300)
            K.set_threads(3)
            three = angular_normal_equations(state, s, 0, block_size=300), spatial_normal_equations(state, s, block_size=300)
        finally:
            K.set_threads(previous)
    np.testing.assert_array_equal(one[0][0], three[0][0])
    np.testing.assert_array_equal(one[1].gram, three[1].gram)


@pytest.mark.parametrize("lambda_spatial", [0.0, 1.0])
def test_fitted_models_agree(small: Split, lambda_spatial: float) -> None:
    params: dict[str, Any] = {"components": 3, "knots": (10, 6, 6), "max_iter": 6, "tol": 0.0}
    s, t = small.train.samples, small.test.samples

    def fit() -> SSF:
        return SSF(**params, lambda_spatial=lambda_spatial, landmarks=16, chunk_size=500).fit(s)

    ref, out = both(fit)
    close(out.predict(t.texel, t.wi, t.wo), ref.predict(t.texel, t.wi, t.wo), FIT_RTOL)
    close(np.array([h["loss"] for h in out.history_]), np.array([h["loss"] for h in ref.history_]), FIT_RTOL)


def test_backend_switch() -> None:
    previous = K.get_backend()
    assert previous in K.BACKENDS
    with pytest.raises(ValueError, match="backend"):
        K.set_backend("cuda")
    with K.use_backend("numpy"):
        assert K.get_backend() == "numpy"
    assert K.get_backend() == previous
