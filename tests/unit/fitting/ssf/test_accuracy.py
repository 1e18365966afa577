"""Accuracy of the SSF fit on procedural SVBRDFs, held out by whole images.

Relative RMS is ``rms(pred, ref) / rms(ref)``. Each test names its tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest

from fitting import metrics
from fitting.ssf import SSF
from tests.unit.fitting.ssf import synthetic as sy

NOISE_FLOOR_FACTOR = 1.2  # dense: held-out rel. RMS vs noisy values <= 1.2 x noise floor
SPATIAL_GAIN = 0.7  # sparse: error with the spatial term <= 0.7 x error without (>= 30% lower)
ANISO_MAX_D4 = 0.10  # anisotropic texels: rel. RMS vs clean with D = 4
ANISO_MIN_RATIO = 3.0  # ... and D = 3 at least 3x worse


def rel_rms(pred: np.ndarray, ref: np.ndarray) -> float:
    return metrics.rms(pred, ref) / metrics.rms(np.zeros_like(ref), ref)


def predict(model: SSF, cap: sy.Capture) -> np.ndarray:
    return model.predict(cap.samples.texel, cap.samples.wi, cap.samples.wo)


def test_dense_noisy_reaches_noise_floor() -> None:
    rng = np.random.default_rng(1)
    scene = sy.make_scene((sy.PLASTIC, sy.METAL, sy.PAINT), 12, 3, rng)
    light, cam = sy.images(rng, 160)
    cap = sy.capture(scene, light, cam, rng, visible=0.8, noise=0.05)
    train, test = sy.split_images(cap, np.arange(0, 160, 5))
    model = SSF(components=4, max_iter=30).fit(train.samples, eval_set=test.samples)
    noisy = test.samples.value
    err = rel_rms(predict(model, test), noisy)
    floor = rel_rms(test.clean, noisy)
    print(f"dense: held-out rel RMS {err:.4f}, noise floor {floor:.4f}, ratio {err / floor:.3f}")
    assert err <= NOISE_FLOOR_FACTOR * floor
    assert model.history_[-1]["eval_ser"] == pytest.approx(metrics.ser(predict(model, test), noisy))


@pytest.mark.parametrize("coaxial", [False, True], ids=["dome", "coaxial"])
def test_sparse_spatial_term_helps(coaxial: bool) -> None:
    """~30 samples per texel, materials repeated in non-adjacent patches."""
    rng = np.random.default_rng(2)
    scene = sy.make_scene((sy.PLASTIC, sy.METAL, sy.PAINT), 20, 4, rng)
    light, cam = sy.images(rng, 60, coaxial=coaxial)
    cap = sy.capture(scene, light, cam, rng, visible=0.7, noise=0.05)
    train, test = sy.split_images(cap, np.arange(0, 60, 5))
    per_texel = len(train.samples) / scene.n_texels
    assert 25 <= per_texel <= 35
    errs = {}
    for lam in (0.0, 1.0):
        model = SSF(components=4, max_iter=30, lambda_spatial=lam, landmarks=48)
        model.fit(train.samples, n_texels=scene.n_texels)
        errs[lam] = rel_rms(predict(model, test), test.clean)
    print(
        f"sparse {'coaxial' if coaxial else 'dome'} ({per_texel:.1f}/texel): held-out rel RMS "
        f"vs truth {errs[0.0]:.4f} (lambda_s=0) -> {errs[1.0]:.4f} (lambda_s=1), "
        f"ratio {errs[1.0] / errs[0.0]:.3f}"
    )
    assert errs[1.0] <= SPATIAL_GAIN * errs[0.0]


def test_anisotropic_highlight_needs_phi_h() -> None:
    rng = np.random.default_rng(3)
    scene = sy.make_scene((sy.BRUSHED, sy.PLASTIC), 8, 4, rng, tilt=0.2)
    light, cam = sy.images(rng, 300, specular=0.7)
    cap = sy.capture(scene, light, cam, rng, visible=0.8, noise=0.02)
    train, test = sy.split_images(cap, np.arange(0, 300, 5))
    brushed = scene.label[test.samples.texel] == 0
    errs = {}
    for aniso in (False, True):
        model = SSF(components=4, anisotropic=aniso, max_iter=30).fit(train.samples)
        errs[aniso] = rel_rms(predict(model, test)[brushed], test.clean[brushed])
    print(
        f"anisotropic texels: held-out rel RMS vs truth D=3 {errs[False]:.4f}, "
        f"D=4 {errs[True]:.4f}, ratio {errs[False] / errs[True]:.1f}"
    )
    assert errs[True] <= ANISO_MAX_D4
    assert errs[False] >= ANISO_MIN_RATIO * errs[True]
