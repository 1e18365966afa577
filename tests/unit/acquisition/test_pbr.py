"""The Mitsuba test renderer (tests.support.pbr): its conventions, checked against the
project's OpenCV/COLMAP cameras and v-up texels, and its captures against their ground truth.

Mitsuba's conventions are verified here, not assumed: camera frame (x left, y up), film
pixel (c, r) covering [c, c+1) × [r, r+1) (COLMAP cx = W/2), bitmap rows sampled v-down,
``bsdf.eval`` including the light's cosine.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from acquisition import synthetic as syn
from acquisition.imageio import read_image
from acquisition.manifest import CaptureManifest, resolve
from acquisition.validate import inspect_capture
from tests.support import pbr

mi = pytest.importorskip("mitsuba")


def _geometry(verts: np.ndarray, tris: np.ndarray, uvs: np.ndarray) -> SimpleNamespace:
    return SimpleNamespace(vertices=verts, triangles=tris, triangle_uvs=uvs,
                           vertex_normals=syn.vertex_normals(verts, tris))


def _scene(geo: SimpleNamespace, bsdf: dict | None = None, texture: int = 4) -> pbr.MitsubaScene:
    t = texture
    return pbr.MitsubaScene(geo, np.full((t, t, 3), 0.5, np.float32), np.full((t, t), 0.5),
                            np.zeros((t, t)), max_depth=2) if bsdf is None else \
        _CustomScene(geo, bsdf)


class _CustomScene(pbr.MitsubaScene):
    """The same mesh and sensor code with another BSDF (diffuse bitmaps for the texel test)."""

    def __init__(self, geo: SimpleNamespace, bsdf: dict):
        m = pbr.mitsuba()
        self.bsdf = m.load_dict(bsdf)
        mesh = pbr.mitsuba_mesh(geo.vertices, geo.triangles, geo.vertex_normals,
                                geo.triangle_uvs, self.bsdf)
        self.scene = m.load_dict({"type": "scene", "object": mesh,
                                  "light": {"type": "point", "position": [0.0, 0.0, 1.0],
                                            "intensity": {"type": "rgb", "value": [1, 1, 1]}},
                                  "integrator": {"type": "path", "max_depth": 2}})
        self.params = m.traverse(self.scene)
        self._aov = m.load_dict({"type": "aov", "aovs": pbr.AOVS})


def _camera(centre: np.ndarray, width: int, height: int, focal: float):
    k = np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
    return k, syn.look_at(np.asarray(centre, dtype=np.float64))


def _project_opencv(k: np.ndarray, pose: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV pinhole (integer pixel centres: cx − 0.5): (N,2) pixel coordinates, depth."""
    k_cv = k.copy()
    k_cv[0, 2] -= 0.5
    k_cv[1, 2] -= 0.5
    pc = pts @ pose[:, :3].T + pose[:, 3]
    uvw = pc @ k_cv.T
    return uvw[:, :2] / uvw[:, 2:3], pc[:, 2]


def _interior(depth: np.ndarray) -> np.ndarray:
    """Pixels whose 3×3 neighbourhood is all on the object (no silhouette mixing)."""
    hit = depth > 0
    ok = hit.copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            ok &= np.roll(np.roll(hit, dr, 0), dc, 1)
    ok[[0, -1], :] = False
    ok[:, [0, -1]] = False
    return ok


# ============================================================================ conventions


def test_position_aov_reprojects_onto_opencv_pixel_centres() -> None:
    """Camera frame and pixel convention: every surface point Mitsuba sees in pixel (r, c)
    projects, through the OpenCV pinhole of the manifest (cx − 0.5), onto (c, r). A camera
    frame taken as OpenCV would put it at (W−1−c, H−1−r); a pixel-centre mistake, ½ px off."""
    verts, tris, uvs = syn.swatch()
    scene = _scene(_geometry(verts, tris, uvs))
    w, h = 48, 40  # not square: a swapped axis shows
    k, pose = _camera(syn.ring_centres(1, 0.35, (55.0,), 360.0)[0] + np.array([0.01, 0.0, 0.0]),
                      w, h, 150.0)
    aov = scene.aovs(pbr.sensor_dict(k, pose, w, h, 256), spp=256)
    ok = _interior(aov["depth"])
    assert ok.sum() > 0.4 * w * h
    rows, cols = np.nonzero(ok)
    xy, z = _project_opencv(k, pose, aov["position"][ok].astype(np.float64))
    err = xy - np.stack([cols, rows], axis=1)
    assert np.abs(err.mean(axis=0)).max() < 0.02, err.mean(axis=0)
    assert np.percentile(np.abs(err), 99) < 0.1
    # the depth AOV is the distance along the ray, not the camera z
    dist = np.linalg.norm(aov["position"][ok] - (-pose[:, :3].T @ pose[:, 3]), axis=1)
    assert np.allclose(aov["depth"][ok], dist, rtol=2e-4)
    assert np.allclose(aov["normal"][ok], [0.0, 0.0, 1.0], atol=1e-5)


