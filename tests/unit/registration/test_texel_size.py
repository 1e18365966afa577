"""The automatic texel size: one pixel's footprint per texel, and the samples to expect."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from acquisition.extract import ExtractOptions, extract, with_cameras
from acquisition.registration.geometry import Camera
from acquisition.registration.texel_size import refit_side, texel_budget
from acquisition.samples_store import SampleStore
from acquisition.synthetic import load_ground_truth, render_capture
from acquisition.synthetic_texels import texel_map_from_ground_truth
from tests.unit.registration.conftest import files_of, load


def _budget(root: Path, **kw: float) -> dict:
    gt = load_ground_truth(root)
    cap = load(root / "manifest.json")
    cams = {v: Camera(K=np.asarray(c["K"]), distortion=np.zeros(4),
                      cam_from_world=np.asarray(c["cam_from_world"]), width=c["width"],
                      height=c["height"]) for v, c in gt.cameras.items()}
    shots = [(im.view, cap.light_position(im)) for im in cap.images]
    return texel_budget(gt.vertices, gt.triangles, cams, shots, **kw)


@pytest.fixture(scope="module")
def dome(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_capture("dome", tmp_path_factory.mktemp("ts_dome"), size="tiny", seed=1,
                          n_views=8, n_lights=6, image_size=128, texture_size=128).parent


def test_texel_matches_the_pixel_footprint(dome: Path) -> None:
    b = _budget(dome)
    gt = load_ground_truth(dome)
    cam = next(iter(gt.cameras.values()))
    f = cam["K"][0][0]
    # views at 0.6 m look at a blob of radius ~0.1 m: the frontal footprint is (d / f)
    # with d between 0.5 and 0.6 m
    assert 0.5 / f < b["pixel_footprint_m"] < 0.6 / f
    side = math.sqrt(b["surface_area_m2"]) / b["pixel_footprint_m"]
    assert b["texels"] == pytest.approx(side**2, abs=1)
    assert b["atlas_resolution"] % 8 == 0
    # texels twice the footprint's side: a quarter of the texels, half the atlas side
    b2 = _budget(dome, texel_footprint=2.0)
    assert b2["texels"] == pytest.approx(b["texels"] / 4, rel=0.01)
    assert b2["atlas_resolution"] == pytest.approx(b["atlas_resolution"] / 2, abs=8)


def test_expected_samples_per_texel_agree_with_the_extraction(dome: Path, tmp_path: Path) -> None:
    """The estimate the report states is the median number of images that see a surface
    point lit; the extraction on the true surface gives the same within 30 %."""
    b = _budget(dome)
    gt = load_ground_truth(dome)
    cap = load(dome / "manifest.json")
    texels = texel_map_from_ground_truth(gt, 64)
    poses = {v: np.asarray(c["cam_from_world"]) for v, c in gt.cameras.items()}
    extract(with_cameras(cap, poses), texels, gt.vertices, gt.triangles, files_of(dome),
            tmp_path / "s.zarr", ExtractOptions(holdout_fraction=0.0, dense=False))
    counts = SampleStore.open(tmp_path / "s.zarr").counts(weighted=True)
    measured = float(np.median(counts[counts > 0]))
    expected = b["expected_samples_per_texel"]["median"]
    assert expected == pytest.approx(measured, rel=0.3), (expected, measured)


def test_refit_side() -> None:
    assert refit_side(10_000, 2_500, 64) == 128
    assert refit_side(10_000, 10_000, 64) == 64
    assert refit_side(10, 10**9, 64) == 32  # clamped
