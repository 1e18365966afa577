from __future__ import annotations

import copy
import json
from typing import Any

import jsonschema
import numpy as np
import pytest

from acquisition.manifest import (
    CAMERA_MODELS,
    OPENCV_DISTORTION,
    CaptureManifest,
    ManifestError,
    Problem,
    ResolvedSensor,
    RigCalibration,
    capture_schema,
    manifest_problems,
    parse_manifest,
    parse_rig_calibration,
    resolve,
)

SHA = "ab" * 32
POSE = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.5]]


def _base() -> dict[str, Any]:
    return {
        "format_version": "1.0",
        "rig": {"kind": "dome"},
        "sensors": [{"id": "cam", "model": "PINHOLE", "width": 64, "height": 48,
                     "params": [50.0, 50.0, 32.0, 24.0]}],
        "views": [{"id": "v0", "sensor": "cam", "pose": "known", "cam_from_world": POSE},
                  {"id": "v1", "sensor": "cam", "pose": "known", "cam_from_world": POSE}],
        "lights": [{"id": "l0", "position": [0.0, 0.0, 1.0], "intensity": [1.0, 1.0, 1.0]},
                   {"id": "l1", "position": [1.0, 0.0, 1.0], "intensity": [1.0, 0.9, 0.8]}],
        "files": [{"path": f"images/v{v}_l{k}.exr", "size": 100, "sha256": SHA,
                   "role": "image"} for v in range(2) for k in range(2)],
        "images": [{"file": f"images/v{v}_l{k}.exr", "view": f"v{v}", "light": f"l{k}",
                    "exposure_s": 1.0} for v in range(2) for k in range(2)],
    }


def _problems(d: dict[str, Any], rig: RigCalibration | None = None) -> list[Problem]:
    m, problems = parse_manifest(json.dumps(d))
    if m is None:
        return problems
    return manifest_problems(m, rig)


def test_base_manifest_is_clean() -> None:
    assert _problems(_base()) == []
    cap = resolve(CaptureManifest.model_validate(_base()))
    assert cap.views["v0"].centre.tolist() == [0.0, 0.0, -0.5]
    assert cap.sensors["cam"].K[0, 0] == 50.0


def test_unknown_view_and_light() -> None:
    d = _base()
    d["images"][1]["view"] = "v9"
    d["images"][3]["light"] = "nope"
    assert _problems(d) == [
        Problem(file="images/v0_l1.exr", field="images[1].view", reason="unknown view 'v9'"),
        Problem(file="images/v1_l1.exr", field="images[3].light", reason="unknown light 'nope'"),
    ]


def test_missing_file() -> None:
    d = _base()
    d["files"].pop(2)
    assert _problems(d) == [Problem(file="images/v1_l0.exr", field="images[2].file",
                                    reason="file 'images/v1_l0.exr' is not listed in files")]


def test_duplicate_image() -> None:
    d = _base()
    d["files"].append({"path": "images/extra.exr", "size": 1, "sha256": SHA})
    d["images"].append({"file": "images/extra.exr", "view": "v1", "light": "l0",
                        "exposure_s": 1.0})
    assert _problems(d) == [Problem(
        file="images/extra.exr", field="images[4]",
        reason="duplicate image: images[2] has the same view 'v1', light 'l0' and exposure 1.0")]


def test_duplicate_file_path() -> None:
    d = _base()
    d["files"].append(copy.deepcopy(d["files"][0]))
    assert _problems(d) == [
        Problem(file="images/v0_l0.exr", field="files[0].path",
                reason="duplicate file path 'images/v0_l0.exr'"),
        Problem(file="images/v0_l0.exr", field="files[4].path",
                reason="duplicate file path 'images/v0_l0.exr'"),
    ]


def test_negative_intensity() -> None:
    d = _base()
    d["lights"][1]["intensity"] = [1.0, -0.5, 1.0]
    assert _problems(d) == [Problem(
        field="lights[1].intensity",
        reason="light 'l1' has negative intensity in channel(s) G: [1.0, -0.5, 1.0]")]