def test_mesh_vertices_project_onto_the_position_aov() -> None:
    """Mesh vertices projected with the OpenCV pinhole land where Mitsuba saw them: the
    position AOV interpolated at the projected (sub-pixel) location is the vertex."""
    verts, tris, uvs = syn.bumpy_sphere(6, 256, 0)
    scene = _scene(_geometry(verts, tris, uvs))
    w = h = 64
    k, pose = _camera(syn.ring_centres(1, 0.6, (30.0,), 360.0)[0], w, h,
                      0.42 * w / math.tan(math.asin(syn.OBJECT_RADIUS / 0.6)))
    aov = scene.aovs(pbr.sensor_dict(k, pose, w, h, 128), spp=128)
    xy, z = _project_opencv(k, pose, verts)
    ok = _interior(aov["depth"])
    c0, r0 = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
    inside = (c0 >= 1) & (r0 >= 1) & (c0 < w - 2) & (r0 < h - 2)
    c0, r0, idx = c0[inside], r0[inside], np.flatnonzero(inside)
    quad = ok[r0, c0] & ok[r0 + 1, c0] & ok[r0, c0 + 1] & ok[r0 + 1, c0 + 1]
    c0, r0, idx = c0[quad], r0[quad], idx[quad]
    fx, fy = (xy[idx, 0] - c0)[:, None], (xy[idx, 1] - r0)[:, None]
    p = aov["position"].astype(np.float64)
    interp = ((1 - fx) * (1 - fy) * p[r0, c0] + fx * (1 - fy) * p[r0, c0 + 1]
              + (1 - fx) * fy * p[r0 + 1, c0] + fx * fy * p[r0 + 1, c0 + 1])
    centre = -pose[:, :3].T @ pose[:, 3]
    visible = np.abs(np.linalg.norm(interp - centre, axis=1)
                     - np.linalg.norm(verts[idx] - centre, axis=1)) < 0.005
    view_dir = (centre - verts[idx]) / np.linalg.norm(centre - verts[idx], axis=1, keepdims=True)
    facing = np.sum(_geometry(verts, tris, uvs).vertex_normals[idx] * view_dir, axis=1) > 0.5
    sel = visible & facing
    assert sel.sum() > 40
    # the AOV point found at the vertex's projection projects back onto it (sub-pixel; a
    # half-pixel convention error gives 0.7 px, a flipped camera frame tens of pixels)
    back, _ = _project_opencv(k, pose, interp[sel])
    miss = np.linalg.norm(back - xy[idx][sel], axis=1)
    assert np.median(miss) < 0.05, np.median(miss)
    assert np.percentile(miss, 90) < 0.1
    # and it is the vertex, up to the corner the bilinear interpolation cuts (< ½ pixel)
    footprint = z[idx][sel] / k[0, 0]
    assert np.median(np.linalg.norm(interp[sel] - verts[idx][sel], axis=1) / footprint) < 0.3


