"""Per-image held-out errors: what a pooled SER hides."""

from __future__ import annotations

import numpy as np
import pytest

from fitting.metrics import per_group_errors, ser
from service.jobs.fits import quality_warnings


def test_per_group_errors_exact_values() -> None:
    y = np.ones((6, 3))
    p = y.copy()
    p[:3] *= 1.1  # group 0 off by 10 %, group 1 exact
    e = per_group_errors(p, y, [0, 0, 0, 1, 1, 1])
    assert [g["rel_rms"] for g in e["groups"]] == pytest.approx([0.1, 0.0])
    assert [g["rel_l1"] for g in e["groups"]] == pytest.approx([0.1, 0.0])
    assert e["rel_rms_median"] == pytest.approx(0.05)
    assert e["rel_rms_max"] == pytest.approx(0.1)
    assert e["rel_rms"] == pytest.approx(np.sqrt(ser(p, y)))
    assert e["negative_fraction"] == 0.0


def test_a_bright_outlier_cannot_hide_that_most_images_are_wrong() -> None:
    """A pooled SER is dominated by the brightest entries (issue 11: 0.1 % of the entries
    carried 42 % of the squared values); the median over images is not."""
    rng = np.random.default_rng(0)
    y = rng.uniform(0.1, 0.2, size=(1000, 3))
    y[0] = 100.0  # one very bright, well-predicted entry in image 0
    p = y * 1.5
    p[0] = y[0]
    img = np.arange(1000) % 10
    e = per_group_errors(p, y, img)
    assert ser(p, y) < 0.05
    assert e["rel_rms_median"] == pytest.approx(0.5, rel=1e-6)


def test_weights_and_negative_fraction() -> None:
    y = np.ones((4, 3))
    p = np.array([[1.0] * 3, [-1.0] * 3, [1.0] * 3, [1.0] * 3])
    e = per_group_errors(p, y, [0, 0, 1, 1], weight=[1.0, 0.0, 1.0, 1.0])
    assert e["groups"][0]["rel_rms"] == 0.0  # the negative row has weight 0
    assert e["negative_fraction"] == pytest.approx(0.25)


def test_quality_warnings() -> None:
    per = per_group_errors(np.ones((4, 3)) * 1.5, np.ones((4, 3)), [0, 0, 1, 1])
    w = quality_warnings({"heldout": {"per_image": per}}, 0.25)
    assert len(w) == 1 and "held-out relative RMS 0.5" in w[0] and "above 0.25" in w[0]
    assert quality_warnings({"heldout": {"per_image": per}}, 0.6) == []
    assert "unknown" in quality_warnings({"heldout": None}, 0.25)[0]


def test_quality_warnings_judge_a_dense_models_viewer_material_too() -> None:
    """A dense model: its values at the captured pairs and the interpolated material the
    viewer draws are judged apart, each warning saying which."""
    bad = per_group_errors(np.ones((4, 3)) * 1.5, np.ones((4, 3)), [0, 0, 1, 1])
    good = per_group_errors(np.ones((4, 3)) * 1.1, np.ones((4, 3)), [0, 0, 1, 1])
    w = quality_warnings({"heldout": {"per_image": good,
                                      "interpolated": {"ser": 0.2, "rms": 0.5,
                                                       "per_image": bad}}}, 0.25)
    assert len(w) == 1 and "the material the viewer draws" in w[0] and "0.5" in w[0]
    w = quality_warnings({"heldout": {"per_image": bad,
                                      "interpolated": {"ser": 0.0, "rms": 0.1,
                                                       "per_image": good}}}, 0.25)
    assert len(w) == 1 and "the model at the captured directions" in w[0]
    assert quality_warnings({"heldout": {"per_image": good,
                                         "interpolated": {"ser": 0.0, "rms": 0.1,
                                                          "per_image": good}}}, 0.25) == []
