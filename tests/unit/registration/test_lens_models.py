"""An uploaded COLMAP model whose camera the OpenCV path cannot project is refused
(the manifest refuses such sensors already; the uploaded model brings its own cameras)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from acquisition.manifest import CAMERA_MODELS, CaptureManifest, ResolvedCapture, resolve
from acquisition.registration import RegistrationError
from acquisition.registration.sfm import load_colmap_model

POSE = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.5]]


def _capture() -> ResolvedCapture:
    m = CaptureManifest.model_validate({
        "format_version": "1.0", "rig": {"kind": "dome"},
        "sensors": [{"id": "cam", "model": "PINHOLE", "width": 64, "height": 48,
                     "params": [50.0, 50.0, 32.0, 24.0]}],
        "views": [{"id": f"v{i}", "sensor": "cam", "pose": "known", "cam_from_world": POSE}
                  for i in range(2)],
        "lights": [{"id": "l0", "position": [0.0, 0.0, 1.0], "intensity": [1.0, 1.0, 1.0]}],
        "files": [{"path": f"images/v{i}.exr", "size": 1, "sha256": "ab" * 32,
                   "role": "image"} for i in range(2)],
        "images": [{"file": f"images/v{i}.exr", "view": f"v{i}", "light": "l0",
                    "exposure_s": 1.0} for i in range(2)]})
    return resolve(m)


@pytest.mark.parametrize(("model", "refused"), [("OPENCV_FISHEYE", True), ("FOV", True),
                                                 ("OPENCV", False)])
def test_an_uploaded_model_with_a_fisheye_camera_is_refused(tmp_path: Path, model: str,
                                                            refused: bool) -> None:
    n = len(CAMERA_MODELS[model])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(
        model=model, width=64, height=48, params=np.r_[50.0, 50.0, 32.0, 24.0, np.zeros(n - 4)],
        camera_id=1))
    for i in range(2):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"v{i}.exr", camera_id=1,
                                                        image_id=i + 1), pycolmap.Rigid3d())
    sparse = tmp_path / "sparse"
    sparse.mkdir()
    rec.write(sparse)
    names = sorted(p.name for p in sparse.iterdir())
    cap = replace(_capture(), colmap_sparse=[f"sparse/{f}" for f in names])
    files = {f"sparse/{f}": sparse / f for f in names}
    if refused:
        with pytest.raises(RegistrationError, match=(
                f"the uploaded COLMAP model's camera for sensor 'cam': camera model {model} "
                "is not supported")) as info:
            load_colmap_model(cap, files.__getitem__, tmp_path / "work")
        assert info.value.reason == "bad_input" and info.value.stage == "colmap_model"
    else:
        model_ = load_colmap_model(cap, files.__getitem__, tmp_path / "work")
        assert model_.intrinsics["cam"][0] == "OPENCV"
