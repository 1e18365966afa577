"""Properties of the Tucker fit (ST-HOSVD start, Gram eigensolvers, in-place mode products,
float32 on float32 data) against a plain reference: HOSVD + HOOI by full eigendecompositions
of the unfoldings' Gram matrices, in float64, as the module computed before."""

from __future__ import annotations

import numpy as np
import pytest

from fitting.metrics import ser
from fitting.tensor import Tucker
from fitting.tensor.ops import unfold
from fitting.tensor.tucker import (
    FLOAT32_MIN_ENTRIES,
    _eigvecs_lapack,
    _top_eigvecs,
    hooi,
    st_hosvd,
    tucker_gather,
    tucker_to_tensor,
)

from ._synth import low_rank_tucker


def reference_hooi(X: np.ndarray, ranks: list[int], n_iter: int) -> float:
    """Relative error of HOSVD + ``n_iter`` HOOI sweeps, each factor from LAPACK's full
    ``eigh`` of the unfolding's Gram matrix (float64)."""
    X = np.asarray(X, np.float64)

    def lead(Y: np.ndarray, n: int) -> np.ndarray:
        M = unfold(Y, n)
        return np.linalg.eigh(M @ M.T)[1][:, ::-1][:, :ranks[n]]

    def proj(Y: np.ndarray, mats: list[np.ndarray | None]) -> np.ndarray:
        for n, U in enumerate(mats):
            if U is not None:
                Y = np.moveaxis(np.tensordot(U.T, Y, axes=(1, n)), 0, n)
        return Y

    U = [lead(X, n) for n in range(X.ndim)]
    for _ in range(n_iter):
        for n in range(X.ndim):
            U[n] = lead(proj(X, [None if m == n else U[m] for m in range(X.ndim)]), n)
    G = proj(X, list(U))
    return float(np.linalg.norm(tucker_to_tensor(G, U) - X) / np.linalg.norm(X))


def noisy(shape: tuple[int, ...], ranks: tuple[int, ...], seed: int, noise: float) -> np.ndarray:
    rng = np.random.default_rng(seed + 100)
    X = low_rank_tucker(shape, ranks, seed)
    return X + noise * float(np.abs(X).max()) * rng.standard_normal(shape)


# 24·24·160·3 = 276 480 entries ≥ FLOAT32_MIN_ENTRIES: float32 data takes the float32 path
BIG = (24, 24, 160, 3)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_same_error_as_the_reference(seed: int, dtype: type) -> None:
    assert np.prod(BIG) >= FLOAT32_MIN_ENTRIES
    X = noisy(BIG, (5, 6, 9, 2), seed, 0.01).astype(dtype)
    ranks = [4, 5, 8, 2]
    m = Tucker(ranks=ranks, max_iter=8, tol=0.0).fit(X)
    e_ref = reference_hooi(X, ranks, 8)
    e = float(np.linalg.norm(m.decompress() - X) / np.linalg.norm(X))
    # measured: equal to 5 digits (the reference converges to the same optimum)
    assert e <= e_ref * (1 + 1e-3) + 1e-6
    # the error the fit tracks is the reconstruction's (float32 products: ~1e-6 relative)
    assert abs(m.errors_[-1] - e) <= 1e-3 * e + 1e-5
    assert all(b <= a + 1e-6 for a, b in zip(m.errors_, m.errors_[1:], strict=False))


@pytest.mark.parametrize("seed", [0, 1])
def test_exact_low_rank_is_recovered_in_float64(seed: int) -> None:
    X = low_rank_tucker((30, 20, 12, 3), (4, 3, 5, 2), seed)
    core, factors, errors = hooi(X, [4, 3, 5, 2], n_iter=5, tol=0.0)
    assert errors[-1] < 1e-7  # √(‖X‖² − ‖G‖²): cancellation leaves √eps at an exact fit
    assert np.max(np.abs(tucker_to_tensor(core, factors) - X)) < 1e-12 * np.abs(X).max()
    for U in factors:
        assert np.allclose(U.T @ U, np.eye(U.shape[1]), atol=1e-12)


