"""Masks, the outvoted visual hull and the plane-sweep stereo, on their own."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from acquisition.registration import geometry as geo
from acquisition.registration import mvs
from acquisition.registration.images import ViewImage, load_view_images, threshold_mask
from acquisition.registration.model import SparseModel
from acquisition.synthetic import GroundTruth, load_ground_truth
from tests.unit.registration.conftest import files_of, load

#: Stereo with exact cameras on the tiny known-pose dome (256 px, 8 views): median distance
#: of the fused points to the ground-truth surface, metres (measured 0.36 mm; object 0.22 m).
MAX_MEDIAN_STEREO_ERROR = 0.0006


def _disc(n: int, r: float) -> np.ndarray:
    yy, xx = np.mgrid[:n, :n]
    return np.hypot(yy - n / 2 + 0.5, xx - n / 2 + 0.5) < r


def test_mask_keeps_a_dim_rim_and_drops_background_noise() -> None:
    """A highlight pins p99.5 high; a grazing rim is dim; the background is noisy."""
    rng = np.random.default_rng(0)
    n = 128
    lum = np.abs(rng.normal(0.0, 0.01, (n, n))).astype(np.float32)
    obj = _disc(n, 46)
    lum[obj] = 0.15  # the dim rim …
    lum[_disc(n, 40)] = 0.5  # … around the body
    lum[_disc(n, 8)] = 10.0  # a specular highlight (1.2 % of the pixels): p99.5 = 10
    # the relative threshold alone (0.002 · 10) would let background noise in …
    assert (lum[~obj] > 0.002 * 10.0).any()
    # … the border's noise floor keeps it out, and the dim rim stays
    assert np.array_equal(threshold_mask(lum, 0.002), obj)
    # the old 2 % relative threshold loses the rim
    assert not threshold_mask(lum, 0.02)[obj & ~_disc(n, 40)].any()


def test_an_object_reaching_into_the_frame_is_not_background_noise() -> None:
    """A planar swatch seen obliquely fills part of the image border: the noise floor comes
    from the border's dark pixels only (it once took the object's own pixels there as noise,
    and the whole swatch fell under a floor of twice its brightness)."""
    rng = np.random.default_rng(1)
    n = 112
    lum = np.abs(rng.normal(0.0, 0.01, (n, n))).astype(np.float32)
    obj = np.zeros((n, n), dtype=bool)
    obj[10:, 30:] = True  # reaches the bottom and right borders (40 % of the frame)
    lum[obj] = rng.uniform(0.3, 2.0, obj.sum())
    inner = (slice(1, -1), slice(1, -1))  # the closing drops the outermost pixel ring
    assert np.array_equal(threshold_mask(lum, 0.002)[inner], obj[inner])
    # a frame that is mostly object: no floor at all, the relative threshold decides
    full = np.full((n, n), 1.0, dtype=np.float32)
    full[40:60, 40:60] = 5.0
    assert threshold_mask(full, 0.002)[inner].all()


@pytest.fixture(scope="module")
def dome(known_dome: Path) -> tuple[GroundTruth, dict[str, geo.Camera], dict[str, ViewImage]]:
    gt = load_ground_truth(known_dome)
    cap = load(known_dome / "manifest.json")
    images = load_view_images(cap, sorted(cap.views), files_of(known_dome), "auto", 0.002)
    cams = {v: geo.Camera(np.asarray(c["K"]), np.zeros(4), np.asarray(c["cam_from_world"]),
                          c["width"], c["height"]) for v, c in gt.cameras.items()}
    return gt, cams, images


def _model(points: np.ndarray) -> SparseModel:
    return SparseModel("rig", "test", {}, {}, points, np.zeros(len(points)),
                       np.full(len(points), 3, dtype=np.int64))


def test_one_outvoted_view_cannot_carve_the_object(dome: tuple[GroundTruth, dict[str, geo.Camera],
                                                                dict[str, ViewImage]]) -> None:
    gt, cams, images = dome
    first = sorted(images)[0]
    bitten = dict(images)
    mask = images[first].mask.copy()
    rows, cols = np.nonzero(mask)
    r0, c0 = int(rows.mean()), int(cols.mean())
    mask[r0 - 20:r0 + 20, c0 - 20:c0 + 20] = False  # a dark patch under the threshold
    bitten[first] = ViewImage(first, images[first].file, images[first].grey, mask,
                              images[first].luminance)
    views = sorted(cams)
    sdfs = [geo._signed_pixel_distance(bitten[v].mask) for v in views]
    voxel = 0.002
    strict = geo._hull_field(gt.vertices, [cams[v] for v in views], sdfs, outvoted=0)
    voted = geo._hull_field(gt.vertices, [cams[v] for v in views], sdfs, outvoted=1)
    assert np.mean(strict > voxel) > 0.01  # the bite carved the object (measured 3.7 %)
    assert np.mean(voted > voxel) < 0.001  # one view was outvoted (measured 0)


def test_stereo_points_lie_on_the_surface_for_any_thread_count(
        dome: tuple[GroundTruth, dict[str, geo.Camera], dict[str, ViewImage]]) -> None:
    gt, cams, images = dome
    model = _model(gt.vertices[::5])
    _, p, n, _, _ = geo.hull_samples(cams, images, model, 64, 1)
    hull = geo.poisson(p, n, 7, 1)
    size = float(np.max(gt.vertices.max(axis=0) - gt.vertices.min(axis=0)))
    one, _ = mvs.depth_maps(hull, cams, images, size, mvs.MvsOptions(threads=1))
    two, stats = mvs.depth_maps(hull, cams, images, size, mvs.MvsOptions(threads=2))
    assert stats["views"] == len(cams) and stats["rays"] > 1000
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a.depth, b.depth)
    pts, scores = mvs.fuse(one, cams, mvs.MvsOptions())
    assert pts.shape[0] > 500 and np.all(scores >= mvs.MvsOptions().min_ncc)
    err = gt.closest(pts)["distance"]
    assert float(np.median(err)) < MAX_MEDIAN_STEREO_ERROR, np.median(err)


@pytest.mark.parametrize("distortion", [(0.0, 0.0, 0.0, 0.0), (-0.12, 0.03, 0.001, -0.002)])
def test_kernel_projection_matches_opencv(distortion: tuple[float, ...]) -> None:
    """The sweep's projection (with its no-distortion fast path) against cv2.projectPoints."""
    rng = np.random.default_rng(1)
    k = np.array([[600.0, 0.0, 160.5], [0.0, 590.0, 120.5], [0.0, 0.0, 1.0]])
    cam = geo.Camera(k, np.asarray(distortion), np.concatenate(
        [np.eye(3), np.array([[0.01], [-0.02], [0.6]])], axis=1), 320, 240)
    x = rng.uniform(-0.1, 0.1, (50, 3))
    want, _ = cam.project(x)
    d = np.zeros(9)
    d[:4] = distortion
    d[8] = float(any(distortion))
    kv = np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])
    r, t = cam.cam_from_world[:, :3].copy(), cam.cam_from_world[:, 3].copy()
    got = np.array([mvs._project(*p, r, t, kv, d)[:2] for p in x])
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_signed_pixel_distance_equals_the_whole_image_transforms() -> None:
    """The inside distances come from the mask's bounding box: the same values as scipy's
    exact transforms of the whole image, for masks that touch the border, fill the image,
    are empty or speckled."""
    from scipy import ndimage

    rng = np.random.default_rng(2)
    corner = np.zeros((50, 60), dtype=bool)
    corner[:20, 30:] = True
    masks = [_disc(64, 20), corner, np.ones((30, 40), dtype=bool), np.zeros((30, 40), dtype=bool),
             rng.uniform(size=(70, 50)) > 0.4, _disc(64, 40)]
    for m in masks:
        want = np.where(m, -(ndimage.distance_transform_edt(m) - 0.5),
                        ndimage.distance_transform_edt(~m) - 0.5).astype(np.float32)
        np.testing.assert_array_equal(geo._signed_pixel_distance(m), want)
