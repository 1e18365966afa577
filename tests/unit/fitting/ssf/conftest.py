from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from tests.unit.fitting.ssf import synthetic as sy


@dataclass(frozen=True)
class Split:
    scene: sy.Scene
    train: sy.Capture
    test: sy.Capture


@pytest.fixture(scope="session")
def small() -> Split:
    """64 texels, 40 images, two materials, 2% noise: for the property tests."""
    rng = np.random.default_rng(11)
    scene = sy.make_scene((sy.PLASTIC, sy.METAL), 8, 4, rng)
    light, cam = sy.images(rng, 40)
    cap = sy.capture(scene, light, cam, rng, visible=0.8, noise=0.02)
    train, test = sy.split_images(cap, np.arange(0, 40, 5))
    return Split(scene, train, test)
