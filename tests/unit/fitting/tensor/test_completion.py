"""Completion of low-rank tensors with missing entries (random and grazing masks).

Every bound is an SER on the *missing* entries, against the known ground truth:
``mean((X̃ − X)²) / mean(X²)`` over the entries the fit never saw. The bounds
sit a factor of about 10 above the errors measured here (documented per case),
so a regression of a real mechanism fails while float noise does not.
"""

from __future__ import annotations

import numpy as np
import pytest

from fitting.metrics import ser
from fitting.tensor import make_model
from fitting.tensor.completion import halrtc
from fitting.tensor.ops import fold, unfold

from ._synth import grazing_mask, half_diff_brdf, low_rank_cp, low_rank_tucker

SHAPE = (10, 10, 24, 3)
TUCKER_RANKS = [3, 3, 3, 2]


def _missing_ser(name: str, params: dict, X: np.ndarray, M: np.ndarray) -> float:
    model = make_model({"model": name, **params}).fit(X, M)
    return ser(model.decompress()[~M], X[~M])


# (model, params, ground truth kind, fraction missing, bound); measured on seeds 0 and 1 in the comment
CASES = [
    ("wtucker", {"ranks": TUCKER_RANKS}, "tucker", 0.3, 1e-10),  # ~1e-14 (float32 storage)
    ("wtucker", {"ranks": TUCKER_RANKS}, "tucker", 0.6, 1e-10),  # ~1e-14
    ("em-tucker", {"inner_params": {"ranks": TUCKER_RANKS}, "max_iter": 200}, "tucker", 0.3, 1e-8),  # ~1e-11
    ("em-tucker", {"inner_params": {"ranks": TUCKER_RANKS}, "max_iter": 200}, "tucker", 0.6, 1e-6),  # ~1e-9
    ("halrtc", {}, "tucker", 0.3, 1e-8),  # ~5e-12
    ("halrtc", {}, "tucker", 0.6, 0.1),  # 1.3e-2, 3.5e-2 (1e-5 on another mask): β schedule bound
    ("wcp", {"rank": 3}, "cp", 0.3, 1e-10),  # ~1e-14
    ("wcp", {"rank": 3}, "cp", 0.6, 1e-10),  # ~1e-14
    ("em-cp", {"inner_params": {"rank": 3}, "max_iter": 200}, "cp", 0.3, 0.1),  # 3e-11, 4.7e-2 (CP swamp)
]


@pytest.mark.parametrize(("name", "params", "kind", "frac", "bound"), CASES)
@pytest.mark.parametrize("seed", [0, 1])
def test_random_missing(name: str, params: dict, kind: str, frac: float, bound: float, seed: int) -> None:
    X = low_rank_tucker(SHAPE, tuple(TUCKER_RANKS), seed) if kind == "tucker" else low_rank_cp(SHAPE, 3, seed)
    M = np.random.default_rng(100 + seed).random(SHAPE) >= frac
    assert _missing_ser(name, params, X, M) < bound


@pytest.mark.parametrize("seed", range(3))
def test_ninety_percent_missing(seed: int) -> None:
    # 720 observed entries for a rank-(3,3,3,2) Tucker (~190 degrees of freedom).
    # Measured SER on the missing entries, seeds 0/1/2:
    #   em-tucker 0.27 / 0.36 / 0.52     halrtc 0.83 / 0.87 / 0.90
    #   wtucker   9.9  / 0.78 / 6e-10    wcp (CP data) 1e-14 / 61 / 6e4
    # EM is the robust one here; unregularised weighted ALS either recovers the
    # model exactly or overfits the few observations; the trace norm needs far
    # more samples (no better than the mean, SER ~1). Asserted: what is robust.
    X = low_rank_tucker(SHAPE, tuple(TUCKER_RANKS), seed)
    M = np.random.default_rng(100 + seed).random(SHAPE) >= 0.9
    e = _missing_ser("em-tucker", {"inner_params": {"ranks": TUCKER_RANKS}, "max_iter": 200}, X, M)
    h = _missing_ser("halrtc", {}, X, M)
    assert e < 0.6
    assert h > 0.75


