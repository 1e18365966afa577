"""The camera module against the libraries that define the conventions: pycolmap's
``Camera.img_from_cam`` / ``cam_from_img`` (COLMAP pixel coordinates) and OpenCV's
``cv2.projectPoints`` (index coordinates); the stereo sweep's numba twin against it; and
the half-pixel shift written nowhere else in ``acquisition``."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from acquisition import camera as C
from acquisition.registration import mvs

ROOT = Path(__file__).resolve().parents[2]
W, H = 320, 240
#: Each supported model with mild, realistic distortion.
PARAMS = {
    "SIMPLE_PINHOLE": [300.0, 160.2, 119.7],
    "PINHOLE": [300.0, 310.0, 160.2, 119.7],
    "SIMPLE_RADIAL": [300.0, 160.2, 119.7, -0.08],
    "RADIAL": [300.0, 160.2, 119.7, -0.08, 0.02],
    "OPENCV": [300.0, 310.0, 160.2, 119.7, -0.1, 0.02, 0.001, -0.002],
    "FULL_OPENCV": [300.0, 310.0, 160.2, 119.7, -0.1, 0.02, 0.001, -0.002, 0.003, 0.01,
                    0.002, 0.001],
}
TOL_PX = 1e-6  # projection agreement, pixels
TOL_XY = 1e-9  # unprojection agreement, normalised coordinates


def _points(n: int = 200, seed: int = 0) -> np.ndarray:
    """Camera-frame points inside a 60° cone in front of the camera."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.5, 3.0, n)
    xy = rng.uniform(-0.45, 0.45, (n, 2)) * z[:, None]
    return np.column_stack([xy, z])


