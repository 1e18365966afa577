"""Batch OMP, K-SVD and the sparse tensor decomposition."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from fitting.metrics import ser
from fitting.tensor import STD, sparse
from fitting.tensor.base import InvalidParams
from fitting.tensor.sparse import batch_omp


def _omp_reference(D: np.ndarray, y: np.ndarray, k: int) -> tuple[list[int], np.ndarray]:
    support: list[int] = []
    r = y.copy()
    coef = np.zeros(0)
    for _ in range(k):
        score = np.abs(D.T @ r)
        score[support] = -1
        support.append(int(score.argmax()))
        coef = np.linalg.lstsq(D[:, support], y, rcond=None)[0]
        r = y - D[:, support] @ coef
    return support, coef


@pytest.mark.parametrize("k", [1, 3, 8])
def test_batch_omp_matches_plain_omp(k: int) -> None:
    rng = np.random.default_rng(k)
    D = rng.standard_normal((20, 40))
    D /= np.linalg.norm(D, axis=0)
    Y = rng.standard_normal((20, 300))
    idx, val = batch_omp(D, Y, k, chunk=64)  # several chunks
    for i in range(0, 300, 7):
        support, coef = _omp_reference(D, Y[:, i], k)
        assert list(idx[i]) == support
        np.testing.assert_allclose(val[i], coef, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize(("init", "n_iter", "rel"), [("svd", 5, 1e-6), ("data", 100, 0.05)])
def test_std_with_k_equal_dictionary_size_is_the_unconstrained_factorisation(
    init: str, n_iter: int, rel: float
) -> None:
    # with no sparsity constraint K-SVD is alternating least squares for Y ≈ D X,
    # whose optimum is the truncated SVD (Eckart–Young). From the SVD start the
    # K-SVD sweeps must keep it (rel 1e-6); from data columns the approximate
    # (one power iteration) atom update approaches it slowly: measured 17 % above
    # after 30 sweeps, 3.3 % after 100.
    rng = np.random.default_rng(0)
    n = 6
    A = rng.standard_normal((8 * 3, n)) @ rng.standard_normal((n, 40)) * 3
    A += 0.05 * rng.standard_normal(A.shape)
    X = A.reshape(8, 3, 40).transpose(0, 2, 1)  # (atoms 8, signals 40, atoms 3)
    model = STD(n_atoms=n, k=n, signal_modes=[1], max_iter=n_iter, init=init, dtype="float64").fit(X)
    Y = X.transpose(0, 2, 1).reshape(24, 40)
    s = np.linalg.svd(Y, compute_uv=False)
    best = float(np.sum(s[n:] ** 2)) / Y.size / float(np.mean(Y**2))
    got = ser(model.decompress(), X)
    # the SVD's optimum is a floor up to round-off (the two sums differ in the last bits)
    assert best * (1 - 1e-9) <= got <= best * (1 + rel)


def test_sparse_codes_have_k_atoms_and_count_as_value_plus_index() -> None:
    X = np.random.default_rng(1).standard_normal((6, 5, 50, 3))
    model = STD(n_atoms=20, k=3, signal_modes=[2], max_iter=3).fit(X)
    arrays = model.to_arrays()
    assert arrays["idx"].shape == (50, 3) and arrays["idx"].dtype == np.uint8
    assert arrays["val"].shape == (50, 3) and arrays["val"].dtype == np.float32
    assert model.nbytes == 90 * 20 * 4 + 50 * 3 * (4 + 1)


def test_two_level_std_is_better_than_its_budget_in_pca() -> None:
    # a sanity bound, not a benchmark: two-level STD of a sparse-structured tensor
    rng = np.random.default_rng(2)
    atoms = rng.standard_normal((30, 12))
    codes = np.zeros((12, 200))
    for j in range(200):
        codes[rng.choice(12, 2, replace=False), j] = rng.standard_normal(2)
    X = (atoms @ codes).reshape(5, 6, 200)
    model = STD(n_atoms=12, k=2, signal_modes=[2], split_mode=1, n_atoms_2=10, k_2=4, max_iter=20).fit(X)
    assert ser(model.decompress(), X) < 0.05


def test_randomised_svd_start_spans_the_leading_singular_subspace(monkeypatch: pytest.MonkeyPatch) -> None:
    # the range finder used for large unfoldings, forced on a small one: its r vectors
    # span the exact SVD's leading r (a decaying spectrum, as a BTF's): the cosines of the
    # principal angles ≥ 1 − 1e-6
    rng = np.random.default_rng(3)
    U, _ = np.linalg.qr(rng.standard_normal((60, 60)))
    V, _ = np.linalg.qr(rng.standard_normal((400, 60)))
    Y = (U * 0.7 ** np.arange(60)) @ V.T  # d × S
    exact = np.linalg.svd(Y, full_matrices=False)[0][:, :8]
    monkeypatch.setattr(sparse, "EXACT_SVD_FLOPS", 0.0)
    got = sparse._leading_left(np.ascontiguousarray(Y.T), 8)
    cos = np.linalg.svd(exact.T @ got, compute_uv=False)
    assert cos.min() >= 1 - 1e-6


@pytest.mark.parametrize(("seed", "floor"), [(4, 0.8), (5, 0.8), (6, 0.95)])
def test_ksvd_recovers_a_planted_dictionary_in_float32(seed: int, floor: float) -> None:
    # Aharon et al.'s synthetic test: signals of k = 3 random atoms of a random unit-norm
    # dictionary (d = 20, n = 30) plus noise at SER 1e-4, in float32 as the model stores it.
    # K-SVD from data columns finds most atoms (|cos| > 0.99); a few stay in a local
    # minimum on some draws. Measured (40 sweeps): 25/30, 25/30, 30/30 atoms, SER to the
    # clean signals 0.024 / 0.019 / 0.0026; the one-atom-at-a-time update this replaced:
    # 24, 22, 30 atoms, 0.025 / 0.035 / 0.0026
    d, n, k, S = 20, 30, 3, 3000
    D, clean, Y = _planted(seed, S, d, n, k)
    Dh, idx, val, errors = sparse.ksvd(np.ascontiguousarray(Y.T), n, k, n_iter=40, rng=np.random.default_rng(0))
    assert Dh.shape == (d, n) and idx.shape == (S, k)
    np.testing.assert_allclose(np.linalg.norm(Dh, axis=0), 1.0, rtol=1e-6)
    best = np.abs(D.T @ Dh).max(axis=1)
    assert np.mean(best > 0.99) >= floor
    assert ser(sparse._apply(Dh, idx, val), clean) <= 0.03
    assert errors[-1] < errors[0]


def test_float32_std_matches_float64() -> None:
    # the float32 working copy is no worse than float64 beyond round-off: on an exactly
    # sparse tensor both reach the same SER (to 1e-3 relative or 1e-6 absolute)
    rng = np.random.default_rng(5)
    atoms = rng.standard_normal((36, 16))
    codes = np.zeros((16, 500))
    for j in range(500):
        codes[rng.choice(16, 3, replace=False), j] = rng.standard_normal(3)
    X = (atoms @ codes).reshape(6, 6, 500)
    got = {dt: ser(STD(n_atoms=16, k=3, signal_modes=[2], max_iter=15, dtype=dt).fit(X).decompress(), X)
           for dt in ("float32", "float64")}
    assert got["float32"] <= got["float64"] * (1 + 1e-3) + 1e-6
    assert got["float64"] < 0.05


def _planted(seed: int, S: int, d: int = 20, n: int = 30, k: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Aharon et al.'s synthetic signals (as above): ``(D, clean, noisy float32)``, d × S."""
    rng = np.random.default_rng(seed)
    D = rng.standard_normal((d, n))
    D /= np.linalg.norm(D, axis=0)
    X = np.zeros((n, S))
    for j in range(S):
        X[rng.choice(n, k, replace=False), j] = rng.standard_normal(k) + np.sign(rng.standard_normal(k))
    clean = D @ X
    noise = rng.standard_normal(clean.shape) * np.sqrt(1e-4 * np.mean(clean**2))
    return D, clean, (clean + noise).astype(np.float32)


