"""``RegistrationOutputs``: the files registration hands on, written and read back."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from acquisition.registration import (
    CameraResult,
    Mesh,
    Registration,
    RegistrationOutputs,
    outputs,
)
from acquisition.registration.atlas import texel_map


def _registration(points: int = 5) -> Registration:
    quad = Mesh(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float64),
                np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32),
                np.tile([0.0, 0.0, 1.0], (4, 1)),
                np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], dtype=np.float64))
    refined = np.array([510.0, 498.0, 320.0, 240.0, -0.01, 0.002, 0.0, 0.0])
    k = np.array([[510.0, 0, 320], [0, 498, 240], [0, 0, 1]])
    pose = np.hstack([np.eye(3), [[0.0], [0.0], [2.0]]])
    cams = {"a": CameraResult("a", "cam", "OPENCV", refined, k, refined[4:], 640, 480, pose,
                              True, "sfm"),
            "b": CameraResult("b", "cam", "OPENCV", refined, k, refined[4:], 640, 480, None,
                              False, "none")}
    rng = np.random.default_rng(0)
    return Registration(cameras=cams, mesh=quad, texels=texel_map(quad, 8),
                        points=rng.normal(size=(points, 3)), report={"views": 2})


def test_write_then_read_gives_the_poses_and_the_refined_lens(tmp_path: Path) -> None:
    reg = _registration()
    out = RegistrationOutputs.write(reg, tmp_path)
    assert out == RegistrationOutputs.in_dir(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [outputs.MESH, outputs.CAMERAS, outputs.POINTS, outputs.REPORT, outputs.TEXELS])
    back = out.read()
    assert set(back.poses) == {"a"}
    np.testing.assert_array_equal(back.poses["a"], reg.cameras["a"].cam_from_world)
    lens = back.sensors["cam"]
    np.testing.assert_array_equal(lens.params, reg.cameras["a"].params)
    assert (lens.model, lens.width, lens.height) == ("OPENCV", 640, 480)
    np.testing.assert_array_equal(lens.distortion, reg.cameras["a"].distortion)
    np.testing.assert_array_equal(back.mesh.triangles, reg.mesh.triangles)
    assert back.mesh.triangle_uvs is not None
    np.testing.assert_allclose(back.mesh.triangle_uvs, reg.mesh.triangle_uvs)
    assert len(back.texels) == len(reg.texels)
    assert json.loads(out.report.read_text()) == {"views": 2}  # type: ignore[union-attr]


@pytest.mark.parametrize("n", [5, 0])
def test_points_are_written_even_when_there_are_none(tmp_path: Path, n: int) -> None:
    out = RegistrationOutputs.write(_registration(points=n), tmp_path)
    assert out.points is not None
    pcd = o3d.io.read_point_cloud(str(out.points))
    assert len(pcd.points) == n


def _rewrite(path: Path, edit: dict[str, object], view: int | None = None) -> None:
    doc = json.loads(path.read_text())
    (doc if view is None else doc["views"][view]).update(edit)
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize(("edit", "view", "match"), [
    ({"format": "matacq.cameras/0"}, None, "format 'matacq.cameras/0'"),
    ({"params": [500.0, 320.0, 240.0]}, 0, "camera model 'OPENCV' with 3 params"),
    ({"params": [511.0, 498.0, 320.0, 240.0, -0.01, 0.002, 0.0, 0.0]}, 1,
     "views of sensor 'cam' disagree"),
    ({"params": ["f"]}, 0, "cannot be read"),
    ({"model": "FOV", "params": [500.0, 500.0, 320.0, 240.0, 0.9]}, 0,
     "view 'a': camera model FOV is not supported"),
])
def test_a_broken_cameras_file_is_refused(tmp_path: Path, edit: dict[str, object],
                                          view: int | None, match: str) -> None:
    out = RegistrationOutputs.write(_registration(), tmp_path)
    _rewrite(out.cameras, edit, view)
    with pytest.raises(ValueError, match=match):
        out.read()


def test_camera_records_round_trip() -> None:
    c = _registration().cameras["a"]
    back = CameraResult.from_json(json.loads(json.dumps(c.to_json())))
    assert back.to_json() == c.to_json()
    assert replace(back, cam_from_world=None).to_json()["cam_from_world"] is None
