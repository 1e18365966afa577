"""The synthetic renderer against its own ground truth, through the files it writes."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from acquisition.imageio import ResponseCurve, merge_brackets, read_image
from acquisition.manifest import CaptureManifest, ResolvedCapture, resolve
from acquisition.synthetic import (
    GroundTruth,
    evaluate_brdf,
    ground_truth_brdf,
    load_ground_truth,
    render_capture,
)
from acquisition.validate import inspect_capture


def _resolved(manifest_path: Path) -> ResolvedCapture:
    return resolve(CaptureManifest.model_validate_json(manifest_path.read_text()))


def _rays(rc: ResolvedCapture, view_id: str, pose: np.ndarray | None = None):
    """Rays through pixel centres built from the manifest alone (COLMAP: centre at +0.5)."""
    view = rc.views[view_id]
    sensor = rc.sensor_of(view_id)
    pose = view.cam_from_world if pose is None else pose
    cols, rows = np.meshgrid(np.arange(sensor.width), np.arange(sensor.height))
    pix = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5, np.ones(cols.size)], axis=1)
    d = (np.linalg.inv(sensor.K) @ pix.T).T @ pose[:, :3]  # Rᵀ · K⁻¹ · pixel
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centre = -pose[:, :3].T @ pose[:, 3]
    return centre, d, (sensor.height, sensor.width)


def _expected(gt: GroundTruth, centre, d, light_pos, intensity):
    rays = np.concatenate([np.broadcast_to(centre, d.shape), d], axis=1).astype(np.float32)
    ans = gt.scene().cast_rays(o3d.core.Tensor(rays))
    hit = np.isfinite(ans["t_hit"].numpy())
    s = gt.surface(ans["primitive_ids"].numpy()[hit], ans["primitive_uvs"].numpy()[hit])
    to_l = light_pos - s["point"]
    d2 = np.sum(to_l**2, axis=1)
    wi = gt.to_local(s, to_l / np.sqrt(d2)[:, None])
    wo_w = centre - s["point"]
    wo = gt.to_local(s, wo_w / np.linalg.norm(wo_w, axis=1, keepdims=True))
    lit = ~gt.occluded(s["point"], s["face_normal"], light_pos)
    cos_i = np.clip(wi[:, 2], 0, None)
    value = ground_truth_brdf(gt, s["texel"], wi, wo) * (intensity * (cos_i * lit / d2)[:, None])
    return hit, value, lit, cos_i


@pytest.mark.parametrize("name", ["dome_capture", "planar_capture", "coaxial_capture"])
def test_rendered_capture_has_no_problems(name: str, request: pytest.FixtureRequest) -> None:
    mpath: Path = request.getfixturevalue(name)
    assert inspect_capture(mpath) == []
    m = CaptureManifest.model_validate_json(mpath.read_text())
    listed = {f.path for f in m.files}
    on_disk = {p.relative_to(mpath.parent).as_posix() for p in mpath.parent.rglob("*")
               if p.is_file() and "ground_truth" not in p.parts and p.name != "manifest.json"}
    assert listed == on_disk


def test_dome_pixels_equal_brdf_times_cosine_over_distance_squared(dome_capture: Path) -> None:
    rc = _resolved(dome_capture)
    gt = load_ground_truth(dome_capture.parent)
    worst, n_checked, n_obj = 0.0, 0, 0
    for im in rc.images[::3]:
        centre, d, hw = _rays(rc, im.view)
        light = rc.lights[im.light]
        hit, value, _, _ = _expected(gt, centre, d, rc.light_position(im), light.intensity)
        img = read_image(dome_capture.parent / im.file).reshape(-1, 3) / im.exposure_s
        assert np.all(img[~hit] == 0.0), "background must be black"
        got = img[hit]
        err = np.abs(got - value) / np.maximum(np.abs(value), 1e-3)
        worst = max(worst, float(err.max()))
        n_checked += 1
        n_obj += int(hit.sum())
        assert hit.mean() > 0.3  # the object spans most of the image
    assert n_obj > 0 and n_checked >= 8
    assert worst < 1e-4, worst


def test_planar_pixels_against_analytic_plane(planar_capture: Path) -> None:
    """Fully independent of the renderer's geometry: ray-plane intersection by hand."""
    rc = _resolved(planar_capture)
    gt = load_ground_truth(planar_capture.parent)
    size, tex = gt.meta["object"]["size_m"], gt.texture_size
    worst = 0.0
    for im in [i for i in rc.images if i.file.endswith(".exr")]:
        centre, d, _ = _rays(rc, im.view)
        s = -centre[2] / d[:, 2]
        p = centre + s[:, None] * d
        u, v = (p[:, 0] + size / 2) / size, (p[:, 1] + size / 2) / size
        inside = (u > 0) & (u < 1) & (v > 0) & (v < 1)
        fu, fv = u * tex, (1 - v) * tex
        safe = inside & (np.abs(fu - np.round(fu)) > 1e-3) & (np.abs(fv - np.round(fv)) > 1e-3)
        texel = np.floor(fv).astype(int) * tex + np.floor(fu).astype(int)
        lpos, inten = rc.light_position(im), rc.lights[im.light].intensity
        to_l = lpos - p
        d2 = np.sum(to_l**2, axis=1)
        wi = to_l / np.sqrt(d2)[:, None]  # the plane's local frame is the world frame
        wo = (centre - p) / np.linalg.norm(centre - p, axis=1, keepdims=True)
        expect = gt.brdf(texel[safe], wi[safe], wo[safe]) * (inten * (wi[safe, 2] / d2[safe])[:, None])
        img = read_image(planar_capture.parent / im.file).reshape(-1, 3)
        assert np.all(img[~inside & (np.abs(u - 0.5) > 0.51)] == 0.0)
        err = np.abs(img[safe] - expect) / np.maximum(expect, 1e-3)
        worst = max(worst, float(err.max()))
    assert worst < 1e-4, worst


