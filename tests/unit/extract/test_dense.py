"""Dense tensor X[view, light, texel, channel] + mask vs the irregular samples."""

from __future__ import annotations

import numpy as np

from acquisition.samples_store import DenseTensor

from .conftest import Run


def test_dense_matches_samples(planar: Run) -> None:
    dense = planar.store.dense()
    assert dense is not None and planar.report.dense is not None
    nv, nl, t, c = dense.shape
    assert (nv, nl, t, c) == (4, 3, len(planar.texels), 3)
    x, mask = dense.read()
    s, img = planar.store.read_all()
    ids = dense.image_ids
    good = s.weight > 0
    assert int(mask.sum()) == int(good.sum())
    lut = {int(ids[v, li]): (v, li) for v in range(nv) for li in range(nl)}
    vv = np.array([lut[int(i)][0] for i in img[good]])
    ll = np.array([lut[int(i)][1] for i in img[good]])
    tt = s.texel[good]
    np.testing.assert_array_equal(x[vv, ll, tt], s.value[good])
    assert mask[vv, ll, tt].all()
    assert (x[~mask] == 0).all()
    wo, wi = dense.directions()
    np.testing.assert_allclose(wo[vv, tt], s.wo[good], atol=1e-5)
    np.testing.assert_allclose(wi[ll, tt], s.wi[good], atol=1e-5)
    # chunked by texel, a texel range reads the same
    lo, hi = dense.chunks()[-1]
    xb, mb = dense.read(lo, hi)
    np.testing.assert_array_equal(xb, x[:, :, lo:hi])
    assert dense.chunk_texels <= 4096
    hold = dense.holdout_mask
    assert hold.sum() == len(planar.store.holdout_images)
    assert DenseTensor.open(planar.store.path).shape == dense.shape
