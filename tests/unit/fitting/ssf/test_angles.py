from __future__ import annotations

import numpy as np
import pytest

from fitting.ssf.angles import half_difference, make_axes


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    v[:, 2] = np.abs(v[:, 2])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_half_difference_known_cases() -> None:
    z = np.array([[0.0, 0.0, 1.0]])
    th, td, pd, ci = half_difference(z, z, False)
    assert th[0] == pytest.approx(0.0) and td[0] == pytest.approx(0.0) and ci[0] == 1.0
    wi = np.array([[np.sin(0.6), 0.0, np.cos(0.6)]])
    wo = np.array([[-np.sin(0.6), 0.0, np.cos(0.6)]])  # mirror pair: h = z, θd = θi
    th, td, pd, ci = half_difference(wi, wo, False)
    assert th[0] == pytest.approx(0.0, abs=1e-7) and td[0] == pytest.approx(0.6)


def test_half_difference_reconstructs_directions() -> None:
    """Rotating d back by (θh, φh) gives wi; swapping wi and wo (reciprocity) keeps the angles."""
    rng = np.random.default_rng(0)
    wi, wo = _unit(rng, 1000), _unit(rng, 1000)
    th, td, pd, ph, _ = half_difference(wi, wo, True)
    assert np.all((pd >= 0) & (pd < np.pi)) and np.all((ph >= 0) & (ph < 2 * np.pi))
    h = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
    ref = (wi + wo) / np.linalg.norm(wi + wo, axis=1, keepdims=True)
    np.testing.assert_allclose(h, ref, atol=1e-9)
    np.testing.assert_allclose(np.cos(td), (wi * ref).sum(1), atol=1e-9)
    swapped = half_difference(wo, wi, True)
    for a, b in zip((th, td, ph), (swapped[0], swapped[1], swapped[3]), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)
    # φd of the swapped pair differs by π before folding: equal after it (mod π)
    diff = np.abs(np.mod(pd - swapped[2] + np.pi / 2, np.pi) - np.pi / 2)
    assert diff.max() < 1e-6


def test_taps_linear_in_warped_coordinate_and_periodic() -> None:
    th, _, pd = make_axes((9, 5, 8), False)
    a = np.linspace(0, np.pi / 2, 101)
    lo, hi, alpha = th.taps(a)
    f = th.positions() ** 0.5  # linear in u = sqrt(θh): reproduced exactly
    np.testing.assert_allclose((1 - alpha) * f[lo] + alpha * f[hi], np.sqrt(a), atol=1e-12)
    lo, hi, alpha = pd.taps(np.array([0.0, np.pi - 1e-9, np.pi * 7 / 16]))
    assert lo.tolist() == [0, 7, 3] and hi.tolist() == [1, 0, 4]
    np.testing.assert_allclose(alpha, [0.0, 1.0, 0.5], atol=1e-6)


def test_knot_counts_validated() -> None:
    with pytest.raises(ValueError, match="4 counts"):
        make_axes((8, 8, 8), True)
    with pytest.raises(ValueError, match="at least 3"):
        make_axes(2, False)
    with pytest.raises(ValueError, match="at most 65535"):  # a fit stores lo as uint16
        make_axes((24, 12, 65536), False)
    assert make_axes((24, 12, 65535), False)[2].knots == 65535
