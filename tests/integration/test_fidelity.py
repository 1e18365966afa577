"""Fidelity on captures of an independent physically based renderer (Mitsuba 3).

The error budget of ``bench/fidelity.py`` at the smallest size, with stated bounds per rig
kind: the oracle's floor, model capacity (true geometry, exact BSDF samples), extraction
(true geometry, extracted samples) and the real chain (registration's own mesh and atlas).
Ground truth is Mitsuba's ``bsdf.eval``; the bounds tighten towards the issue's goals
(BRDF median < 5 %, relighting < 5 % dome / < 10 % coaxial, no negative reflectance) as
the chain improves, and each is set a margin above what was measured (see the closing
note of the change that set it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.support import fidelity as F
from tests.support.pbr import cached_pbr_capture, load_pbr_ground_truth

pytestmark = pytest.mark.slow

#: Small captures (rendered once per machine into the PBR cache).
CAPTURES = F.SIZES["ci"]
FOOTPRINT = F.FOOTPRINT["ci"]


class Budget:
    def __init__(self, rig: str, work: Path) -> None:
        self.rig = rig
        self.manifest = cached_pbr_capture(rig, **CAPTURES[rig])  # type: ignore[arg-type]
        self.gt = load_pbr_ground_truth(self.manifest.parent)
        self.capture = F.load_capture(self.manifest)
        self.work = work
        side = F.auto_atlas(self.gt, self.capture, FOOTPRINT)
        self.true = F.true_geometry(self.gt, self.capture, side)
        self.store = F.extract_store(self.true, self.manifest, work / "true.zarr")
        self._reg: tuple[F.Geometry, Any] | None = None

    def registered(self) -> tuple[F.Geometry, Any]:
        if self._reg is None:
            geom = F.registered_geometry(self.capture, self.manifest,
                                         texel_footprint=FOOTPRINT)
            self._reg = geom, F.extract_store(geom, self.manifest, self.work / "reg.zarr")
        return self._reg


@pytest.fixture(scope="module", params=list(CAPTURES))
def budget(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Budget:
    return Budget(request.param, tmp_path_factory.mktemp(f"fidelity-{request.param}"))


def _microfacet(train: Any, n: int) -> Any:
    from fitting.microfacet import Microfacet

    return Microfacet().fit(train, n_texels=n)


#: Stated bounds per rig kind: the microfacet material (the default fit) on the CI-size
#: captures, a margin above what was measured (in the comments: BRDF median, relighting
#: median). ``oracle``: the relighting path's own floor (true mesh and BSDF); then BRDF
#: median relative error and held-out relighting relative RMS per level. Relighting at
#: capacity is bounded by the atlas (texels of 2×2 pixels lose the texture's detail: the
#: true BSDF averaged per texel relights to 22 % on the planar swatch); the dome's and the
#: coaxial scanner's chain is bounded by registration at this size (surface 1.2 % of the
#: object off, normals 18°: the metal's highlights land elsewhere). Registration is
#: reproducible at 1 thread with the chart atlas (issue 12; dome chain 29 %, 94 % with it).
#: Measured 2026-12-24 with the unseen-peak rule (``roughness_slack``; before it: dome
#: extraction 15.7 %, 31 %, coaxial 14.9 %, 47 %, and held-out p90 outliers up to 265 %).
BOUNDS: dict[str, dict[str, Any]] = {
    "dome": {"oracle": 0.09,                  # 5.4 %
             "capacity": (0.07, 0.34),        # 3.8 %, 26 %
             "extraction": (0.21, 0.40),      # 16.3 %, 33 %
             "chain": (0.42, 1.1)},           # 29 %, 94 %
    "planar": {"oracle": 0.09,                # 5.4 %
               "capacity": (0.03, 0.28),      # 0.8 %, 22.4 %
               "extraction": (0.09, 0.28),    # 5.7 %, 22.9 %
               "chain": (0.09, 0.29)},        # 5.7 %, 23.2 %
    "coaxial": {"oracle": 0.12,
                "capacity": (0.05, 0.48),     # 1.6 %, 37 %
                "extraction": (0.21, 0.58),   # 16.1 %, 52 %
                "chain": (0.45, 1.2)},        # 31–33 %, 84–97 % (registration varies by run)
}


def _check(budget: Budget, level: str, r: F.LevelResult) -> None:
    brdf, relight = BOUNDS[budget.rig][level]  # type: ignore[misc]
    print(budget.rig, level, r.row())
    assert r.brdf["median"] < brdf, (level, r.brdf)
    assert r.relight["rel_rms"] < relight, (level, r.relight)
    assert r.brdf["negative"] == 0.0, "negative reflectance predicted"


def test_oracle_floor(budget: Budget) -> None:
    """The true mesh and BSDF relit like a material: what the measurement itself allows."""
    images = F.heldout_images(budget.gt, budget.store, budget.true.capture,
                              budget.manifest)[:8]
    assert images, "no held-out images"
    o = F.relight_errors(budget.gt, budget.true, images, None)
    print(budget.rig, "oracle", o["rel_rms"], o["rel_rms_p90"])
    assert o["rel_rms"] < BOUNDS[budget.rig]["oracle"], o


def test_capacity(budget: Budget) -> None:
    """True geometry, exact BSDF values at the extracted (texel, ωi, ωo): the model alone."""
    r = F.evaluate_level("capacity", budget.gt, budget.true, budget.store, budget.manifest,
                         _microfacet, exact=True, max_heldout_images=8, max_texels=1500)
    _check(budget, "capacity", r)


def test_extraction(budget: Budget) -> None:
    """True geometry, extracted samples: adds radiometry, visibility, footprints, noise."""
    r = F.evaluate_level("extraction", budget.gt, budget.true, budget.store, budget.manifest,
                         _microfacet, max_heldout_images=8, max_texels=1500)
    _check(budget, "extraction", r)


def test_chain(budget: Budget) -> None:
    """Registration's own mesh and atlas (known poses), extracted samples: the service's chain."""
    geom, store = budget.registered()
    r = F.evaluate_level("chain", budget.gt, geom, store, budget.manifest, _microfacet,
                         max_heldout_images=8, max_texels=1500)
    _check(budget, "chain", r)
    assert np.isfinite(r.relight["rel_rms_p90"])
