"""Registration on tiny synthetic captures, with named tolerances (as in pycolmap's tests).

Object size = the largest side of the ground-truth mesh's bounding box (≈ 0.22 m).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import pytest

from acquisition.registration import (
    Registration,
    RegistrationError,
    RegistrationOptions,
    read_ply,
    register,
    write_outputs,
)
from acquisition.registration import geometry as geo
from acquisition.synthetic import GroundTruth, load_ground_truth, render_capture
from acquisition.texels import TexelMap
from tests.unit.registration.conftest import files_of, load

# --- tolerances (fractions of the object size unless named otherwise)
MAX_TEXEL_OFF_SURFACE = 1e-5  # m: texels of the ground-truth mesh itself (float32)
MIN_TEXEL_NORMAL_DOT = 0.99
SCAN_ALIGNMENT = 0.005  # issue: 0.5 %
CENTRE_ERROR = 0.01  # issue: 1 % after Sim3
SURFACE_ERROR = 0.01  # issue: 1 %
MIN_ATLAS_COVERAGE = 0.95
# In the rig frame the dome's result also carries the error of the Sim3 fitted to the
# manifest's approximate centres (3 mm, 0.5° per camera): a perfect reconstruction lands
# 0.85 % off for this seed. Bound the rig-frame numbers above that floor.
RIG_FRAME_CENTRE_ERROR = 0.015
RIG_FRAME_SURFACE_ERROR = 0.015

FAST = {"atlas_resolution": 256, "target_triangles": 8000}


def object_size(gt: GroundTruth) -> float:
    return float(np.max(gt.vertices.max(axis=0) - gt.vertices.min(axis=0)))


def _centres(reg: Registration, gt: GroundTruth) -> tuple[list[str], np.ndarray, np.ndarray]:
    views = [v for v, c in reg.cameras.items() if c.registered]
    est = np.array([-c.cam_from_world[:, :3].T @ c.cam_from_world[:, 3]
                    for c in (reg.cameras[v] for v in views)])
    true = np.array([-np.asarray(gt.cameras[v]["cam_from_world"])[:, :3].T
                     @ np.asarray(gt.cameras[v]["cam_from_world"])[:, 3] for v in views])
    return views, est, true


def best_alignment(est: np.ndarray, true: np.ndarray, scale: bool = True
                   ) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity (or, ``scale=False``, rigid) transform taking ``est`` onto ``true``
    in the least-squares sense (Umeyama)."""
    ce, ct = est.mean(axis=0), true.mean(axis=0)
    a, b = est - ce, true - ct
    u, sv, vt = np.linalg.svd(a.T @ b)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r = (u @ d @ vt).T
    s = float((sv * np.diag(d)).sum() / (a**2).sum()) if scale else 1.0
    return s, r, ct - s * r @ ce


def centre_errors(reg: Registration, gt: GroundTruth, align: str = "none") -> np.ndarray:
    """|estimated − true| camera centres, as the pipeline put them (``none``) or after the
    best ``sim3`` or ``rigid`` alignment to the ground truth (the usual SfM evaluation; a
    rigid fit keeps the scale the pipeline chose)."""
    _, est, true = _centres(reg, gt)
    if align != "none":
        s, r, t = best_alignment(est, true, scale=align == "sim3")
        est = s * est @ r.T + t
    return np.linalg.norm(est - true, axis=1)