def test_planar_ldr_brackets_merge_to_the_hdr_image(planar_capture: Path) -> None:
    rc = _resolved(planar_capture)
    assert rc.colour.encoding == "response_curve"
    curve = ResponseCurve.from_file(planar_capture.parent / rc.colour.response_curve)
    groups: dict[str, list] = {}
    for im in rc.images:
        if im.bracket is not None:
            groups.setdefault(im.bracket, []).append(im)
    assert len(groups) == 4 * 3 and all(len(g) == 3 for g in groups.values())
    ims = groups["v000/l000"]
    lin = [read_image(planar_capture.parent / i.file, "response_curve", curve) for i in ims]
    merged = merge_brackets(lin, [i.exposure_s for i in ims])
    hdr = read_image(planar_capture.parent / "images/v000_l000.exr")
    mask = hdr.sum(axis=2) > 0.05
    rel = np.abs(merged - hdr)[mask] / hdr[mask]
    assert np.median(rel) < 0.02 and np.percentile(rel, 95) < 0.06


def test_cast_shadows_are_present_and_black(dome_capture: Path) -> None:
    rc = _resolved(dome_capture)
    gt = load_ground_truth(dome_capture.parent)
    shadowed_total, facing_total = 0, 0
    for im in rc.images:
        centre, d, _ = _rays(rc, im.view)
        hit, _value, lit, cos_i = _expected(gt, centre, d, rc.light_position(im),
                                            rc.lights[im.light].intensity)
        img = read_image(dome_capture.parent / im.file).reshape(-1, 3)[hit]
        cast = (cos_i > 0.1) & ~lit  # facing the light, yet in shadow
        assert np.all(img[cast] == 0.0)
        shadowed_total += int(cast.sum())
        facing_total += int((cos_i > 0.1).sum())
    assert shadowed_total > 0.01 * facing_total, (shadowed_total, facing_total)