@pytest.mark.parametrize(("path", "reason"), [
    ("../etc/passwd", "path contains '..'; paths must stay inside the capture"),
    ("images/../../x.exr", "path contains '..'; paths must stay inside the capture"),
    ("/abs/x.exr", "path is absolute; paths are relative to the capture root"),
    ("C:/x.exr", "path is absolute; paths are relative to the capture root"),
    ("images\\x.exr", "path contains a backslash; use '/' as the separator"),
    ("images//x.exr", "path has an empty or '.' component; write it in normal form"),
    ("./x.exr", "path has an empty or '.' component; write it in normal form"),
])
def test_path_tricks(path: str, reason: str) -> None:
    d = _base()
    d["files"][1]["path"] = path
    assert _problems(d) == [Problem(file=path, field="files[1].path", reason=reason)]


def test_malformed_json() -> None:
    m, problems = parse_manifest(b'{"rig": {"kind": "dome"},')
    assert m is None
    assert len(problems) == 1 and problems[0].field == "$"
    assert problems[0].reason.startswith("malformed JSON at line 1 column 26: Expecting property name")


def test_field_validation_messages() -> None:
    d = _base()
    d["sensors"][0]["params"] = [50.0, 32.0, 24.0]
    d["views"][0]["cam_from_world"] = [[1, 0, 0, 0], [0, 1, 0, 0]]
    d["images"][0]["exposure_s"] = -1
    d["files"][0]["sha256"] = "xyz"
    got = {(p.field, p.reason) for p in _problems(d)}
    assert got == {
        ("sensors[0]", "camera model PINHOLE takes 4 params (fx, fy, cx, cy), got 3"),
        ("views[0].cam_from_world",
         "cam_from_world must be a 3x4 matrix [R|t] (3 rows of 4 numbers)"),
        ("images[0].exposure_s", "Input should be greater than 0"),
        ("files[0].sha256", "sha256 must be 64 lowercase hexadecimal digits"),
    }


UNSUPPORTED = sorted(set(CAMERA_MODELS) - set(OPENCV_DISTORTION))


def test_the_unsupported_lens_models_are_the_fisheyes_fov_and_thin_prism() -> None:
    assert UNSUPPORTED == ["FOV", "OPENCV_FISHEYE", "RADIAL_FISHEYE", "SIMPLE_RADIAL_FISHEYE",
                           "THIN_PRISM_FISHEYE"]
    enum = capture_schema()["$defs"]["Sensor"]["properties"]["model"]["enum"]
    assert enum == list(OPENCV_DISTORTION)


@pytest.mark.parametrize("model", UNSUPPORTED)
def test_a_lens_model_the_opencv_path_cannot_project_is_refused(model: str) -> None:
    d = _base()
    d["sensors"][0] = {"id": "fish", "model": model, "width": 64, "height": 48,
                       "params": [50.0] * len(CAMERA_MODELS[model])}
    for v in d["views"]:
        v["sensor"] = "fish"
    problems = _problems(d)
    assert [p.field for p in problems] == ["sensors[0].model"]
    assert problems[0].reason.startswith(
        f"sensor 'fish': camera model {model} is not supported: registration and extraction "
        "project with OpenCV's pinhole model")
    assert "supported: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV" \
        in problems[0].reason
    rig = {"id": "r", "version": 1, "kind": "dome", "sensors": [d["sensors"][0]]}
    got, rig_problems = parse_rig_calibration(rig)
    assert got is None and [p.field for p in rig_problems] == ["sensors[0].model"]
    # nothing downstream projects it as a pinhole either
    with pytest.raises(ValueError, match=f"sensor 'fish': camera model {model} is not"):
        _ = ResolvedSensor("fish", model, 64, 48, np.full(len(CAMERA_MODELS[model]), 50.0)).distortion


def test_an_unknown_lens_model_names_the_supported_ones() -> None:
    d = _base()
    d["sensors"][0]["model"] = "PINHOLE_2"
    assert _problems(d) == [Problem(field="sensors[0].model", reason=(
        "sensor 'cam': unknown camera model 'PINHOLE_2'; supported: SIMPLE_PINHOLE, PINHOLE, "
        "SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV"))]


