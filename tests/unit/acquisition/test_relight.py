"""``acquisition.relight`` against the project's own ray-cast renderer, whose images are
exact: the true BRDF relit on the true mesh must reproduce them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from acquisition import relight as R
from acquisition.imageio import read_image
from acquisition.synthetic import load_ground_truth, render_capture
from acquisition.synthetic_texels import texel_map_from_ground_truth


def _scene(tmp: Path, rig: str) -> tuple[Any, R.Surface, Any]:
    manifest = render_capture(rig, tmp, size="tiny", seed=2, n_views=2, n_lights=2,
                              image_size=64, texture_size=128, registration=False)
    gt = load_ground_truth(manifest)
    tm = texel_map_from_ground_truth(gt)  # at the GT texture size: texel k ↔ GT texel ij
    gt_texel = tm.ij[:, 0].astype(np.int64) * gt.texture_size + tm.ij[:, 1]

    def predict(texel: np.ndarray, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        return np.asarray(gt.brdf(gt_texel[texel], wi, wo)) * np.clip(wi[:, 2:3], 0, None)

    surf = R.Surface(gt.vertices, gt.triangles, gt.triangle_uvs, tm)
    return gt, surf, (manifest.parent, predict)


def _photo(root: Path, view: str, light: str) -> np.ndarray:
    return read_image(root / "images" / f"{view}_{light}.exr").astype(np.float64)


@pytest.fixture(scope="module")
def planar(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, R.Surface, Any]:
    return _scene(tmp_path_factory.mktemp("relight_planar"), "planar")


@pytest.fixture(scope="module")
def dome(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, R.Surface, Any]:
    return _scene(tmp_path_factory.mktemp("relight_dome"), "dome")


def test_true_brdf_on_true_plane_reproduces_the_render(planar: tuple[Any, R.Surface, Any]) -> None:
    # a flat swatch: every texel's frame is the hit's frame, so with the nearest texel
    # and pixel-centre rays the relighting is the renderer's own shading, to float precision
    gt, surf, (root, predict) = planar
    for view, cam in gt.cameras.items():
        for lid, light in gt.lights.items():
            photo = _photo(root, view, lid)
            pred, hit = R.relight(surf, cam, np.asarray(light["position"]),
                                  np.asarray(light["intensity"]), predict, supersample=1,
                                  filter="nearest")
            assert hit.sum() > 0.2 * hit.size
            assert np.array_equal(hit, gt.cast(view)["hit"])
            assert np.all(pred[~hit] == 0)
            scale = float(photo[hit].max())
            assert np.max(np.abs(pred - photo)) < 1e-5 * scale, (view, lid)
            assert R.image_error(pred, photo, hit)["rel_rms"] < 1e-6


def test_relit_dome_matches_the_render_and_its_shadows(dome: tuple[Any, R.Surface, Any]) -> None:
    # a curved blob at 64 px with 128² texels: texel-centre frames (not the hit's
    # interpolated normal) move the sharp metal highlights, so only the bulk is bounded
    # (measured: nearest rel. L1 0.09-0.20, bilinear rel. RMS 0.22-0.43); cast shadows
    # must match the renderer's (dark where it is dark)
    gt, surf, (root, predict) = dome
    l1, rr = [], []
    for view, cam in gt.cameras.items():
        for lid, light in gt.lights.items():
            photo = _photo(root, view, lid)
            args = (surf, cam, np.asarray(light["position"]), np.asarray(light["intensity"]),
                    predict)
            pred, hit = R.relight(*args, supersample=1)
            near, _ = R.relight(*args, supersample=1, filter="nearest")
            rr.append(R.image_error(pred, photo, hit)["rel_rms"])
            l1.append(R.image_error(near, photo, hit)["rel_l1"])
            dark = hit & (photo.sum(axis=2) == 0)
            assert dark.sum() > 10
            assert np.mean(near[dark].sum(axis=1) < 0.05 * photo[hit].sum(axis=1).mean()) > 0.97
    assert np.median(l1) < 0.16 and max(l1) < 0.25, l1
    assert max(rr) < 0.5, rr


def test_supersampling_averages_subpixel_rays(planar: tuple[Any, R.Surface, Any]) -> None:
    gt, surf, (root, predict) = planar
    view, cam = next(iter(gt.cameras.items()))
    lid, light = next(iter(gt.lights.items()))
    args = (surf, cam, np.asarray(light["position"]), np.asarray(light["intensity"]), predict)
    one, hit = R.relight(*args, supersample=1)
    two, hit2 = R.relight(*args, supersample=2, exposure=2.0)
    assert np.array_equal(hit, hit2)
    inner = cv2.erode(hit.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    # the same image to within the texture's variation inside a pixel, twice as bright
    e = R.image_error(two / 2.0, one, inner)
    assert 0 < e["rel_rms"] < 0.2, e
    with pytest.raises(ValueError):
        R.relight(*args, supersample=0)


def test_side_by_side_picture() -> None:
    rng = np.random.default_rng(0)
    photo = rng.uniform(0.0, 2.0, (8, 10, 3))
    pred = photo.copy()
    pred[:4] *= 3.0  # top half: 200 % error, bottom: exact
    mask = np.ones((8, 10), dtype=bool)
    mask[:, 0] = False
    pic = R.side_by_side(photo, pred, mask)
    assert pic.shape == (8, 30, 3) and pic.dtype == np.uint8
    assert np.array_equal(pic[:, :10][4:], pic[:, 10:20][4:])  # same exposure where equal
    e = R.error_map(pred, photo, mask)
    assert np.allclose(e[4:, 1:], 0) and np.allclose(e[:4, 1:], 1) and np.all(e[:, 0] == 0)
    ramp = pic[:, 20:].astype(int)
    assert ramp[0, 5].sum() > ramp[6, 5].sum() + 200  # bright where wrong, dark where right
    png = R.encode_png(pic)
    assert png.startswith(b"\x89PNG") and png == R.encode_png(pic)
    back = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert np.array_equal(back, pic)


def test_reduced_camera_sees_the_block_means(planar: tuple[Any, R.Surface, Any]) -> None:
    # a photo too large for the job is relit at an integer reduction: the reduced camera's
    # image at 2×2 rays per pixel is the block mean of the full one at pixel centres
    gt, surf, (root, predict) = planar
    view, cam = next(iter(gt.cameras.items()))
    lid, light = next(iter(gt.lights.items()))
    args = (np.asarray(light["position"]), np.asarray(light["intensity"]), predict)
    full, _ = R.relight(surf, cam, *args, supersample=1, filter="nearest")  # the centres
    small, hit = R.relight(surf, R.reduce_camera(cam, 2), *args, supersample=2,
                           filter="nearest")
    assert small.shape == (32, 32, 3) and R.reduce_image(full, 2).shape == small.shape
    assert np.allclose(R.reduce_image(full, 2), small, rtol=1e-5, atol=1e-7)
    assert R.reduce_image(full, 1) is full