def _pose(seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
    return np.column_stack([r, rng.normal(0, 0.2, 3)])


def test_supported_models_are_the_table() -> None:
    assert set(PARAMS) == set(C.OPENCV_DISTORTION)
    for model, p in PARAMS.items():
        assert len(p) == len(C.CAMERA_MODELS[model]), model


@pytest.mark.parametrize("model", sorted(PARAMS))
def test_projection_and_unprojection_match_pycolmap(model: str) -> None:
    cam = C.Camera.from_sensor(model, PARAMS[model], W, H)
    ref = pycolmap.Camera(model=model, width=W, height=H, params=PARAMS[model])
    x = _points()
    np.testing.assert_allclose(cam.img_from_cam(x), ref.img_from_cam(x), atol=TOL_PX)
    uv = np.random.default_rng(2).uniform([0, 0], [W, H], (300, 2))
    np.testing.assert_allclose(cam.cam_from_img(uv), ref.cam_from_img(uv), atol=TOL_XY)
    # the centre of pixel (0, 0) is (0.5, 0.5) for COLMAP, (0, 0) in index coordinates
    centre = C.pixel_centres([0], [0])
    np.testing.assert_array_equal(centre, [[0.5, 0.5]])
    np.testing.assert_allclose(cam.cam_from_index(C.index_from_pixel(centre)),
                               ref.cam_from_img(centre), atol=TOL_XY)


@pytest.mark.parametrize("model", sorted(PARAMS))
def test_world_projection_matches_opencv(model: str) -> None:
    pose = _pose()
    cam = C.Camera.from_sensor(model, PARAMS[model], W, H, pose)
    r, t = pose[:, :3], pose[:, 3]
    x_cam = _points(seed=3)
    x = (x_cam - t) @ r  # world points: r @ x + t = x_cam
    uv, z = cam.project(x)
    np.testing.assert_allclose(z, x_cam[:, 2], rtol=1e-12)
    want, _ = cv2.projectPoints(x.reshape(-1, 1, 3), cv2.Rodrigues(r)[0], t,
                                C.colmap_to_opencv(cam.K), cam.dist)
    np.testing.assert_allclose(C.index_from_pixel(uv), want.reshape(-1, 2), atol=TOL_PX)
    np.testing.assert_allclose(cam.index_from_cam(x_cam), want.reshape(-1, 2), atol=TOL_PX)


@pytest.mark.parametrize("model", ["PINHOLE", "OPENCV", "FULL_OPENCV"])
def test_rays_pass_through_their_pixels(model: str) -> None:
    cam = C.Camera.from_sensor(model, PARAMS[model], W, H, _pose())
    uv = cam.pixel_grid(step=7)
    o, d = cam.rays(uv)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(o, np.broadcast_to(cam.centre, o.shape), atol=1e-12)
    back, z = cam.project(o + 1.7 * d)
    assert np.all(z > 0)
    np.testing.assert_allclose(back, uv, atol=1e-6)
    # every pixel, row-major: pixel (r, c) is row r · W + c
    o_all, d_all = cam.rays()
    assert d_all.shape == (W * H, 3)
    np.testing.assert_allclose(d_all[3 * W + 5], cam.rays(C.pixel_centres([3], [5]))[1][0],
                               atol=1e-12)
    np.testing.assert_allclose(cam.pixel_cam_rays, cam.cam_rays(), atol=1e-7)


def test_normalised_radius_bounds_the_image() -> None:
    cam = C.Camera.from_sensor("OPENCV", PARAMS["OPENCV"], W, H)
    xy = cam.cam_from_img(cam.pixel_grid(step=4))
    assert np.max(np.sum(xy**2, axis=1)) < cam.max_radius2
    assert C.Camera.from_sensor("PINHOLE", PARAMS["PINHOLE"], W, H).max_radius2 == np.inf


@pytest.mark.parametrize("model", ["PINHOLE", "SIMPLE_RADIAL", "OPENCV", "FULL_OPENCV"])
def test_numba_twin_in_mvs_equals_the_camera(model: str) -> None:
    cam = C.Camera.from_sensor(model, PARAMS[model], W, H, _pose())
    x = (_points(50, seed=4) - cam.cam_from_world[:, 3]) @ cam.cam_from_world[:, :3]
    want, _ = cam.project(x)
    k, d = cam.kernel_intrinsics()
    rot = np.ascontiguousarray(cam.cam_from_world[:, :3])
    tr = np.ascontiguousarray(cam.cam_from_world[:, 3])
    got = np.array([mvs._project(*p, rot, tr, k, d) for p in x])
    assert got[:, 2].all()
    np.testing.assert_allclose(got[:, :2], want, atol=TOL_PX)


def test_unsupported_lens_models_are_refused_by_name() -> None:
    for model in sorted(set(C.CAMERA_MODELS) - set(C.OPENCV_DISTORTION)):
        with pytest.raises(ValueError, match=rf"sensor 'fish'.*{model}"):
            C.Camera.from_sensor(model, [50.0] * len(C.CAMERA_MODELS[model]), W, H,
                                 name="fish")
    with pytest.raises(ValueError, match="unknown camera model"):
        C.Camera.from_sensor("NOPE", [1.0], W, H)


def test_subpixel_offsets_stratify_the_pixel() -> None:
    np.testing.assert_array_equal(C.subpixel_offsets(1), [C.PIXEL_CENTRE])
    np.testing.assert_allclose(C.subpixel_offsets(3), [1 / 6, 1 / 2, 5 / 6])


#: ``+ 0.5`` uses in ``acquisition`` that are not the pixel-centre convention: a midpoint
#: weight (``a + 0.5 * b``), round-half-up (``floor(x + 0.5)``), the golden-spiral rings.
NOT_PIXEL_CENTRE = (re.compile(r"\+ 0\.5 \*"), re.compile(r"np\.floor\(.*\+ 0\.5\)"),
                    re.compile(r"\(k \+ 0\.5\) / n"))
#: Named helpers that own a centre convention: COLMAP pixels, atlas texels.
OWNERS = {"acquisition/camera.py", "acquisition/texels.py"}


def test_half_pixel_convention_lives_in_the_camera_module() -> None:
    """``grep -rn -- '-= 0.5\\|+ 0.5' acquisition`` finds the convention in the camera
    module only (and the texel-centre helper)."""
    found = []
    for path in sorted((ROOT / "acquisition").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel in OWNERS:
            continue
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if ("-= 0.5" in line or "+ 0.5" in line) and not any(
                    p.search(line) for p in NOT_PIXEL_CENTRE):
                found.append(f"{rel}:{i}: {line.strip()}")
    assert not found, "\n".join(found)


@pytest.mark.parametrize("k1", [-0.25, 0.15])
def test_undistorted_image_is_what_the_pinhole_twin_sees(k1: float) -> None:
    """A scene painted on the normalised image plane, photographed through a distorted lens,
    undistorted: each pixel holds the scene at its pinhole ray (bilinear: 2 % of the
    pattern's range inside the frame); a lens without distortion is returned as it is."""
    w, h = 160, 120
    cam = C.Camera.from_sensor("OPENCV", [150, 150, 80, 60, k1, 0.02, 0.001, -0.002], w, h)
    assert cam.distorted

    def scene(xy: np.ndarray) -> np.ndarray:
        return 2 + np.sin(7 * xy[:, 0]) * np.cos(5 * xy[:, 1])

    idx = C.index_from_pixel(cam.pixel_grid())
    photo = scene(cam.cam_from_index(idx)).reshape(h, w)  # what the distorted lens records
    out = cam.undistort_image(np.stack([photo] * 3, axis=-1))
    assert out.shape == (h, w, 3) and out.dtype == np.float32
    k = cam.K_cv
    want = scene(np.stack([(idx[:, 0] - k[0, 2]) / k[0, 0], (idx[:, 1] - k[1, 2]) / k[1, 1]],
                          1)).reshape(h, w)
    rays = np.stack([(idx[:, 0] - k[0, 2]) / k[0, 0], (idx[:, 1] - k[1, 2]) / k[1, 1],
                     np.ones(len(idx))], 1)
    src = cam.index_from_cam(rays)
    inside = ((src[:, 0] >= 0) & (src[:, 0] <= w - 1) & (src[:, 1] >= 0)
              & (src[:, 1] <= h - 1)).reshape(h, w)
    assert inside.mean() > 0.8
    err = np.abs(out[..., 0] - want)[inside]
    assert np.percentile(err, 99) < 0.04, np.percentile(err, 99)
    # the distorted photo itself is far from the pinhole view (the test can fail)
    assert np.abs(photo - want)[inside].mean() > 5 * err.mean()
    pinhole = C.Camera.from_sensor("PINHOLE", [150, 150, 80, 60], w, h)
    np.testing.assert_array_equal(pinhole.undistort_image(photo), photo.astype(np.float32))
