"""A capture's ``ssf`` fit on its registry defaults generalises to held-out images of the
planar rig (issue #14).

The capture comes from the project's ray-casting renderer (``acquisition.synthetic``: matte,
GGX plastic and anisotropic GGX brushed metal with α 0.08 × 0.35, blended per texel), not
from the SSF's family, and goes through the real extraction (ground-truth texel map, so no
registration), held out by whole images as the extract job holds them out. Every texel of
the flat swatch sees the same ~29 direction pairs, one per training image; one held-out
image (26) looks along the brushed metal's wide α_y lobe.

Measured here (16 × 16 texels, 64 px images, 7 284 training samples, 28 per texel): on the
old defaults (isotropic, D = 3) held-out SER 0.887 with train SER 0.076: the isotropic model
fits the φh dependence into (θh, θd, φd) at those few direction pairs and mispredicts in
between. On the defaults (anisotropic, D = 4) held-out 0.060, train 0.009. On the larger
registered tiny capture (3 136 texels) the same change took held-out SER from 0.69 to 0.058.
"""

from __future__ import annotations

import numpy as np
import pytest

from acquisition.extract import ExtractOptions, extract
from acquisition.manifest import parse_manifest, resolve
from acquisition.samples_store import SampleStore
from acquisition.synthetic import load_ground_truth, render_capture
from acquisition.synthetic_texels import texel_map_from_ground_truth
from fitting import metrics, registry
from fitting.samples import Samples

#: Held-out SER bound on the defaults: measured 0.060 (old defaults 0.887).
HELDOUT_SER_BOUND = 0.2


@pytest.fixture(scope="module")
def planar(tmp_path_factory: pytest.TempPathFactory) -> tuple[Samples, Samples, int]:
    root = tmp_path_factory.mktemp("ssf-planar")
    manifest = render_capture("planar", root / "capture", size="tiny", seed=1, image_size=64,
                              registration=False)
    gt = load_ground_truth(manifest.parent)
    m, problems = parse_manifest(manifest.read_bytes())
    assert m is not None, problems
    extract(resolve(m), texel_map_from_ground_truth(gt, 16), gt.vertices, gt.triangles,
            lambda rel: manifest.parent / rel, root / "samples.zarr",
            ExtractOptions.from_params({}))  # the extract job's defaults (10 % held out)
    store = SampleStore.open(root / "samples.zarr")
    train, _ = store.read_all(holdout=False)
    held, _ = store.read_all(holdout=True)
    assert len(store.holdout_images) >= 2 and len(held) > 0
    return train.take(train.weight > 0), held.take(held.weight > 0), store.n_texels


def test_planar_ssf_on_the_defaults_generalises_to_held_out_images(
        planar: tuple[Samples, Samples, int]) -> None:
    train, held, n_texels = planar
    assert len(train) / len(np.unique(train.texel)) > 20  # every texel seen by most images
    model = registry.make_model("ssf", {}).fit(train, n_texels=n_texels)
    pred = model.predict(held.texel, held.wi, held.wo)
    heldout = metrics.ser(pred, held.value, held.weight[:, None])
    train_ser = model.history_[-1]["ser"]
    print(f"planar ssf on the defaults: held-out SER {heldout:.3f}, train {train_ser:.3f}, "
          f"{model.n_iter_} sweeps")
    assert heldout < HELDOUT_SER_BOUND, (heldout, train_ser)
    assert np.isfinite(pred).all()
