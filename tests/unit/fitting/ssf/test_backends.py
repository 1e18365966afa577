"""The numba backend (fused kernels) against the numpy reference implementation.

Both compute the angles with numpy's arccos/arctan2 from the same floats, so
the taps are identical (tested exactly, and cached per fit or not) and the passes
differ only by summation order (BLAS Grams vs per-sample accumulation): ~1e-15
relative on the systems.
"""

from __future__ import annotations

import gc
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from fitting import metrics
from fitting.samples import Samples
from fitting.ssf import (
    SSF,
    SSFState,
    angular_normal_equations,
    spatial_normal_equations,
    spatial_update_chunk,
)
from fitting.ssf import kernels as K
from fitting.ssf.angles import half_difference, make_axes
from tests.unit.fitting.ssf.conftest import Split

pytestmark = pytest.mark.skipif(K._fused is None, reason="numba not installed")

SYSTEM_RTOL = 1e-13  # normal equations / spatial systems: summation order only (measured <= 7e-16)
#: six ALS sweeps amplify that a little: predictions relative to their largest value
#: (measured <= 1e-13) and data losses (measured <= 8e-13: a difference of nearly equal sums)
FIT_RTOL = 1e-11
#: the held-out SER of the fit must not change (the issue's bound; measured <= 2e-13)
HELDOUT_RTOL = 1e-6


def both(fn: Callable[[], Any]) -> tuple[Any, Any]:
    """``fn`` on the reference, then on the numba backend with a tap cache (as in a fit;
    ``test_cached_taps_give_the_same_sums``: the same sums as without)."""
    with K.use_backend("numpy"):
        ref = fn()
    with K.use_backend("numba"), K.tap_cache():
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
        np.testing.assert_array_equal(a1, a1.T)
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
    """Six sweeps on each backend (chosen by ``fit``: a ``use_backend`` context around
    ``fit`` would be overridden by its own ``execution``): predictions, losses and the
    held-out SER agree."""
    params: dict[str, Any] = {"components": 3, "knots": (10, 6, 6), "max_iter": 6, "tol": 0.0}
    s, t = small.train.samples, small.test.samples
    ref, out = (SSF(**params, lambda_spatial=lambda_spatial, landmarks=16, chunk_size=500)
                .fit(s, backend=b) for b in ("numpy", "numba"))
    p_ref, p_out = ref.predict(t.texel, t.wi, t.wo), out.predict(t.texel, t.wi, t.wo)
    close(p_out, p_ref, FIT_RTOL)
    close(np.array([h["loss"] for h in out.history_]), np.array([h["loss"] for h in ref.history_]), FIT_RTOL)
    w = t.weight[:, None]
    assert metrics.ser(p_out, t.value, w) == pytest.approx(metrics.ser(p_ref, t.value, w), rel=HELDOUT_RTOL)
    assert np.abs(p_out - p_ref).max() > 0  # the backends ran: two different implementations


@pytest.mark.parametrize("anisotropic", [False, True])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_chunk_taps_are_the_reference_taps(anisotropic: bool, dtype: type) -> None:
    """The stored taps (uint16 ``lo``, ``alpha`` and ``cos θi`` in the angles' dtype, ``hi``
    implied) are exactly ``Axis.taps`` of ``half_difference``, poles and folds included."""
    rng = np.random.default_rng(6)
    state = random_state(rng, 20, 2, anisotropic)
    s = random_samples(rng, 5000, 20, dtype, False)
    fc = K._FusedChunk(s, state.axes, 700)
    taps = fc.all_taps()
    assert taps.lo.dtype == np.uint16 and taps.alpha.dtype == np.dtype(dtype)
    assert taps.nbytes == K.tap_bytes(len(s), len(state.axes), np.dtype(dtype).itemsize)
    ang = half_difference(s.wi, s.wo, anisotropic)
    np.testing.assert_array_equal(taps.cos_i, ang[-1])
    for d, ax in enumerate(state.axes):
        lo, hi, alpha = ax.taps(ang[d])
        np.testing.assert_array_equal(taps.lo[d], lo)
        np.testing.assert_array_equal(np.where(taps.lo[d] + 1 == ax.knots, 0, taps.lo[d] + 1), hi)
        np.testing.assert_array_equal(taps.alpha[d], alpha)


@pytest.mark.parametrize("sort", [True, False])
def test_cached_taps_give_the_same_sums(sort: bool) -> None:
    """A pass with the fit's tap cache (taps computed once) sums exactly what one
    computing the taps block by block does; a budget too small for a chunk caches none."""
    rng = np.random.default_rng(7)
    state = random_state(rng, 40, 4, True)
    s = random_samples(rng, 6000, 40, np.float32, sort)

    def passes() -> list[np.ndarray]:
        out: list[np.ndarray] = []
        for d in range(len(state.axes)):
            out += angular_normal_equations(state, s, d, block_size=500)
        sys_ = spatial_normal_equations(state, s, block_size=500)
        return [*out, sys_.gram, sys_.rhs]

    with K.use_backend("numba"):
        plain = passes()
        with K.tap_cache() as cache:
            first, again = passes(), passes()
            assert cache.used == K.tap_bytes(len(s), 4) and cache.hits == 2 * (len(state.axes) + 1) - 1
        assert cache.used == 0  # dropped with the context
        with K.tap_cache(limit=K.tap_bytes(len(s), 4) - 1) as small_cache:
            uncached = passes()
            assert small_cache.used == 0 and small_cache.hits == 0
    for a, b, c, e in zip(plain, first, again, uncached, strict=True):
        np.testing.assert_array_equal(b, a)
        np.testing.assert_array_equal(c, a)
        np.testing.assert_array_equal(e, a)


def test_tap_cache_entry_goes_with_its_chunk() -> None:
    rng = np.random.default_rng(8)
    state = random_state(rng, 10, 2, False)
    with K.use_backend("numba"), K.tap_cache() as cache:
        s = random_samples(rng, 1000, 10, np.float32, True)
        angular_normal_equations(state, s, 0)
        assert cache.used == K.tap_bytes(1000, 3)
        del s
        gc.collect()
        assert cache.used == 0


def test_backend_switch() -> None:
    previous = K.get_backend()
    assert previous in K.BACKENDS
    with pytest.raises(ValueError, match="backend"):
        K.set_backend("cuda")
    with K.use_backend("numpy"):
        assert K.get_backend() == "numpy"
    assert K.get_backend() == previous
