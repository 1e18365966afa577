"""Round trips: full rank reproduces the input, known low-rank models are recovered."""

from __future__ import annotations

import numpy as np
import pytest

from fitting.metrics import ser
from fitting.tensor import CP, CTA, PCA, STD, HaLRTC, Tucker
from fitting.tensor.ops import fold, mode_dot, unfold

from ._synth import low_rank_cp, low_rank_tucker

# float32 storage: a full-rank model reproduces the input to float32 rounding,
# SER ~1e-14; 1e-10 leaves room for the summation order.
FULL_RANK_SER = 1e-10
RECOVERY_SER = 1e-8  # known low-rank model, exact rank, no noise


def test_unfold_fold_convention() -> None:
    X = np.arange(24.0).reshape(2, 3, 4)
    # C-order unfolding: column index is the row-major index of the other modes
    assert unfold(X, 1)[2, 5] == X[1, 2, 1]
    for n in range(3):
        np.testing.assert_array_equal(fold(unfold(X, n), n, X.shape), X)
    U = np.arange(6.0).reshape(2, 3)
    np.testing.assert_allclose(unfold(mode_dot(X, U, 1), 1), U @ unfold(X, 1))


def test_full_rank_reproduces_input() -> None:
    X = np.random.default_rng(0).standard_normal((4, 5, 6, 3))
    models = [
        Tucker(ranks=None, ratio=None),  # no budget: full ranks
        PCA(rank=18, row_modes=[2, 3]),
        STD(n_atoms=6, k=6, signal_modes=[0, 1, 3], max_iter=1),
        CTA(n_clusters=1, mode=2, ranks=None, ratio=None, max_iter=1),
        HaLRTC(),
    ]
    for model in models:
        assert ser(model.fit(X).decompress(), X) < FULL_RANK_SER, model.name


@pytest.mark.parametrize("seed", range(4))
def test_low_rank_tucker_is_recovered(seed: int) -> None:
    X = low_rank_tucker((8, 9, 20, 3), (3, 4, 5, 2), seed)
    assert ser(Tucker(ranks=[3, 4, 5, 2]).fit(X).decompress(), X) < RECOVERY_SER


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("line_search", [False, True])
def test_low_rank_cp_is_recovered(seed: int, line_search: bool) -> None:
    X = low_rank_cp((8, 9, 20, 3), 4, seed)
    model = CP(rank=4, max_iter=500, tol=1e-12, line_search=line_search).fit(X)
    assert ser(model.decompress(), X) < RECOVERY_SER


def test_cp_line_search_takes_fewer_sweeps() -> None:
    # measured: the same seeds need fewer ALS sweeps with Bro's extrapolation
    X = low_rank_cp((8, 9, 20, 3), 4, 0) + 1e-3 * np.random.default_rng(9).standard_normal((8, 9, 20, 3))
    plain = CP(rank=4, max_iter=500, tol=1e-10, init="random").fit(X)
    fast = CP(rank=4, max_iter=500, tol=1e-10, init="random", line_search=True).fit(X)
    assert len(fast.errors_) < len(plain.errors_)
    assert fast.errors_[-1] <= plain.errors_[-1] * 1.001


@pytest.mark.parametrize("seed", range(3))
def test_pca_matches_svd_of_centred_unfolding(seed: int) -> None:
    X = np.random.default_rng(seed).standard_normal((5, 6, 30, 3))
    A = X.transpose(2, 0, 1, 3).reshape(30, -1)
    Ac = A - A.mean(axis=0)
    s = np.linalg.svd(Ac, compute_uv=False)
    best = float(np.sum(s[4:] ** 2)) / A.size / float(np.mean(A**2))
    # optimal by Eckart–Young; float32 storage adds ~1e-7 relative
    assert ser(PCA(rank=4, row_modes=[2]).fit(X).decompress(), X) == pytest.approx(best, rel=1e-5)
