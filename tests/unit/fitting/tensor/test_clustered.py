"""CTA and K-CTA."""

from __future__ import annotations

import numpy as np
import pytest

from fitting.metrics import ser
from fitting.tensor import CTA, KCTA, Tucker

from ._synth import clustered


@pytest.mark.parametrize("seed", range(3))
def test_cta_never_worse_than_one_tucker_of_equal_size(seed: int) -> None:
    X = clustered((6, 7, 3), [12, 9, 15, 10], rank=2, seed=seed)
    cta = CTA(n_clusters=4, mode=2, ranks=[2, 2, 2, 2], seed=seed).fit(X)
    # a single Tucker with at least the bytes of the CTA model
    tucker = Tucker(ranks=[4, 4, 8, 3]).fit(X)
    assert tucker.nbytes >= cta.nbytes
    e_cta, e_tucker = ser(cta.decompress(), X), ser(tucker.decompress(), X)
    # measured SER, seeds 0/1/2: Tucker 0.091 / 0.074 / 0.050; CTA 7e-15 / 7e-15
    # (clusters found exactly) / 0.021 (k-means by distance leaves a singleton
    # cluster, a local minimum CTA's reassignment cannot leave)
    assert e_cta <= e_tucker
    assert e_cta < 1e-10 or seed == 2


@pytest.mark.parametrize("seed", range(3))
def test_kcta_with_k1_equals_cta(seed: int) -> None:
    X = clustered((5, 6, 3), [10, 10, 10], rank=3, seed=seed)
    X += 0.1 * np.random.default_rng(seed).standard_normal(X.shape)
    kw = dict(n_clusters=3, mode=2, ranks=[2, 2, 2, 2], max_iter=5, seed=seed)
    a = CTA(**kw).fit(X)  # type: ignore[arg-type]
    b = KCTA(k=1, **kw).fit(X)  # type: ignore[arg-type]
    np.testing.assert_array_equal(a.to_arrays()["assign"], b.to_arrays()["assign"])
    np.testing.assert_allclose(b.decompress(), a.decompress(), rtol=0, atol=1e-6 * float(np.abs(X).max()))


def test_kcta_uses_k_clusters_per_slice_and_sums_them() -> None:
    # slices that are sums of two cluster models: K-CTA with k=2 beats k=1
    rng = np.random.default_rng(0)
    base = clustered((5, 6, 3), [40, 40], rank=2, seed=1)
    a, b = base[:, :, :40], base[:, :, 40:]
    X = np.concatenate([a, a + b[:, :, rng.permutation(40)]], axis=2)
    kw = dict(n_clusters=2, mode=2, ranks=[2, 2, 2, 2], max_iter=10)
    e1 = ser(KCTA(k=1, **kw).fit(X).decompress(), X)  # type: ignore[arg-type]
    e2 = ser(KCTA(k=2, **kw).fit(X).decompress(), X)  # type: ignore[arg-type]
    assert e2 < 0.5 * e1


@pytest.mark.parametrize("cls", [CTA, KCTA])
def test_random_access_from_cached_bases_equals_the_tucker_path(cls: type) -> None:
    """The decoded-bases cache (what makes random access a PCA-like gather) and the per-entry
    Tucker contraction it replaces give the same entries."""
    rng = np.random.default_rng(4)
    X = rng.random((6, 5, 40, 3))
    model = cls(n_clusters=3, seed=0).fit(X)
    idx = tuple(rng.integers(0, n, 500) for n in X.shape)
    cached = model.decompress_at(idx)
    assert model._bases is not None
    model._bases = None  # the path taken when the bases exceed BASES_CACHE_BYTES
    tol = 1e-5 * float(np.abs(X).max())  # float32 arithmetic, summed in another order
    np.testing.assert_allclose(model.decompress_at(idx), cached, rtol=0, atol=tol)
    np.testing.assert_allclose(cached, model.decompress()[idx], rtol=0, atol=tol)