def test_bitmap_rows_follow_the_project_texel_convention() -> None:
    """A texture of known content rendered as emission (an ``area`` emitter with the bitmap
    radiance, through :func:`pbr.bitmap_texture` as every map is): at a pixel with UV (u, v)
    the colour is texel (row = floor((1 − v)·T), col = floor(u·T)) of the v-up project map."""
    t = 8
    rows, cols = np.meshgrid(np.arange(t), np.arange(t), indexing="ij")
    tex = np.stack([(cols + 0.5) / t, (rows + 0.5) / t, np.full((t, t), 0.25)], axis=2)
    verts, tris, uvs = syn.swatch()
    m = pbr.mitsuba()
    black = m.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": [0, 0, 0]}})
    glow = m.load_dict({"type": "area", "radiance": pbr.bitmap_texture(tex)})
    mesh = pbr.mitsuba_mesh(verts, tris, syn.vertex_normals(verts, tris), uvs, black,
                            emitter=glow)
    scene = m.load_dict({"type": "scene", "object": mesh,
                         "integrator": {"type": "path", "max_depth": 1}})
    w = h = 64
    k, pose = _camera(np.array([0.0, 0.0, 0.5]), w, h, 0.5 * w / math.tan(math.atan(0.06 / 0.5)))
    sensor = m.load_dict(pbr.sensor_dict(k, pose, w, h, 16))
    img = np.array(m.render(scene, sensor=sensor, spp=16))[:, :, :3]
    m.render(scene, sensor=sensor, integrator=m.load_dict({"type": "aov", "aovs": "uv:uv"}),
             spp=16)
    uv = {n: np.array(b) for n, b in sensor.film().bitmap().split()}["uv"]
    hit = _interior(uv.sum(axis=2))  # silhouette pixels average the UV with 0
    tu, tv = uv[..., 0] * t, (1.0 - uv[..., 1]) * t
    # pixels well inside one texel (a pixel spans ~0.15 texel here)
    far = (np.abs(tu - np.round(tu)) > 0.2) & (np.abs(tv - np.round(tv)) > 0.2) & hit
    assert far.sum() > 0.2 * w * h
    expect = tex[np.floor(tv[far]).astype(int), np.floor(tu[far]).astype(int)]
    assert np.abs(img[far] - expect).max() < 1e-4
    alb = img
    # and the project's GroundTruth helpers agree (texel_of_uv / uv_of_texel)
    gt = pbr.PBRGroundTruth(rig="planar", vertices=verts, triangles=tris,
                            vertex_normals=syn.vertex_normals(verts, tris), triangle_uvs=uvs,
                            triangle_tangents=syn.triangle_tangents(verts, tris, uvs),
                            albedo=tex.astype(np.float32), weights=np.ones((t, t, 1), np.float32),
                            texel_valid=np.ones((t, t), bool), materials=[])
    texel = gt.texel_of_uv(uv[far].astype(np.float64))
    assert np.abs(gt.albedo.reshape(-1, 3)[texel] - alb[far]).max() < 1e-4


def test_brdf_is_mitsuba_eval_over_the_light_cosine() -> None:
    """On a Lambertian the ground-truth BRDF is base_color/π and ``value`` = BRDF·cos θi;
    texels and UVs address the same (v-up) texel; below the horizon is 0."""
    t = 4
    rng = np.random.default_rng(0)
    tex = rng.uniform(0.1, 0.9, size=(t, t, 3)).astype(np.float32)
    m = pbr.mitsuba()
    verts, tris, uvs = syn.swatch()
    gt = pbr.PBRGroundTruth(rig="planar", vertices=verts, triangles=tris,
                            vertex_normals=syn.vertex_normals(verts, tris), triangle_uvs=uvs,
                            triangle_tangents=syn.triangle_tangents(verts, tris, uvs),
                            albedo=tex, weights=np.ones((t, t, 1), np.float32),
                            texel_valid=np.ones((t, t), bool), materials=[])
    gt._mitsuba = SimpleNamespace(bsdf=m.load_dict(
        {"type": "diffuse", "reflectance": pbr.bitmap_texture(tex)}))
    n = 200
    texel = rng.integers(0, t * t, size=n)
    wi = rng.normal(size=(n, 3))
    wo = rng.normal(size=(n, 3))
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]) + 0.05, np.abs(wo[:, 2]) + 0.05
    f = gt.brdf(texel, wi, wo)
    assert np.allclose(f, tex.reshape(-1, 3)[texel] / math.pi, rtol=1e-5)
    assert np.allclose(gt.brdf(gt.uv_of_texel(texel), wi, wo), f)
    cos_i = wi[:, 2] / np.linalg.norm(wi, axis=1)
    assert np.allclose(gt.value(texel, wi, wo), f * cos_i[:, None], rtol=1e-5)
    below = wi.copy()
    below[:, 2] *= -1
    assert not gt.brdf(texel, below, wo).any()
    assert not gt.brdf(texel, wi, below).any()


# ============================================================================ captures