def _seen_twice(vertices: np.ndarray, triangles: np.ndarray,
                cams: dict[str, geo.Camera]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangle centroids, areas, and whether ≥ 2 cameras see them (in frame, unoccluded,
    within 70° of the normal)."""
    mesh = geo.Mesh(vertices, triangles.astype(np.int32), np.zeros_like(vertices))
    scene = mesh.scene()
    v = vertices[triangles]
    cen = v.mean(axis=1)
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    area = 0.5 * np.linalg.norm(fn, axis=1)
    fn /= np.maximum(2 * area[:, None], 1e-18)
    count = np.zeros(len(cen), dtype=int)
    for cam in cams.values():
        d = cen - cam.centre
        rays = np.concatenate([np.broadcast_to(cam.centre, d.shape), d], 1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["primitive_ids"].numpy().astype(
            np.int64) == np.arange(len(cen))
        uv, z = cam.project(cen)
        inframe = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (
            uv[:, 1] < cam.height)
        facing = -np.sum(fn * d, axis=1) / np.linalg.norm(d, axis=1) > np.cos(np.radians(70))
        count += hit & inframe & facing
    return cen, area, count >= 2


def seen_surface_errors(reg: Registration, gt: GroundTruth, align: str = "none"
                        ) -> dict[str, float]:
    """Mean distances (fractions of the object size) on the surface the cameras saw twice:
    reconstructed → ground-truth mesh (accuracy) and ground truth → reconstruction
    (completeness), area-weighted, with Open3D's distance queries; and the fraction of the
    seen ground truth within the stereo support radius of the reconstruction's data. With
    ``align='sim3'`` the mesh and cameras first take the best Sim3 of the camera centres
    onto the ground truth."""
    views, est, true = _centres(reg, gt)
    s, r, t = best_alignment(est, true) if align == "sim3" else (1.0, np.eye(3), np.zeros(3))
    cams = {}
    for v in views:
        c = reg.cameras[v]
        rot = c.cam_from_world[:, :3] @ r.T
        centre = s * r @ (-c.cam_from_world[:, :3].T @ c.cam_from_world[:, 3]) + t
        cams[v] = geo.Camera(c.K, c.distortion, np.concatenate([rot, (-rot @ centre)[:, None]],
                                                               axis=1), c.width, c.height)
    verts = s * reg.mesh.vertices @ r.T + t
    cen, area, seen = _seen_twice(verts, reg.mesh.triangles, cams)
    acc = gt.closest(cen)["distance"]
    gt_cams = {v: geo.Camera(np.asarray(c["K"]), np.zeros(4), np.asarray(c["cam_from_world"]),
                             c["width"], c["height"]) for v, c in gt.cameras.items()}
    gcen, garea, gseen = _seen_twice(gt.vertices, gt.triangles, gt_cams)
    scene = geo.Mesh(verts, reg.mesh.triangles, reg.mesh.vertex_normals).scene()
    comp = np.abs(scene.compute_distance(o3d.core.Tensor(gcen.astype(np.float32))).numpy())
    size = object_size(gt)
    return {"accuracy": float((acc * area)[seen].sum() / area[seen].sum()) / size,
            "completeness": float((comp * garea)[gseen].sum() / garea[gseen].sum()) / size,
            "seen_fraction": float(area[seen].sum() / area.sum())}


# ============================================================================ options


def test_options_from_params_rejects_unknown_keys_and_bad_types() -> None:
    opts = RegistrationOptions.from_params({"atlas_resolution": 512, "refine_intrinsics": True,
                                            "mask_threshold": 0.05, "geometry": "poisson"})
    assert opts.atlas_resolution == 512 and opts.refine_intrinsics and opts.geometry == "poisson"
    assert RegistrationOptions.from_params(opts.to_params()) == opts
    cases = {"unknown registration parameter.*'atlas_size'": {"atlas_size": 512},
             "'atlas_resolution': input should be a valid integer": {"atlas_resolution": "big"},
             "'atlas_resolution': input should be a valid integer, got 512.0":
                 {"atlas_resolution": 512.0},
             "'mvs': input should be a valid boolean": {"mvs": 1},
             "'geometry': input should be 'auto', 'scan'": {"geometry": "nerf"},
             "atlas_resolution must be 0 \\(automatic\\) or at least 16":
                 {"atlas_resolution": 4},
             "'atlas_resolution': input should be greater than or equal to 0":
                 {"atlas_resolution": -1},
             "texel_footprint must be 0 \\(automatic\\) or at least 0.25":
                 {"texel_footprint": 0.1},
             "'texel_footprint': input should be greater than or equal to 0":
                 {"texel_footprint": -1.0},
             "'target_observations_per_texel': input should be greater than 0":
                 {"target_observations_per_texel": 0},
             "'mask_threshold': input should be a finite number": {"mask_threshold": float("inf")},
             "seed \\+ retries must be at most": {"seed": 2**31 - 1, "retries": 1}}
    for message, params in cases.items():
        with pytest.raises(RegistrationError, match=message) as err:
            RegistrationOptions.from_params(params)
        assert err.value.reason == "bad_params"
    opts.check()  # register() re-checks what it is given, e.g. a record built without checks
    with pytest.raises(RegistrationError, match="'hull_resolution'"):
        opts.model_copy(update={"hull_resolution": 2}).check()


# ============================================================================ known poses


@pytest.fixture(scope="module")
def known_rig_scan(known_dome: Path) -> tuple[Registration, list[tuple[float, str]]]:
    """Known poses + the ground-truth mesh declared in the rig frame."""
    cap = load(known_dome / "manifest.json")
    assert cap.geometry is not None
    cap = type(cap)(**{**cap.__dict__,
                       "geometry": cap.geometry.model_copy(update={"frame": "rig"})})
    files = files_of(known_dome, {"scan.ply": known_dome / "ground_truth" / "mesh.ply"})
    seen: list[tuple[float, str]] = []
    reg = register(cap, files, RegistrationOptions(atlas_resolution=256, target_triangles=20000),
                   lambda f, s: seen.append((f, s)))
    return reg, seen


def test_known_poses_are_reused_exactly(known_dome: Path,
                                        known_rig_scan: tuple[Registration, Any]) -> None:
    reg, seen = known_rig_scan
    cap = load(known_dome / "manifest.json")
    assert all(c.registered and c.pose_source == "manifest" for c in reg.cameras.values())
    for v, view in cap.views.items():
        assert np.array_equal(reg.cameras[v].cam_from_world, view.cam_from_world)
        assert np.array_equal(reg.cameras[v].K, cap.sensor_of(v).K)
    assert reg.report["views"] == {"registered": 8, "total": 8, "not_registered": []}
    assert reg.report["points3D"] > 100
    assert reg.report["reprojection_error_px"]["mean"] < 1.0
    fracs = [f for f, _ in seen]
    assert fracs[0] == 0.0 and fracs[-1] == 1.0 and fracs == sorted(fracs)


def test_known_poses_texels_lie_on_the_ground_truth_surface(
        known_dome: Path, known_rig_scan: tuple[Registration, Any]) -> None:
    reg, _ = known_rig_scan
    gt = load_ground_truth(known_dome)
    tx = reg.texels
    close = gt.closest(tx.position)
    assert float(close["distance"].max()) < MAX_TEXEL_OFF_SURFACE
    assert float(np.min(np.sum(tx.normal * close["normal"], axis=1))) > MIN_TEXEL_NORMAL_DOT
    frames = tx.frames().astype(np.float64)
    np.testing.assert_allclose(frames @ frames.transpose(0, 2, 1),
                               np.broadcast_to(np.eye(3), frames.shape), atol=1e-5)
    np.testing.assert_allclose(np.cross(tx.tangent, tx.bitangent), tx.normal, atol=1e-5)
    assert reg.report["atlas"]["coverage"] >= MIN_ATLAS_COVERAGE


def test_write_outputs_round_trip(tmp_path: Path,
                                  known_rig_scan: tuple[Registration, Any]) -> None:
    reg, _ = known_rig_scan
    out = write_outputs(reg, tmp_path)
    mesh = read_ply(out.mesh)
    np.testing.assert_allclose(mesh.vertices, reg.mesh.vertices, atol=1e-6)
    assert np.array_equal(mesh.triangles, reg.mesh.triangles)
    assert mesh.triangle_uvs is not None and reg.mesh.triangle_uvs is not None
    np.testing.assert_allclose(mesh.triangle_uvs, reg.mesh.triangle_uvs, atol=1e-6)
    tx = TexelMap.load(out.texels)
    assert len(tx) == len(reg.texels) and tx.resolution == reg.texels.resolution
    assert out.report is not None
    report = json.loads(out.report.read_text())
    assert report["views"]["registered"] == 8
    for key in ("reprojection_error_px", "points3D", "coverage", "alignment", "timings_s",
                "supported_fraction", "warnings"):
        assert key in report
    cams = json.loads(out.cameras.read_text())
    assert len(cams["views"]) == 8 and cams["frame"] == "rig"
    back = out.read()
    assert set(back.poses) == set(reg.cameras)
    for v, c in reg.cameras.items():
        np.testing.assert_array_equal(back.poses[v], c.cam_from_world)
        np.testing.assert_array_equal(back.sensors[c.sensor].params, c.params)


# ============================================================================ uploaded scan


def test_uploaded_scan_is_aligned_to_the_sfm_points(known_dome: Path) -> None:
    cap = load(known_dome / "manifest.json")
    gt = load_ground_truth(known_dome)
    reg = register(cap, files_of(known_dome), RegistrationOptions(**FAST))
    scan_from_world = np.asarray(gt.meta["scan_from_world"])
    rig_from_scan = np.asarray(reg.report["geometry"]["rig_from_scan"])
    scan_v = gt.vertices @ scan_from_world[:, :3].T + scan_from_world[:, 3]
    back = scan_v @ rig_from_scan[:3, :3].T + rig_from_scan[:3, 3]
    err = float(np.linalg.norm(back - gt.vertices, axis=1).mean()) / object_size(gt)
    assert err < SCAN_ALIGNMENT, f"scan aligned to {err:.3%} of the object size"


# ============================================================================ SfM


@pytest.fixture(scope="module")
def sfm_workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("sfm-work")


@pytest.fixture(scope="module")
def dome_progress() -> list[tuple[float, str]]:
    return []


@pytest.fixture(scope="module")
def dome_sfm(sfm_dome: Path, sfm_workdir: Path,
             dome_progress: list[tuple[float, str]]) -> Registration:
    return register(load(sfm_dome / "manifest.json"), files_of(sfm_dome),
                    RegistrationOptions(**FAST), lambda f, s: dome_progress.append((f, s)),
                    workdir=sfm_workdir)


def test_sfm_progress_is_monotonic_and_names_the_stages(
        dome_sfm: Registration, dome_progress: list[tuple[float, str]]) -> None:
    fractions = [f for f, _ in dome_progress]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    stages = " | ".join(s for _, s in dome_progress)
    for word in ("extracting features", "matching", "mapping", "meshing", "stereo: 24/24 views",
                 "UV atlas", "texel map"):
        assert word in stages, stages


def test_an_uploaded_colmap_model_replaces_sfm(dome_sfm: Registration, sfm_dome: Path,
                                               sfm_workdir: Path) -> None:
    """The model pycolmap wrote for the SfM run, uploaded with the capture, is used as is."""
    import hashlib

    from acquisition.manifest import parse_manifest, resolve

    model_dir = next(p.parent for p in sfm_workdir.rglob("images.bin"))
    manifest = json.loads((sfm_dome / "manifest.json").read_text())
    extra = {}
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        rel, path = f"colmap/{name}", model_dir / name
        extra[rel] = path
        manifest["files"].append({"path": rel, "size": path.stat().st_size, "role": "colmap",
                                  "sha256": hashlib.sha256(path.read_bytes()).hexdigest()})
    manifest["colmap_sparse"] = sorted(extra)
    parsed, problems = parse_manifest(manifest)
    assert parsed is not None, problems
    # the pose source is under test, not the mesh: skip the stereo stage
    reg = register(resolve(parsed), files_of(sfm_dome, extra),
                   RegistrationOptions(**FAST, mvs=False))
    assert reg.report["poses"] == "colmap_model"
    assert reg.report["views"]["registered"] == dome_sfm.report["views"]["registered"] == 24
    gt = load_ground_truth(sfm_dome)
    assert centre_errors(reg, gt).mean() / object_size(gt) < RIG_FRAME_CENTRE_ERROR


def test_sfm_dome_registers_all_views(dome_sfm: Registration, sfm_dome: Path) -> None:
    gt = load_ground_truth(sfm_dome)
    assert dome_sfm.report["views"]["registered"] == 24
    assert dome_sfm.report["alignment"]["method"] == "known_centres"
    assert dome_sfm.report["atlas"]["coverage"] >= MIN_ATLAS_COVERAGE
    rig = centre_errors(dome_sfm, gt).mean() / object_size(gt)
    assert rig < RIG_FRAME_CENTRE_ERROR, f"rig-frame camera centres off by {rig:.2%}"


def test_sfm_dome_meets_issue_centre_tolerance(dome_sfm: Registration, sfm_dome: Path) -> None:
    gt = load_ground_truth(sfm_dome)
    err = centre_errors(dome_sfm, gt, align="sim3").mean() / object_size(gt)
    assert err < CENTRE_ERROR, f"camera centres off by {err:.2%} of the object size after Sim3"


def test_sfm_dome_meets_issue_surface_tolerance(dome_sfm: Registration, sfm_dome: Path) -> None:
    """Visual hull + multi-view stereo from SfM poses: the surface the views saw twice."""
    gt = load_ground_truth(sfm_dome)
    e = seen_surface_errors(dome_sfm, gt, align="sim3")
    assert e["accuracy"] < SURFACE_ERROR, e
    assert e["completeness"] < SURFACE_ERROR, e
    rig = seen_surface_errors(dome_sfm, gt)
    assert rig["accuracy"] < RIG_FRAME_SURFACE_ERROR, rig
    assert rig["completeness"] < RIG_FRAME_SURFACE_ERROR, rig
    support = dome_sfm.report["supported_fraction"]
    assert support["stereo"] > 0.0 and support["total"] >= support["stereo"]
    mvs = dome_sfm.report["geometry"]["mvs"]
    assert mvs["points"] > 1000 and mvs["views"] == 24


@pytest.fixture(scope="module")
def coaxial_sfm(sfm_coaxial: Path) -> Registration:
    return register(load(sfm_coaxial / "manifest.json"), files_of(sfm_coaxial),
                    RegistrationOptions(**FAST))


def test_sfm_coaxial_registers_all_views_with_baseline_scale(coaxial_sfm: Registration,
                                                              sfm_coaxial: Path) -> None:
    assert coaxial_sfm.report["views"]["registered"] == 24
    assert coaxial_sfm.report["alignment"]["method"] == "baseline"
    assert coaxial_sfm.report["atlas"]["coverage"] >= MIN_ATLAS_COVERAGE


def test_sfm_coaxial_meets_issue_centre_tolerance(coaxial_sfm: Registration,
                                                  sfm_coaxial: Path) -> None:
    # no rig poses: the frame is object-centred, so compare after a rigid (not Sim3) fit:
    # the scale is what the baseline fixes, and it is tested with it
    gt = load_ground_truth(sfm_coaxial)
    err = float(centre_errors(coaxial_sfm, gt, align="rigid").mean()) / object_size(gt)
    assert err < CENTRE_ERROR, f"camera centres off by {err:.2%} of the object size"


def test_sfm_coaxial_meets_issue_surface_tolerance(coaxial_sfm: Registration,
                                                   sfm_coaxial: Path) -> None:
    """The light moves with the camera: stereo (NCC) and masks must cope with that."""
    gt = load_ground_truth(sfm_coaxial)
    e = seen_surface_errors(coaxial_sfm, gt, align="sim3")
    assert e["accuracy"] < SURFACE_ERROR, e
    assert e["completeness"] < SURFACE_ERROR, e
    assert coaxial_sfm.report["supported_fraction"]["stereo"] > 0.0


# ============================================================================ failures


def test_textureless_object_fails_with_a_reason(tmp_path: Path) -> None:
    root = render_capture("coaxial", tmp_path, size="tiny", seed=0, poses="unknown",
                          albedo="uniform")
    with pytest.raises(RegistrationError) as info:
        register(load(root), files_of(root.parent), RegistrationOptions(**FAST))
    assert info.value.reason == "too_few_features"
    assert "weakly textured" in str(info.value)


def test_too_few_views_fail_with_a_reason(tmp_path: Path) -> None:
    root = render_capture("dome", tmp_path, size="tiny", seed=0, n_views=3, n_lights=1,
                          poses="approximate")
    with pytest.raises(RegistrationError) as info:
        register(load(root), files_of(root.parent), RegistrationOptions(**FAST))
    assert info.value.reason == "too_few_views"
    assert "3 view(s)" in str(info.value)