def test_coaxial_light_follows_camera_and_unknown_poses(coaxial_capture: Path) -> None:
    rc = _resolved(coaxial_capture)
    gt = load_ground_truth(coaxial_capture.parent)
    assert all(v.cam_from_world is None for v in rc.views.values())
    ref = rc.scale_reference
    assert ref is not None and ref.kind == "baseline"
    poses = {k: np.asarray(c["cam_from_world"]) for k, c in gt.cameras.items()}
    cen = {k: -p[:, :3].T @ p[:, 3] for k, p in poses.items()}
    assert ref.distance == pytest.approx(np.linalg.norm(cen[ref.view_a] - cen[ref.view_b]))
    (light,) = rc.lights.values()
    im = rc.images[5]
    pose = poses[im.view]
    lpos = light.position_for(pose)
    assert np.linalg.norm(lpos - cen[im.view]) == pytest.approx(np.linalg.norm(light.offset))
    centre, d, _ = _rays(rc, im.view, pose)
    hit, value, _, _ = _expected(gt, centre, d, lpos, light.intensity)
    img = read_image(coaxial_capture.parent / im.file).reshape(-1, 3)
    err = np.abs(img[hit] - value) / np.maximum(value, 1e-3)
    assert err.max() < 1e-4
    # the uploaded scan is the ground-truth mesh moved by a known rigid transform
    scan = o3d.t.io.read_triangle_mesh(str(coaxial_capture.parent / "scan.ply"))
    move = np.asarray(gt.meta["scan_from_world"])
    np.testing.assert_allclose(scan.vertex.positions.numpy(),
                               gt.vertices @ move[:, :3].T + move[:, 3], atol=1e-6)
    assert rc.geometry is not None and rc.geometry.frame == "unknown"


def test_ground_truth_brdf_properties(dome_capture: Path) -> None:
    gt = load_ground_truth(dome_capture)
    rng = np.random.default_rng(0)
    n = 2000
    texel = rng.integers(0, gt.texture_size**2, size=n)
    wi = rng.normal(size=(n, 3))
    wo = rng.normal(size=(n, 3))
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]) + 0.05, np.abs(wo[:, 2]) + 0.05
    f = gt.brdf(texel, wi, wo)
    assert np.all(f >= 0) and np.all(np.isfinite(f))
    np.testing.assert_allclose(f, gt.brdf(texel, wo, wi), rtol=1e-10)  # reciprocity
    uv = gt.uv_of_texel(texel)
    np.testing.assert_array_equal(gt.texel_of_uv(uv), texel)
    np.testing.assert_allclose(gt.brdf(uv, wi, wo), f)
    below = wi.copy()
    below[:, 2] *= -1
    assert np.all(gt.brdf(texel, below, wo) == 0)
    # a pure-matte texel is albedo / π
    w = np.zeros((1, 3))
    w[0, 0] = 1.0
    a = np.array([[0.5, 0.25, 0.125]])
    np.testing.assert_allclose(evaluate_brdf(a, w, wi[:1], wo[:1]), a / np.pi)
    # the anisotropic material is anisotropic: α_x (tangent) 0.08 < α_y 0.35, so the lobe
    # is narrower when the half vector tilts toward the tangent
    w = np.array([[0.0, 0.0, 1.0]])
    h = np.array([[np.sin(0.6), 0.0, np.cos(0.6)]])
    h2 = np.array([[0.0, np.sin(0.6), np.cos(0.6)]])
    assert evaluate_brdf(a, w, h2, h2)[0, 0] > 5 * evaluate_brdf(a, w, h, h)[0, 0]
    # frames: orthonormal, on the mesh, texel lookups agree with the maps
    fr = gt.closest(gt.vertices[::7] * 1.01)
    for k in ("normal", "tangent", "bitangent"):
        np.testing.assert_allclose(np.linalg.norm(fr[k], axis=1), 1.0, atol=1e-9)
    assert np.abs(np.sum(fr["normal"] * fr["tangent"], axis=1)).max() < 1e-9
    assert fr["distance"].max() < 0.02


def test_deterministic_for_a_seed(tmp_path: Path) -> None:
    kw = dict(size="tiny", n_views=2, n_lights=2, image_size=96, texture_size=256, noise=0.02)

    def digest(folder: Path) -> dict[str, str]:
        return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(folder.rglob("*")) if p.is_file()}

    a = render_capture("dome", tmp_path / "a", seed=3, **kw)
    b = render_capture("dome", tmp_path / "b", seed=3, **kw)
    c = render_capture("dome", tmp_path / "c", seed=4, **kw)
    assert digest(a.parent) == digest(b.parent)
    da, dc = digest(a.parent), digest(c.parent)
    assert da["images/v000_l000.exr"] != dc["images/v000_l000.exr"]
    assert json.loads(a.read_text())["metadata"]["seed"] == 3