@pytest.fixture(scope="module")
def planar(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return pbr.render_pbr_capture("planar", tmp_path_factory.mktemp("pbr_planar"), n_views=2,
                                  n_lights=3, image_size=96, spp=4, texture_size=32,
                                  holdout_every=3, holdout_spp=16)


@pytest.fixture(scope="module")
def dome() -> Path:
    return pbr.cached_pbr_capture("dome", n_views=2, n_lights=2, image_size=64, spp=8,
                                  texture_size=128, subdiv=12)


def test_capture_is_a_valid_manifest_with_ground_truth_beside_it(planar: Path) -> None:
    assert inspect_capture(planar) == []
    m = CaptureManifest.model_validate_json(planar.read_text())
    listed = {f.path for f in m.files}
    on_disk = {p.relative_to(planar.parent).as_posix() for p in planar.parent.rglob("*")
               if p.is_file() and "ground_truth" not in p.parts and p.name != "manifest.json"}
    assert listed == on_disk
    assert m.sensors[0].params[2:] == [48.0, 48.0]  # COLMAP cx = W/2
    held = json.loads((planar.parent / "ground_truth" / "heldout.json").read_text())["images"]
    assert len(held) == 2 and len(m.images) == 2 * 3 - 2
    assert all(h["spp"] == 16 for h in held)
    assert {(h["view"], h["light"]) for h in held}.isdisjoint({(i.view, i.light) for i in m.images})
    gt = pbr.load_pbr_ground_truth(planar)
    assert isinstance(gt, syn.GroundTruth)
    for name in ("base_color", "roughness", "metallic", "region", "texel_valid"):
        assert getattr(gt, name).shape[:2] == (32, 32)
    # every region is present; metal is metallic and gold, the others dielectric
    reg = gt.region[gt.texel_valid]
    assert set(np.unique(reg)) == {0, 1, 2}
    assert np.all(gt.metallic[gt.region == 2] == 1) and np.all(gt.metallic[gt.region != 2] == 0)
    assert np.allclose(np.median(gt.base_color[gt.region == 2], axis=0), [1.0, 0.78, 0.34],
                       atol=0.1)
    assert np.median(gt.roughness[gt.region == 0]) > 0.8 > 0.4 > np.median(gt.roughness[gt.region == 1])
    t = np.arange(32 * 32)
    assert np.array_equal(gt.region_of_texel(t), gt.region.reshape(-1))
    assert np.array_equal(gt.region_of_texel(gt.uv_of_texel(t)), gt.region.reshape(-1))
    # the BSDF reads the texel the maps say: a metal texel seen and lit head-on is GGX at
    # its peak, F0 = base colour, D = 1/(π α²), α = roughness²: f = base / (4π r⁴)
    metal = np.flatnonzero(gt.region.reshape(-1) == 2)
    n = np.array([0.0, 0.0, 1.0])
    f = gt.brdf(metal, n, n)
    r = gt.roughness.reshape(-1)[metal].astype(np.float64)
    expect = gt.base_color.reshape(-1, 3)[metal] / (4 * math.pi * r[:, None] ** 4)
    assert np.allclose(f, expect, rtol=1e-4)
    aov = gt.load_aovs("v000")
    assert aov["position"].shape == (96, 96, 3) and aov["uv"].shape == (96, 96, 2)
    assert aov["depth"].shape == (96, 96) and aov["position"].dtype == np.float32
    assert aov["hit"].dtype == bool and aov["hit"].mean() > 0.3


def test_planar_pixels_are_the_ground_truth_bsdf_times_irradiance(planar: Path) -> None:
    """End to end through the files: on the flat swatch (no interreflection, point lights:
    no Monte Carlo noise left but the pixel footprint) every pixel inside one texel is
    ``value(uv, wi, wo) · I / d²`` with the manifest's camera, light and intensity, the
    texel found by the project's convention and the BSDF from ``load_pbr_ground_truth``."""
    rc = resolve(CaptureManifest.model_validate_json(planar.read_text()))
    gt = pbr.load_pbr_ground_truth(planar)
    t = gt.texture_size
    checked = 0
    for im in rc.images:
        aov = gt.load_aovs(im.view)
        img = read_image(planar.parent / im.file).astype(np.float64)
        uv = aov["uv"].astype(np.float64)
        tu, tv = uv[..., 0] * t, (1.0 - uv[..., 1]) * t
        # a pixel spans ~0.4 texel: keep those whose footprint stays inside one texel
        ok = (_interior(aov["depth"]) & (np.abs(tu - np.round(tu)) > 0.3)
              & (np.abs(tv - np.round(tv)) > 0.3))
        p = aov["position"][ok].astype(np.float64)
        light = rc.light_position(im)
        centre = rc.views[im.view].centre
        to_l = light - p
        d2 = np.sum(to_l**2, axis=1)
        wi = to_l / np.sqrt(d2)[:, None]
        wo = centre - p
        wo /= np.linalg.norm(wo, axis=1, keepdims=True)
        # the swatch's local frame is the rig frame (n = +z)
        expect = gt.value(uv[ok], wi, wo) * (rc.lights[im.light].intensity / d2[:, None])
        got = img[ok]
        bright = expect.sum(axis=1) > 1e-3
        rel = np.abs(got[bright] - expect[bright]).sum(axis=1) / expect[bright].sum(axis=1)
        assert np.median(rel) < 0.01, (im.file, np.median(rel))
        assert np.percentile(rel, 90) < 0.05, (im.file, np.percentile(rel, 90))
        checked += int(bright.sum())
    assert checked > 1500


def test_dome_sees_what_the_project_ray_caster_sees(dome: Path) -> None:
    """The blob from the manifest's camera: the project's own ray caster (COLMAP pixel
    centres, Open3D) and the saved AOVs (Mitsuba's own ray through each pixel centre) hit
    the same pixels at the same surface points, normals and UVs; the ``aov`` integrator's
    pixel averages agree with them to a fraction of a pixel."""
    gt = pbr.load_pbr_ground_truth(dome)
    for view in gt.cameras:
        surf = gt.cast(view)
        aov = gt.load_aovs(view)
        hit = aov["hit"]
        assert hit.sum() > 500 and np.array_equal(hit, aov["depth"] > 0)
        assert (surf["hit"] != hit).mean() < 0.005  # grazing silhouette pixels only
        ok = hit & surf["hit"]
        pos = np.zeros((*hit.shape, 3))
        pos[surf["hit"]] = surf["point"]
        cam = gt.cameras[view]
        footprint = aov["depth"][ok] / cam["K"][0][0]
        miss = np.linalg.norm(pos[ok] - aov["position"][ok], axis=1) / footprint
        assert np.median(miss) < 0.01 and np.percentile(miss, 99) < 0.05
        nrm = np.zeros((*hit.shape, 3))
        nrm[surf["hit"]] = surf["normal"]
        assert np.percentile(np.sum(nrm[ok] * aov["normal"][ok], axis=1), 1) > 0.9999
        uv = np.zeros((*hit.shape, 2))
        uv[surf["hit"]] = surf["uv"]
        assert np.percentile(np.abs(uv[ok] - aov["uv"][ok]), 99) < 1e-4
        centre = -np.asarray(cam["cam_from_world"])[:, :3].T @ np.asarray(cam["cam_from_world"])[:, 3]
        assert np.allclose(aov["depth"][ok], np.linalg.norm(pos[ok] - centre, axis=1), atol=5e-5)
    avg = gt.aovs(view, spp=16)
    inner = _interior(avg["depth"]) & _interior(aov["depth"])
    miss = np.linalg.norm(avg["position"][inner] - aov["position"][inner], axis=1)
    assert np.median(miss / (aov["depth"][inner] / cam["K"][0][0])) < 0.1


def test_dome_registration_image_is_the_sum_of_its_lights(dome: Path) -> None:
    m = CaptureManifest.model_validate_json(dome.read_text())
    root = dome.parent
    for reg in m.registration_images:
        total = sum(read_image(root / i.file).astype(np.float64)
                    for i in m.images if i.view == reg.view)
        r = read_image(root / reg.file).astype(np.float64)
        assert np.allclose(r, total, rtol=1e-5, atol=1e-6)
    assert len(m.registration_images) == 2
    # light intensities: tinted per light by at most ±10 %
    for light in m.lights:
        i = np.asarray(light.intensity)
        assert np.all(np.abs(i / 2.2 - 1.0) <= 0.1 + 1e-9)
    assert len({tuple(li.intensity) for li in m.lights}) == len(m.lights)


def test_render_image_reproduces_a_captured_image(dome: Path) -> None:
    """``render_image`` renders the capture's scene: the same view and light give the same
    image up to Monte Carlo noise (another seed)."""
    rc = resolve(CaptureManifest.model_validate_json(dome.read_text()))
    im = rc.images[0]
    light = rc.lights[im.light]
    again = pbr.render_image(dome, im.view, rc.light_position(im), light.intensity, spp=8, seed=99)
    shot = read_image(dome.parent / im.file).astype(np.float64)
    assert again.shape == shot.shape
    obj = shot.sum(axis=2) > 0
    rel = np.abs(again[obj].sum() - shot[obj].sum()) / shot[obj].sum()
    assert rel < 0.02
    assert not np.array_equal(again, shot)  # a different seed: different noise


def test_render_is_reused_when_nothing_changed(tmp_path: Path) -> None:
    kw = {"n_views": 1, "n_lights": 1, "image_size": 16, "spp": 2, "texture_size": 32}
    m1 = pbr.render_pbr_capture("planar", tmp_path, **kw)
    stamp = (tmp_path / pbr.STAMP).read_text()
    mtime = (tmp_path / "images" / "v000_l000.exr").stat().st_mtime_ns
    t0 = time.perf_counter()
    assert pbr.render_pbr_capture("planar", tmp_path, **kw) == m1
    assert time.perf_counter() - t0 < 1.0
    assert (tmp_path / "images" / "v000_l000.exr").stat().st_mtime_ns == mtime
    pbr.render_pbr_capture("planar", tmp_path, **dict(kw, spp=3))
    assert (tmp_path / pbr.STAMP).read_text() != stamp


def test_bad_parameters_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown rig"):
        pbr.render_pbr_capture("turntable", tmp_path, n_views=2)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="only valid for coaxial"):
        pbr.render_pbr_capture("dome", tmp_path, n_views=2, poses="unknown")