@pytest.mark.parametrize(("model", "params", "distortion"), [
    ("SIMPLE_PINHOLE", [50, 32, 24], [0, 0, 0, 0]),
    ("PINHOLE", [50, 51, 32, 24], [0, 0, 0, 0]),
    ("SIMPLE_RADIAL", [50, 32, 24, 0.1], [0.1, 0, 0, 0]),
    ("RADIAL", [50, 32, 24, 0.1, 0.2], [0.1, 0.2, 0, 0]),
    ("OPENCV", [50, 51, 32, 24, 0.1, 0.2, 0.3, 0.4], [0.1, 0.2, 0.3, 0.4]),
    ("FULL_OPENCV", [50, 51, 32, 24, *range(1, 9)], list(range(1, 9))),
])
def test_supported_lens_models_map_to_opencv_distortion(model: str, params: list[float],
                                                        distortion: list[float]) -> None:
    s = ResolvedSensor("cam", model, 64, 48, np.asarray(params, dtype=np.float64))
    np.testing.assert_array_equal(s.distortion, distortion)


def test_rig_kind_rules() -> None:
    d = _base()
    d["views"][1] = {"id": "v1", "sensor": "cam", "pose": "unknown"}
    assert _problems(d) == [Problem(field="views[1].cam_from_world", reason=(
        "a dome rig needs every view's pose (known or approximate) from the manifest or a "
        "rig calibration"))]
    d = _base()
    d["rig"]["kind"] = "coaxial"
    d["lights"] = [{"id": "l0", "position": [0, 0, 1], "intensity": [1, 1, 1]}]
    d["images"] = [im for im in d["images"] if im["light"] == "l0"]
    assert [p.field for p in _problems(d)] == ["lights[0].offset", "lights[0].position"]


def test_missing_exposure_for_brackets_and_ldr() -> None:
    d = _base()
    d["colour"] = {"encoding": "srgb"}
    d["files"].append({"path": "images/a.png", "size": 1, "sha256": SHA})
    d["lights"].append({"id": "l2", "position": [0, 1, 1], "intensity": [1, 1, 1]})
    d["images"].append({"file": "images/a.png", "view": "v0", "light": "l2"})
    d["images"][0].pop("exposure_s")
    d["images"][0]["bracket"] = "g0"
    assert _problems(d) == [
        Problem(file="images/v0_l0.exr", field="images[0].exposure_s",
                reason="images in a bracket group need exposure_s"),
        Problem(file="images/a.png", field="images[4].exposure_s",
                reason="LDR images need exposure_s to be linearised"),
    ]


def test_rig_reference_resolves_and_is_checked() -> None:
    d = _base()
    rig = RigCalibration(id="dome-a", version=3, kind="dome", sensors=d.pop("sensors"),
                         views=d.pop("views"), lights=d.pop("lights"))
    d["rig"]["calibration"] = {"id": "dome-a", "version": 3}
    assert _problems(d, rig) == []
    cap = resolve(CaptureManifest.model_validate(d), rig)
    assert set(cap.views) == {"v0", "v1"} and set(cap.lights) == {"l0", "l1"}
    assert _problems(d) == [Problem(field="rig.calibration",
                                    reason="rig calibration 'dome-a' version 3 was not found")]
    with pytest.raises(ManifestError, match="rig.calibration"):
        resolve(CaptureManifest.model_validate(d))


def test_units_are_converted_to_metres() -> None:
    d = _base()
    d["units"] = {"length": "mm"}
    d["views"][0]["cam_from_world"] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 500.0]]
    d["lights"][0]["position"] = [0, 0, 1000.0]
    cap = resolve(CaptureManifest.model_validate(d))
    assert cap.views["v0"].centre.tolist() == [0.0, 0.0, -0.5]
    assert cap.lights["l0"].position.tolist() == [0.0, 0.0, 1.0]


def test_schema_is_valid_json_schema_and_accepts_manifest() -> None:
    schema = capture_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    validator.validate(_base())
    bad = _base()
    bad["rig"]["kind"] = "spaceship"
    assert list(validator.iter_errors(bad))
    json.dumps(schema)
