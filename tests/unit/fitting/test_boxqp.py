"""Box-constrained 3-unknown least squares: exact against scipy's bounded solver."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from fitting.boxqp import boxqp3


def _problem(rng: np.random.Generator, t: int, k: int) -> tuple[np.ndarray, ...]:
    m = rng.normal(size=(t, 8, 3)) * rng.uniform(0.1, 3.0, size=(t, 1, 3))
    y = rng.normal(size=(t, 8, k)) + 0.5
    a = np.einsum("tni,tnj->tij", m, m)
    packed = a[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    b = np.einsum("tni,tnk->tik", m, y)
    const = np.einsum("tnk,tnk->tk", y, y)
    return m, y, packed, b, const


@pytest.mark.parametrize("hi", [np.inf, 0.7])
def test_matches_scipy_bounded_least_squares(hi: float) -> None:
    rng = np.random.default_rng(0)
    m, y, packed, b, const = _problem(rng, 200, 3)
    theta, obj = boxqp3(packed, b, const, 0.0, hi)
    for t in range(200):
        for k in range(3):
            ref = lsq_linear(m[t], y[t, :, k], bounds=(0.0, hi), method="bvls", tol=1e-12)
            assert theta[t, :, k] == pytest.approx(ref.x, abs=1e-7)
            assert obj[t, k] == pytest.approx(float(np.sum((m[t] @ ref.x - y[t, :, k]) ** 2)),
                                              rel=1e-8, abs=1e-10)
    assert (theta >= 0).all() and (theta <= hi).all()


def test_singular_rows_and_per_entry_bounds() -> None:
    packed = np.array([[1.0, 1.0, 0.0, 1.0, 0.0, 0.0]])  # rank 1 in (x0, x1), x2 unseen
    b = np.array([[[2.0], [2.0], [0.0]]])
    theta, obj = boxqp3(packed, b, np.array([[4.0]]), 0.0, np.array([[[0.5], [10.0], [1.0]]]))
    assert theta[0, 0, 0] + theta[0, 1, 0] == pytest.approx(2.0)
    assert theta[0, 0, 0] <= 0.5 and obj[0, 0] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="bounds"):
        boxqp3(packed, b, np.array([[4.0]]), 1.0, 0.5)