def test_float32_data_recovers_the_clean_tensor() -> None:
    clean = low_rank_tucker(BIG, (4, 5, 8, 2), 3)
    rng = np.random.default_rng(7)
    sigma = 1e-3 * float(np.abs(clean).max())
    X = (clean + sigma * rng.standard_normal(BIG)).astype(np.float32)
    m = Tucker(ranks=[4, 5, 8, 2], max_iter=10).fit(X)
    # the fit removes noise outside the rank-(4,5,8,2) subspace: error to the clean tensor
    # is the noise's projection, ~√(dof/entries)·σ; measured 0.06σ RMS; bound 0.2σ
    rmse = float(np.sqrt(np.mean((m.decompress().astype(np.float64) - clean) ** 2)))
    assert rmse < 0.2 * sigma


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_lanczos_branch_matches_lapack(dtype: type) -> None:
    # a 1100² Gram at rank 8 goes to ARPACK (k ≥ 1024, r ≤ k/16); LAPACK's evr is the truth
    rng = np.random.default_rng(9)
    A = rng.standard_normal((1100, 12)) * np.geomspace(10, 1, 12) @ rng.standard_normal((12, 1200))
    A += 0.1 * rng.standard_normal(A.shape)
    G = (A @ A.T).astype(dtype)
    U = _top_eigvecs(G, 8)
    W = _eigvecs_lapack(G, 8)
    assert U.shape == W.shape == (1100, 8)
    cos = np.linalg.svd(U.astype(np.float64).T @ W.astype(np.float64), compute_uv=False)
    assert cos.min() > 1 - (1e-10 if dtype == np.float64 else 1e-4)  # same subspace
    w = np.einsum("ij,ij->j", U, G @ U)
    assert np.all(np.diff(w) <= 0)  # largest first


def test_mode_order_and_memory_layout_do_not_matter() -> None:
    X = noisy(BIG, (5, 6, 9, 2), 5, 0.05).astype(np.float32)
    ranks = [4, 5, 8, 2]
    a = Tucker(ranks=ranks, max_iter=8).fit(X)
    perm = (2, 0, 3, 1)
    b = Tucker(ranks=[ranks[p] for p in perm], max_iter=8).fit(X.transpose(perm))
    c = Tucker(ranks=ranks, max_iter=8).fit(np.asfortranarray(X))
    e = [ser(m.decompress(), Y) for m, Y in ((a, X), (b, X.transpose(perm)), (c, X))]
    assert abs(e[1] - e[0]) <= 1e-4 * e[0] and abs(e[2] - e[0]) <= 1e-6 * e[0]


def test_deterministic_and_round_trip() -> None:
    X = noisy(BIG, (5, 6, 9, 2), 6, 0.05).astype(np.float32)
    a = Tucker(ranks=[4, 5, 8, 2], max_iter=6).fit(X)
    b = Tucker(ranks=[4, 5, 8, 2], max_iter=6).fit(X)
    assert np.array_equal(a.decompress(), b.decompress())
    c = Tucker.from_arrays(a.to_arrays(), a.get_params())
    idx = tuple(np.random.default_rng(0).integers(0, s, 500) for s in BIG)
    assert np.array_equal(c.decompress(), a.decompress())
    assert np.allclose(c.decompress_at(idx), a.decompress()[idx], rtol=1e-5, atol=1e-6)


def test_st_hosvd_is_within_sqrt_n_of_the_optimum() -> None:
    X = noisy(BIG, (5, 6, 9, 2), 8, 0.1)
    ranks = [4, 5, 8, 2]
    core, factors = st_hosvd(X, ranks)
    e = float(np.linalg.norm(tucker_to_tensor(core, factors) - X) / np.linalg.norm(X))
    best = reference_hooi(X, ranks, 8)
    assert best <= e <= 2.0 * best  # √4 = 2 bounds ST-HOSVD against the best rank-r Tucker


def test_random_access_cache_equals_the_decoded_tensor() -> None:
    X = noisy(BIG, (5, 6, 9, 2), 10, 0.05).astype(np.float32)
    m = Tucker(ranks=[4, 5, 8, 2], max_iter=3).fit(X)
    rng = np.random.default_rng(2)
    idx = tuple(rng.integers(0, s, 2000) for s in BIG)
    full = m.decompress()
    got = m.decompress_at(idx)
    assert m._access is not None and m._access[0] == 2  # the texel-like mode is the largest
    assert np.allclose(got, full[idx], rtol=1e-5, atol=1e-6 * float(np.abs(full).max()))
    # the core-per-entry formula (the fallback where the cache would be too large) agrees
    assert np.allclose(tucker_gather(m.core_, m.factors_, idx), got, rtol=1e-5,
                       atol=1e-6 * float(np.abs(full).max()))
