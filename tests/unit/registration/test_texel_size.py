"""The automatic texel size: samples per texel set by the rig, the texel side chosen for a
target of pixel observations (never below one pixel footprint), and the samples to expect."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from acquisition.extract import ExtractOptions, extract, with_cameras
from acquisition.registration.geometry import Camera
from acquisition.registration.texel_size import (
    CAP_MARGIN,
    MAX_TEXEL_FOOTPRINT,
    MIN_CAPPED_TEXELS,
    TexelCap,
    refit_side,
    texel_budget,
    texel_footprint_for,
)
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
    b = _budget(dome, texel_footprint=1.0)
    gt = load_ground_truth(dome)
    cam = next(iter(gt.cameras.values()))
    f = cam["K"][0][0]
    # views at 0.6 m look at a blob of radius ~0.1 m: the frontal footprint is (d / f)
    # with d between 0.5 and 0.6 m
    assert 0.5 / f < b["pixel_footprint_m"] < 0.6 / f
    side = math.sqrt(b["surface_area_m2"]) / b["pixel_footprint_m"]
    assert b["texels"] == pytest.approx(side**2, abs=1)
    assert b["atlas_resolution"] % 8 == 0
    assert not b["texel_footprint_automatic"] and b["target_observations_per_texel"] is None
    # texels twice the footprint's side: a quarter of the texels, half the atlas side
    b2 = _budget(dome, texel_footprint=2.0)
    assert b2["texels"] == pytest.approx(b["texels"] / 4, rel=0.01)
    assert b2["atlas_resolution"] == pytest.approx(b["atlas_resolution"] / 2, abs=8)
    # what to expect does not depend on the texel size
    assert b2["expected_samples_per_texel"] == b["expected_samples_per_texel"]


def test_automatic_texel_side_meets_the_target(dome: Path) -> None:
    """The default side gives the median observed point ``target`` pixel observations;
    a larger target gives larger texels, one below a single image's worth stops at one
    pixel footprint, and a given ``texel_footprint`` wins over any target."""
    one = _budget(dome, texel_footprint=1.0)
    n = one["expected_samples_per_texel"]["median"]
    assert n >= 2  # 48 images: a surface point is seen lit by several
    for target in (4 * n, 36 * n):
        b = _budget(dome, target_observations=target)
        assert b["texel_footprint_automatic"]
        assert b["texel_footprint"] == pytest.approx(math.sqrt(target / n), rel=1e-9)
        assert b["expected_observations_per_texel"] == pytest.approx(target, rel=1e-9)
        assert b["texels"] == pytest.approx(one["texels"] / b["texel_footprint"]**2, rel=0.01)
    assert _budget(dome, target_observations=0.5 * n)["texel_footprint"] == 1.0
    assert _budget(dome, target_observations=1e6)["texel_footprint"] == MAX_TEXEL_FOOTPRINT
    given = _budget(dome, texel_footprint=3.0, target_observations=1e6)
    assert given["texel_footprint"] == 3.0 and not given["texel_footprint_automatic"]


def test_texel_footprint_for() -> None:
    assert texel_footprint_for(9.0, 144.0) == pytest.approx(4.0)
    assert texel_footprint_for(400.0, 144.0) == 1.0  # never below a pixel
    assert texel_footprint_for(0.0, 144.0) == MAX_TEXEL_FOOTPRINT  # nothing seen: coarsest
    assert texel_footprint_for(1e-6, 144.0) == MAX_TEXEL_FOOTPRINT


def test_expected_samples_per_texel_agree_with_the_extraction(dome: Path, tmp_path: Path) -> None:
    """The estimate the report states is the number of images that see a surface point lit;
    the extraction on the true surface gives, at two texel sizes a factor 2 apart (a
    quarter of the texels), the same median over observed texels within 30 %, the same mean
    within 30 % and the same unobserved fraction within 0.1: one sample per image and
    texel, whatever the texel's size."""
    b = _budget(dome)
    exp = b["expected_samples_per_texel"]
    gt = load_ground_truth(dome)
    cap = load(dome / "manifest.json")
    poses = {v: np.asarray(c["cam_from_world"]) for v, c in gt.cameras.items()}
    measured = {}
    for side in (32, 64):
        texels = texel_map_from_ground_truth(gt, side)
        out = tmp_path / f"s{side}.zarr"
        extract(with_cameras(cap, poses), texels, gt.vertices, gt.triangles, files_of(dome),
                out, ExtractOptions(holdout_fraction=0.0, dense=False))
        counts = SampleStore.open(out).counts(weighted=True)
        measured[side] = (len(texels), float(np.median(counts[counts > 0])),
                          float(counts.mean()), float(np.mean(counts == 0)))
    assert measured[64][0] > 3 * measured[32][0]  # the finer atlas has ~4× the texels
    for side, (_n, median, mean, unobserved) in measured.items():
        assert exp["median"] == pytest.approx(median, rel=0.3), (side, exp, measured)
        assert exp["mean"] == pytest.approx(mean, rel=0.3), (side, exp, measured)
        assert exp["unobserved_fraction"] == pytest.approx(unobserved, abs=0.1), (side, exp)
    # expected samples: texels × mean samples per texel
    assert b["expected_samples"] == pytest.approx(b["texels"] * exp["mean"], rel=1e-3)


