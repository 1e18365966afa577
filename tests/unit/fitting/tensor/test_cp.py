"""CP-ALS by the dimension tree takes the iterates of plain one-mode-at-a-time ALS."""

from __future__ import annotations

import numpy as np
import pytest

from fitting.tensor import cp as C


def _plain_als(X: np.ndarray, rank: int, n_iter: int, init: list[np.ndarray]
               ) -> tuple[np.ndarray, list[np.ndarray]]:
    """The textbook sweep: each mode's MTTKRP from the whole tensor (C.mttkrp), in order."""
    factors, weights = C._normalise([U.copy() for U in init], np.ones(rank))
    for _ in range(n_iter):
        factors[0], weights = factors[0] * weights, np.ones(rank)
        grams = [U.T @ U for U in factors]
        for n in range(X.ndim):
            H = np.ones((rank, rank))
            for m in range(X.ndim):
                if m != n:
                    H = H * grams[m]
            factors[n] = np.linalg.lstsq(H, C.mttkrp(X, factors, n).T, rcond=None)[0].T
            grams[n] = factors[n].T @ factors[n]
        factors, weights = C._normalise(factors, weights)
    return weights, factors


@pytest.mark.parametrize("shape", [(9, 4), (5, 6, 7), (4, 3, 5, 2), (3, 4, 2, 3, 2), (2, 40, 3)])
def test_dimension_tree_equals_plain_als(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(len(shape))
    X = rng.standard_normal(shape)
    init = C.cp_init(X, 3, "random", rng)
    w, f, errs = C.cp_als(X, 3, 4, 0.0, [U.copy() for U in init])
    w_ref, f_ref = _plain_als(X, 3, 4, init)
    np.testing.assert_allclose(w, w_ref, rtol=1e-9)
    for U, V in zip(f, f_ref, strict=True):
        np.testing.assert_allclose(U, V, rtol=1e-8, atol=1e-10)
    # the error ALS reports from its last MTTKRP is the reconstruction's
    got = np.linalg.norm(X - C.cp_to_tensor(w, f)) / np.linalg.norm(X)
    assert errs[-1] == pytest.approx(got, rel=1e-9)


def test_split_balances_the_groups() -> None:
    assert C.split_modes((64, 64, 4096, 3)) == 2  # 4 096 + 12 288
    assert C.split_modes((36, 16, 573_725, 3)) == 2
    assert C.split_modes((1000, 2, 2)) == 1
    assert C.split_modes((5, 6)) == 1


def test_randomized_start_spans_the_leading_subspace() -> None:
    """The start CP takes on large unfoldings: two power passes find the exact leading
    singular subspace of a low-rank matrix with noise (all principal cosines > 0.999)."""
    from fitting.tensor.ops import leading_left_singular_vectors, randomized_left_singular_vectors

    rng = np.random.default_rng(0)
    A = rng.standard_normal((300, 6)) * [50, 40, 30, 20, 10, 5] @ rng.standard_normal((6, 2000))
    A += 0.1 * rng.standard_normal(A.shape)
    U = randomized_left_singular_vectors(A, 6, power=2)
    exact = leading_left_singular_vectors(A, 6)
    assert U.shape == (300, 6)
    np.testing.assert_allclose(U.T @ U, np.eye(6), atol=1e-10)
    cosines = np.linalg.svd(exact.T @ U, compute_uv=False)
    assert cosines.min() > 0.999, cosines
