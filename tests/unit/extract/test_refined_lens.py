"""The lens registration refined reaches extraction: ``cameras.json`` → the extract job's
capture → the samples.

The synthetic dome's manifest is made to state a focal length 4 % off (the "unrefined"
lens); ``cameras.json`` carries the true one, as a registration with
``refine_intrinsics`` would. Extracting through the extract job's own read-back must give
exactly the samples of the true lens, and differ from those of the stated one.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from acquisition.extract import ExtractOptions, extract, with_cameras
from acquisition.manifest import ResolvedCapture
from acquisition.registration import (
    CameraResult,
    Mesh,
    Registration,
    RegistrationOutputs,
)
from acquisition.samples_store import SampleStore
from acquisition.synthetic import load_ground_truth
from acquisition.synthetic_texels import texel_map_from_ground_truth
from service.jobs import JobInputError
from service.jobs.pipeline import registered_capture

from .conftest import Run
from .gt import files_of, load_capture

FOCAL_ERROR = 1.04  # the manifest's focal length / the true (refined) one


def _with_focal(capture: ResolvedCapture, factor: float) -> ResolvedCapture:
    sensors = {}
    for sid, s in capture.sensors.items():
        p = s.params.copy()
        assert s.model in ("PINHOLE", "OPENCV")  # fx, fy first
        p[:2] *= factor
        sensors[sid] = replace(s, params=p)
    return replace(capture, sensors=sensors)


def _registration(true: ResolvedCapture, manifest: Path) -> Registration:
    gt = load_ground_truth(manifest)
    cams = {}
    for v, view in true.views.items():
        s = true.sensor_of(v)
        assert view.cam_from_world is not None
        cams[v] = CameraResult(v, s.id, s.model, s.params, s.K, s.distortion, s.width, s.height,
                               view.cam_from_world, True, "sfm")
    mesh = Mesh(gt.vertices, gt.triangles.astype(np.int32), gt.vertex_normals, gt.triangle_uvs)
    return Registration(cameras=cams, mesh=mesh, texels=texel_map_from_ground_truth(gt),
                        points=np.zeros((0, 3)), report={})


def _samples(run_capture: ResolvedCapture, manifest: Path, out: Path) -> SampleStore:
    gt = load_ground_truth(manifest)
    extract(run_capture, texel_map_from_ground_truth(gt), gt.vertices, gt.triangles,
            files_of(manifest), out, ExtractOptions())
    return SampleStore.open(out)


def test_refined_focal_length_reaches_the_samples(dome_manifest: Path, dome: Run,
                                                  tmp_path: Path) -> None:
    true = load_capture(dome_manifest)
    stated = _with_focal(true, FOCAL_ERROR)
    written = RegistrationOutputs.write(_registration(true, dome_manifest), tmp_path / "reg")
    reg = written.read()
    for sid, s in reg.sensors.items():
        np.testing.assert_array_equal(s.params, true.sensors[sid].params)
        assert s.params[0] != stated.sensors[sid].params[0]

    refined = registered_capture(stated, reg)  # what the extract job projects with
    assert {sid: s.params.tolist() for sid, s in refined.sensors.items()} == \
        {sid: s.params.tolist() for sid, s in true.sensors.items()}
    got, _ = _samples(refined, dome_manifest, tmp_path / "refined.zarr").read_all()
    exact, _ = dome.store.read_all()  # the true lens from the manifest itself
    assert got.texel.size == exact.texel.size
    np.testing.assert_array_equal(got.texel, exact.texel)
    np.testing.assert_array_equal(got.value, exact.value)
    np.testing.assert_array_equal(got.wo, exact.wo)

    # the poses alone, with the manifest's lens (what the job did before): other pixels
    unrefined = with_cameras(stated, reg.poses)
    old, _ = _samples(unrefined, dome_manifest, tmp_path / "unrefined.zarr").read_all()
    assert old.texel.size != exact.texel.size or not np.array_equal(old.value, exact.value)


def test_a_registration_that_does_not_fit_the_capture_is_bad_input(
        dome_manifest: Path, tmp_path: Path) -> None:
    true = load_capture(dome_manifest)
    reg = RegistrationOutputs.write(_registration(true, dome_manifest), tmp_path).read()
    other = {v: replace(c, sensor="elsewhere") for v, c in reg.cameras.items()}
    with pytest.raises(JobInputError, match="sensor 'elsewhere' is not a sensor"):
        registered_capture(true, replace(reg, cameras=other))
    wide = {v: replace(c, width=c.width + 1) for v, c in reg.cameras.items()}
    with pytest.raises(JobInputError, match="px, the capture's is"):
        registered_capture(true, replace(reg, cameras=wide))
    none = {v: replace(c, registered=False, cam_from_world=None) for v, c in reg.cameras.items()}
    with pytest.raises(JobInputError, match="no view was registered"):
        registered_capture(true, replace(reg, cameras=none))