def test_refit_side() -> None:
    assert refit_side(10_000, 2_500, 64) == 128
    assert refit_side(10_000, 10_000, 64) == 64
    assert refit_side(10, 10**9, 64) == 32  # clamped


def test_automatic_atlas_grows_until_its_charts_fit() -> None:
    """Large automatic texels on a mesh of many charts: the side doubles until every chart
    and its gutter fit; a given ``atlas_resolution`` is kept and fails as before."""
    import open3d as o3d

    from acquisition.registration.errors import RegistrationError
    from acquisition.registration.geometry import Mesh
    from acquisition.registration.options import RegistrationOptions
    from acquisition.registration.pipeline import _fitting_atlas

    sphere = o3d.geometry.TriangleMesh.create_sphere(0.1, resolution=20)
    v = np.asarray(sphere.vertices)
    v *= 1 + 0.15 * np.random.default_rng(0).random((len(v), 1))  # bumps: ~60 charts
    sphere.vertices = o3d.utility.Vector3dVector(v)
    mesh = Mesh.from_legacy(sphere)
    out, info, side = _fitting_atlas(mesh, 16, RegistrationOptions())
    assert side == 32 and info["grown_from"] == 16 and info["charts"] > 30
    assert out.triangle_uvs is not None and 0 <= out.triangle_uvs.min() <= out.triangle_uvs.max() <= 1
    _, info, side = _fitting_atlas(mesh, 64, RegistrationOptions())
    assert side == 64 and "grown_from" not in info
    with pytest.raises(RegistrationError, match="do not fit"):
        _fitting_atlas(mesh, 16, RegistrationOptions(atlas_resolution=16))


def test_a_memory_cap_grows_the_automatic_texels(dome: Path) -> None:
    """The cap function gets the mean samples per texel the capture will give; an automatic
    count over it becomes CAP_MARGIN × the cap with larger texels (past the automatic
    maximum if need be); a given texel size, a count under the cap, or a cap below the
    floor leave the texels as they were, the last with the cap in the report."""
    free = _budget(dome, target_observations=1.0)  # one footprint: the most texels
    assert free["texel_cap"] is None and free["texels"] > 2 * MIN_CAPPED_TEXELS
    seen: list[float] = []

    def cap(texels: int):  # type: ignore[no-untyped-def]
        def fn(spt: float) -> TexelCap:
            seen.append(spt)
            return TexelCap(texels, "a test's fits")
        return fn

    want = max(MIN_CAPPED_TEXELS, free["texels"] // 3)
    b = _budget(dome, target_observations=1.0, texel_cap=cap(want))
    assert seen == [pytest.approx(free["expected_samples_per_texel"]["mean"])]
    assert b["texels"] == pytest.approx(CAP_MARGIN * want, abs=1)
    assert b["texel_footprint"] == pytest.approx(
        math.sqrt(free["texels"] / (CAP_MARGIN * want)), rel=1e-3)
    assert b["texel_cap"] == {"texels": want, "reason": "a test's fits", "applied": True,
                              "uncapped_texels": free["texels"],
                              "uncapped_texel_footprint": 1.0}
    assert b["expected_samples"] == pytest.approx(
        b["texels"] * free["expected_samples_per_texel"]["mean"], rel=1e-3)
    assert b["atlas_resolution"] < free["atlas_resolution"]
    # under the cap, or a given size: untouched
    assert _budget(dome, target_observations=1.0,
                   texel_cap=cap(10 * free["texels"]))["texels"] == free["texels"]
    given = _budget(dome, texel_footprint=1.0, texel_cap=cap(want))
    assert given["texels"] == free["texels"] and given["texel_cap"] is None
    # below the floor: reported, not applied
    low = _budget(dome, target_observations=1.0, texel_cap=cap(100))
    assert low["texels"] == free["texels"] and low["texel_cap"]["applied"] is False


def test_the_registration_keeps_its_texels_under_a_cap(dome: Path) -> None:
    """A whole registration (known poses, chart atlas) with a cap: the texel map has at most
    the cap's texels, and the report carries the cap."""
    from acquisition.registration import RegistrationOptions, register

    cap, files = load(dome / "manifest.json"), files_of(dome)
    opts = RegistrationOptions(target_triangles=2000, mvs=False, hull_resolution=48,
                               target_observations_per_texel=1.0)
    free = register(cap, files, opts)
    limit = max(MIN_CAPPED_TEXELS, len(free.texels) // 3)
    capped = register(cap, files, opts,
                      texel_cap=lambda spt: TexelCap(limit, "a test's fits"))
    assert len(free.texels) > limit >= len(capped.texels) > 0.6 * limit
    atlas = capped.report["atlas"]
    assert atlas["texel_cap"]["applied"] and atlas["texel_cap"]["texels"] == limit
    assert atlas["texels"] == len(capped.texels)
    assert not any("will be refused" in w for w in capped.report["warnings"])