@pytest.fixture(scope="module")
def coaxial() -> Path:
    return pbr.cached_pbr_capture("coaxial", n_views=4, image_size=48, spp=8, poses="unknown",
                                  texture_size=128, subdiv=12, holdout_every=3)


def test_coaxial_capture_with_unknown_poses(coaxial: Path) -> None:
    """No poses in the manifest, a baseline between the first two true camera centres, and
    the light at the manifest's camera-frame offset: re-rendering a view with the light
    placed by the project's own resolver reproduces the shot (another seed); the offset
    mirrored does not. The held-out view (v002) is not in the manifest; its image is."""
    assert inspect_capture(coaxial) == []
    m = CaptureManifest.model_validate_json(coaxial.read_text())
    assert all(v.pose == "unknown" and v.cam_from_world is None for v in m.views)
    assert not m.registration_images and len(m.images) == 3
    assert [v.id for v in m.views] == ["v000", "v001", "v003"]
    held = json.loads((coaxial.parent / "ground_truth" / "heldout.json").read_text())["images"]
    assert [(h["view"], h["light"]) for h in held] == [("v002", "coax")]
    gt = pbr.load_pbr_ground_truth(coaxial)
    centres = {v: -np.asarray(c["cam_from_world"])[:, :3].T @ np.asarray(c["cam_from_world"])[:, 3]
               for v, c in gt.cameras.items()}
    ref = m.scale_reference
    assert ref is not None and ref.kind == "baseline"
    assert ref.distance == pytest.approx(np.linalg.norm(centres[ref.view_a] - centres[ref.view_b]))
    rc = resolve(m)
    light = rc.lights[m.lights[0].id]
    assert np.all(np.abs(light.intensity / 0.6 - 1.0) <= 0.1 + 1e-9)
    im = rc.images[1]
    pose = np.asarray(gt.cameras[im.view]["cam_from_world"])

    def error(position: np.ndarray, view: str = im.view, file: str = im.file) -> float:
        """Relative L1 over 4×4 blocks (per pixel, Monte Carlo and texture aliasing noise at
        8 spp is ~15 %)."""
        shot = read_image(coaxial.parent / file).astype(np.float64)
        again = pbr.render_image(coaxial, view, position, light.intensity, spp=8, seed=5)
        assert not np.array_equal(again, shot)  # another seed: other noise
        a, b = (x.reshape(12, 4, 12, 4, 3).sum(axis=(1, 3)) for x in (again, shot))
        return float(np.abs(a - b).sum() / b.sum())

    right = error(light.position_for(pose))
    mirrored = pose[:, :3].T @ (-np.asarray(m.lights[0].offset) - pose[:, 3])
    assert right < 0.07, right
    assert error(mirrored) > 2 * right
    assert error(np.asarray(held[0]["light_position"]), "v002", held[0]["file"]) < 0.07
    assert np.allclose(held[0]["light_position"], light.position_for(
        np.asarray(gt.cameras["v002"]["cam_from_world"])))
    assert np.allclose(gt.light_position("v002", "coax"), held[0]["light_position"])