@pytest.mark.parametrize("seed", [4, 5, 6])
def test_ksvd_tolerance_stops_early_for_at_most_5_percent_more_error(seed: int) -> None:
    # the planted dictionaries above, 40 sweeps with and without the stopping rule (tol
    # 1e-3: two calm sweeps in a row). Measured: 22 / 20 / 28 sweeps, SER to the clean
    # signals 0.0245 / 0.0189 / 0.0026 against 0.0239 / 0.0189 / 0.0026 (seed 6 pauses
    # for one sweep at 0.092 before it finds its last atoms: one calm sweep stopped there,
    # at 3.2x the SER). The errors are the residual's, from the Gram quantities alone:
    # they match the residual formed explicitly.
    _, clean, Y = _planted(seed, 3000)
    Yt = np.ascontiguousarray(Y.T)
    full = sparse.ksvd(Yt, 30, 3, n_iter=40, rng=np.random.default_rng(0))
    tol = sparse.ksvd(Yt, 30, 3, n_iter=40, rng=np.random.default_rng(0), tol=1e-3)
    assert len(full[3]) == 40 and len(tol[3]) <= 30
    ser_full, ser_tol = (ser(sparse._apply(D, idx, val), clean) for D, idx, val, _ in (full, tol))
    assert ser_tol <= 1.05 * ser_full
    for D, idx, val, errors in (full, tol):
        R = Yt.astype(np.float64) - sparse._apply(D, idx, val).T
        direct = np.sqrt(np.sum(R**2) / np.sum(Yt.astype(np.float64) ** 2))
        assert errors[-1] == pytest.approx(direct, rel=1e-5)