def test_weighted_als_vs_em_at_sixty_percent() -> None:
    # Measured (seeds 0–2, exact ranks): weighted ALS reaches float32 rounding
    # (SER ~1e-14) in ~10 sweeps, EM needs ~50 EM iterations for ~1e-9 (Tucker)
    # and stalls near 5e-2 for CP within 200 iterations: weighted ALS wins.
    for seed in range(3):
        M = np.random.default_rng(200 + seed).random(SHAPE) >= 0.6
        Xt = low_rank_tucker(SHAPE, tuple(TUCKER_RANKS), seed)
        wt = _missing_ser("wtucker", {"ranks": TUCKER_RANKS}, Xt, M)
        et = _missing_ser("em-tucker", {"inner_params": {"ranks": TUCKER_RANKS}, "max_iter": 200}, Xt, M)
        assert wt < et
        Xc = low_rank_cp(SHAPE, 3, seed)
        wc = _missing_ser("wcp", {"rank": 3}, Xc, M)
        ec = _missing_ser("em-cp", {"inner_params": {"rank": 3}, "max_iter": 200}, Xc, M)
        assert wc < ec


def test_grazing_angles_need_reflectance_smoothness() -> None:
    # every (view, light) pair with θo ≥ 60° or θi ≥ 60° missing (69 % of the entries).
    # Measured SER on the missing entries: halfdiff 0.045, HaLRTC 0.37, EM-Tucker 1.5
    # (low rank cannot extrapolate to whole missing view/light rows).
    X, wo, wi = half_diff_brdf(9, 9, 24, 0)
    M = grazing_mask(wo, wi, X.shape)
    hd = _missing_ser("halfdiff", {"wo": wo.tolist(), "wi": wi.tolist(), "rank": 6, "knots": [10, 8]}, X, M)
    em = _missing_ser("em-tucker", {"inner_params": {"ranks": [4, 4, 3, 3]}}, X, M)
    assert hd < 0.1
    assert em > 0.5
    assert hd < 0.2 * em


def test_halfdiff_with_random_missing_uses_em_refill() -> None:
    # mask that varies along the texels: the angular solve falls back to EM refills,
    # which converge slowly to the weighted optimum. Measured SER on the missing
    # entries 0.23 (100 sweeps; observed-entry residual 0.8 %).
    X, wo, wi = half_diff_brdf(9, 9, 24, 1)
    M = np.random.default_rng(0).random(X.shape) >= 0.6
    params = {"wo": wo.tolist(), "wi": wi.tolist(), "rank": 6, "knots": [10, 8], "max_iter": 100}
    assert _missing_ser("halfdiff", params, X, M) < 0.4


def _halrtc_reference(T: np.ndarray, mask: np.ndarray, beta: float, rho: float, n_iter: int) -> np.ndarray:
    """Direct, slow HaLRTC: explicit transposes, full SVDs, loops over modes."""
    N = T.ndim
    X = T.copy()
    X[~mask] = T[mask].mean()
    Ms = [np.zeros_like(T) for _ in range(N)]
    for _ in range(n_iter):
        Ys = []
        for i in range(N):
            perm = [i] + [m for m in range(N) if m != i]
            A = (X - Ms[i] / beta).transpose(perm).reshape(T.shape[i], -1)
            U, s, Vt = np.linalg.svd(A, full_matrices=False)
            s = np.maximum(s - (1.0 / N) / beta, 0.0)
            B = (U * s) @ Vt
            Ys.append(B.reshape([T.shape[m] for m in perm]).transpose(np.argsort(perm)))
        Xn = sum(Ys[i] + Ms[i] / beta for i in range(N)) / N
        X = np.where(mask, T, Xn)
        for i in range(N):
            Ms[i] = Ms[i] + beta * (Ys[i] - X)
        beta *= rho
    return X


def test_halrtc_matches_direct_reference() -> None:
    rng = np.random.default_rng(5)
    T = low_rank_tucker((5, 6, 7), (2, 2, 2), 5)
    M = rng.random(T.shape) > 0.4
    beta = 1.0 / np.linalg.norm(T[M])
    X, _ = halrtc(T, M, beta=beta, rho=1.05, max_iter=40, tol=0.0)
    ref = _halrtc_reference(T, M, beta, 1.05, 40)
    np.testing.assert_allclose(X, ref, rtol=0, atol=1e-9 * np.abs(T).max())
    # and the unfold/fold pair used by the fast version is the transpose/reshape above
    np.testing.assert_array_equal(fold(unfold(T, 1), 1, T.shape), T)
