"""``info["snapshot"]`` of an SSF fit is the sweep the callback was told about."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from fitting import metrics
from fitting.ssf import SSF
from tests.unit.fitting.ssf import synthetic as sy


def test_each_sweeps_snapshot_predicts_its_heldout_error() -> None:
    rng = np.random.default_rng(3)
    scene = sy.make_scene((sy.PLASTIC, sy.METAL), 8, 2, rng)
    light, cam = sy.images(rng, 40)
    cap = sy.capture(scene, light, cam, rng, visible=0.8, noise=0.05)
    train, test = sy.split_images(cap, np.arange(0, 40, 5))
    seen: list[tuple[int, float, dict[str, Any]]] = []

    def callback(it: int, info: dict[str, Any]) -> bool:
        seen.append((it, float(info["eval_ser"]), info["snapshot"]()))
        return it == 4  # stops: the model's own state is then the 4th sweep

    model = SSF(components=3, max_iter=10, tol=0.0).fit(train.samples, callback=callback,
                                                        eval_set=test.samples)
    assert [it for it, _, _ in seen] == [1, 2, 3, 4]
    held = test.samples
    for it, err, snap in seen:
        again = SSF.from_arrays(snap)
        assert again.n_iter_ == it
        pred = again.predict(held.texel, held.wi, held.wo)
        assert metrics.ser(pred, held.value, held.weight[:, None]) == pytest.approx(err, rel=1e-9)
    np.testing.assert_array_equal(SSF.from_arrays(seen[-1][2]).coefficients_, model.coefficients_)