@pytest.mark.parametrize(("seed", "floor"), [(4, 0.8), (5, 0.8), (6, 0.85)])
def test_std_on_a_subsample_recovers_a_planted_dictionary_and_codes_every_signal(seed: int, floor: float) -> None:
    # 12 000 planted signals, the K-SVD sweeps on a draw of 3 000 (max_signals), then one
    # batch OMP of all: the same bounds as K-SVD on 3 000 signals above (|cos| > 0.99 for
    # most atoms, SER to the clean signals ≤ 0.03). Measured (40 sweeps): 25 / 25 / 27 of
    # 30 atoms, SER 0.029 / 0.028 / 0.016 (all 12 000 signals: 27 / 28 / 27, 0.019 /
    # 0.008 / 0.015). The draw is the seed's: two fits are identical, and a bound at
    # or above the signal count draws nothing (the fit without one).
    D, clean, Y = _planted(seed, 12000)
    X = Y.reshape(4, 5, 12000)
    params: dict[str, Any] = {"n_atoms": 30, "k": 3, "signal_modes": [2], "max_iter": 40, "tol": 0.0}
    model = STD(**params, max_signals=3000).fit(X)
    assert model.idx_.shape == (12000, 3)
    Dh = model.dictionary_.astype(np.float64)
    Dh /= np.linalg.norm(Dh, axis=0)
    assert np.mean(np.abs(D.T @ Dh).max(axis=1) > 0.99) >= floor
    assert ser(model.decompress().reshape(20, 12000), clean) <= 0.03
    again = STD(**params, max_signals=3000).fit(X)
    for key, value in model.to_arrays().items():
        np.testing.assert_array_equal(again.to_arrays()[key], value)
    small = X[:, :, :2000]
    np.testing.assert_array_equal(STD(**params, max_signals=2000).fit(small).decompress(),
                                  STD(**params).fit(small).decompress())


@pytest.mark.parametrize(("param", "value"), [("tol", -1e-3), ("tol", float("nan")), ("max_signals", 0)])
def test_bad_stopping_parameters_are_refused(param: str, value: float) -> None:
    params: dict[str, Any] = {"n_atoms": 4, "k": 2, param: value}
    with pytest.raises(InvalidParams, match=param):
        STD(**params).fit(np.ones((4, 5, 6)))
