"""The material viewer in a real browser: its pixels are the Python model's relit values
(``microfacet`` and ``ssf``).

The material is published without running the pipeline: a planar quad with a UV atlas
(``acquisition.registration.atlas.texel_map`` rasterises its texel map), written as a
``register`` job's artifacts (``write_ply``, ``TexelMap.save``) and a ``fit`` job's
``material.mtqm`` (``split_model_arrays`` + ``write_package``, as ``_publish`` does), both
published through a real ``JobContext`` and ``finish_succeeded``. The reference is
``acquisition.relight.relight_rays`` (the held-out report's renderer) with
``Microfacet.predict`` through the pixel centres of the viewer's camera, then the viewer's
display transform: ``sRGB(clamp(2^EV · L, 0, 1))``. The SSF is fitted (small: 3 components,
knots 12×6×6) to samples of the quad's microfacet material at random direction pairs; what is
under test is that the viewer draws the fitted SSF as ``SSF.predict`` evaluates it, not the
fit's fidelity. An anisotropic SSF (with φh) is drawn on the same quad with tangents turned
about the normal across the atlas, so that the texel frame the viewer reads matters. The
scene, the reference and the comparisons are tests/support/viewer.py's.
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from acquisition.jsonable import jsonable
from acquisition.registration.atlas import texel_map
from acquisition.registration.geometry import Mesh
from acquisition.relight import Surface
from acquisition.rig import RigKind
from acquisition.texels import TexelMap
from fitting.microfacet import Microfacet
from fitting.samples import Samples
from fitting.ssf import SSF
from service.jobs.context import JobContext, WorkerConfig
from storage import jobs as jobrepo
from storage.materials import PACKAGE
from storage.models import Capture, Job, JobParent, utcnow
from storage.package import read_package, split_model_arrays, write_package
from tests.integration.conftest import ADMIN, Deployment
from tests.support.registration import register_outputs
from tests.support.viewer import (
    EYE,
    HALF,
    LIGHTS,
    SUB,
    TARGET,
    check_local_values,
    check_pixels,
    expected,
    open_viewer,
    render,
    set_camera,
    srgb,
)

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ATLAS = (6, 8)  # H, W: not square, so a swapped axis shows


def _quad() -> Mesh:
    v = np.array([[-HALF, -HALF, 0], [HALF, -HALF, 0], [HALF, HALF, 0], [-HALF, HALF, 0]], float)
    tri = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    uv = (v[tri][..., :2] + HALF) / (2 * HALF)
    return Mesh(v, tri, np.tile([0.0, 0.0, 1.0], (4, 1)), uv)


def _model(texels: TexelMap) -> Microfacet:
    """Parameters that vary over the atlas (so the texel lookup matters), in range."""
    u, v = texels.uv[:, 0].astype(float), texels.uv[:, 1].astype(float)
    t = len(texels)
    arrays: dict[str, Any] = {
        "diffuse": np.stack([0.2 + 0.6 * u, 0.3 + 0.4 * v, 0.5 - 0.3 * u * v], 1),
        "specular": np.stack([0.04 + 0.3 * v, np.full(t, 0.05), 0.04 + 0.2 * u], 1),
        "edge": np.stack([np.full(t, 1.0), 0.8 + 0.2 * u, np.full(t, 0.9)], 1),
        "roughness": 0.3 + 0.5 * u * (1 - v),
        "meta": {"format": "matacq.microfacet", "version": 1, "params": Microfacet().get_params()},
    }
    return Microfacet.from_arrays(arrays)


def _publish(services: Any, kind: str, params: dict[str, Any], parents: list[str],
             put: Any, capture_id: str | None = None) -> str:
    """A job that ran elsewhere, published as a worker publishes one (outputs, then
    ``finish_succeeded``). Inserted as running, so the service's runner never claims it."""
    now = utcnow()
    with services.db.session() as s:
        job = Job(kind=kind, params=params, state="running", attempts=1, worker="test",
                  started_at=now, heartbeat_at=now, capture_id=capture_id)
        s.add(job)
        s.flush()
        for p in parents:
            s.add(JobParent(job_id=job.id, parent_id=p))
        s.flush()
        cfg = services.runner.cfg
        cfg = cfg if isinstance(cfg, WorkerConfig) else WorkerConfig.from_dict(cfg)
        ctx = JobContext(job, 1, cfg, services.db, "test")
    result = put(ctx)
    assert jobrepo.finish_succeeded(services.db, ctx.job_id, 1, result, ctx.artifacts)
    return ctx.job_id


def publish_material(services: Any, mesh: Mesh, texels: TexelMap, model: Microfacet | SSF,
                     with_registration: bool = True, name: str | None = None,
                     capture_id: str | None = None) -> str:
    kind = model.to_arrays()["meta"]["model"]  # what the package holds
    name = name or kind  # the fit job's model parameter
    parents = []
    if with_registration:
        register = register_outputs(mesh, texels)

        parents.append(_publish(services, "register", {}, [], register, capture_id))

    def fit(ctx: JobContext) -> dict[str, Any]:
        arrays, meta = split_model_arrays(model.to_arrays())
        buf = io.BytesIO()
        write_package(buf, model=kind, arrays=arrays, meta=jsonable(meta))
        ctx.put_artifact(PACKAGE, buf.getvalue(), media_type="application/vnd.matacq.material",
                         meta={"model": kind})
        return {"model": kind}

    return _publish(services, "fit", {"model": name, "params": {}}, parents, fit, capture_id)


@pytest.fixture(scope="module")
def quad_material(embedded: Deployment) -> dict[str, Any]:
    mesh = _quad()
    texels = texel_map(mesh, ATLAS)
    assert len(texels) == ATLAS[0] * ATLAS[1]
    model = _model(texels)
    mid = publish_material(embedded.services, mesh, texels, model)
    return {"id": mid, "mesh": mesh, "texels": texels, "model": model,
            "surface": Surface(mesh.vertices, mesh.triangles, mesh.triangle_uvs, texels)}


def test_viewer_pixels_are_the_python_model(embedded: Deployment, page: Any,
                                            quad_material: dict[str, Any], tmp_path: Path) -> None:
    mid = quad_material["id"]
    open_viewer(page, embedded.base_url + f"/viewer/{mid}#token={ADMIN}")
    assert ADMIN not in page.url  # the token leaves the address bar
    set_camera(page)
    eye = np.asarray(page.evaluate("window.viewer.eye()"))
    np.testing.assert_allclose(eye, EYE, atol=1e-12)  # the orbit puts the camera there

    # the JS CPU evaluation (the module the shader's GLSL sits in) is predict_brdf
    rng = np.random.default_rng(3)
    wi = rng.normal(size=(64, 3))
    wo = rng.normal(size=(64, 3))
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]), np.abs(wo[:, 2])
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    tex = rng.integers(0, len(quad_material["texels"]), 64)
    m = quad_material["model"]
    params = [{"diffuse": m.diffuse_[t].tolist(), "specular": m.specular_[t].tolist(),
               "edge": m.edge_[t].tolist(), "roughness": float(m.roughness_[t])} for t in tex]
    js = page.evaluate("([ps, wi, wo]) => ps.map((p, k) => window.viewer.brdf.microfacetBrdf("
                       "p, [0, 0, 1], wi[k], wo[k]))", [params, wi.tolist(), wo.tolist()])
    np.testing.assert_allclose(js, m.predict_brdf(tex, wi, wo), rtol=1e-9, atol=1e-12)

    shown = []
    for light in LIGHTS:
        want, inner = expected(quad_material["surface"], m, light)
        assert inner.sum() > 0.4 * inner.size  # most of the target is the quad's interior
        assert (want[inner] < 0.98).mean() > 0.95  # and not clipped: values are compared
        flt, u8 = render(page, light)
        # float32 shading differs from the float64 reference by ~1e-6; what remains is the
        # rasteriser's sub-pixel vertex snapping (a 1/256-pixel shift of this camera alone
        # moves these displayed values by 3e-4; measured here: ≤ 1.2e-3)
        err = np.abs(flt - want)[inner]
        assert err.max() < 3e-3, f"float target off by {err.max():.2g} (light {light})"
        err8 = np.abs(u8 - np.round(255 * want))[inner]
        assert err8.max() <= 1, f"8-bit canvas off by {err8.max()} levels (light {light})"
        print(f"light {light}: float max |err| {err.max():.2g}, 8-bit max {err8.max():g} levels "
              f"over {inner.sum()} pixels")
        shown.append(flt)
    # moving the light moved the pixels (as predicted, checked above)
    assert np.abs(shown[0] - shown[1])[inner].max() > 0.1
    # shift-drag moves the light around the target at its distance; plain drag orbits
    box = page.locator("#view").bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    before = np.asarray(page.evaluate("window.viewer.state.light.position"))
    page.keyboard.down("Shift")
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 40, y + 10, steps=4)
    page.mouse.up()
    page.keyboard.up("Shift")
    after = np.asarray(page.evaluate("window.viewer.state.light.position"))
    assert np.linalg.norm(after - before) > 0.01
    np.testing.assert_allclose(np.linalg.norm(after - TARGET), np.linalg.norm(before - TARGET))
    np.testing.assert_allclose(page.evaluate("window.viewer.eye()"), EYE, atol=1e-12)
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x - 30, y, steps=3)
    page.mouse.up()
    assert np.linalg.norm(np.asarray(page.evaluate("window.viewer.eye()")) - EYE) > 0.01


def test_viewer_endpoints_and_links(embedded: Deployment, page: Any,
                                    quad_material: dict[str, Any]) -> None:
    mid = quad_material["id"]
    texels: TexelMap = quad_material["texels"]
    with embedded.client() as c:
        mat = c.get(f"/v1/materials/{mid}").json()
        assert mat["viewer_url"] == f"/viewer/{mid}"
        assert mat["mesh_url"] == f"/v1/materials/{mid}/mesh.ply"
        page_html = c.get(mat["viewer_url"])
        assert page_html.status_code == 200 and "viewer.js" in page_html.text
        header, arrays = read_package(c.get(mat["texels_url"]).content)
        assert header["model"] == "texel-map" and header["meta"]["resolution"] == list(ATLAS)
        np.testing.assert_array_equal(arrays["ij"], texels.ij)
        np.testing.assert_allclose(arrays["normal"], texels.normal)
        assert c.get(mat["mesh_url"]).content.startswith(b"ply\n")
        assert c.get("/v1/materials").json()["items"][0]["viewer_url"] == f"/viewer/{mid}"
        share = c.post(f"/v1/materials/{mid}/shares").json()
        secret = share["url"].rsplit("/", 1)[-1]
        # a fit with no registration among its ancestors: no geometry to draw on
        lone = publish_material(embedded.services, quad_material["mesh"], texels,
                                quad_material["model"], with_registration=False)
        r = c.get(f"/v1/materials/{lone}/texels")
        assert r.status_code == 409 and "no registration" in r.json()["detail"]
        assert c.get("/v1/materials/nope/texels").status_code == 404
        np.testing.assert_allclose(arrays["tangent"], texels.tangent)
        # a dense model: a viewer link (drawn from its directional part), no glTF
        other = publish_material(embedded.services, quad_material["mesh"], texels,
                                 quad_material["model"], name="kcta")
        assert c.get(f"/v1/materials/{other}").json()["viewer_url"] == f"/viewer/{other}"
        r = c.get(f"/v1/materials/{other}/export/glb")
        assert r.status_code == 422 and "cannot be relit" in r.json()["detail"]
        # a model the registry does not know (a retired one's record): no viewer link
        retired = publish_material(embedded.services, quad_material["mesh"], texels,
                                   quad_material["model"], name="retired-model")
        assert c.get(f"/v1/materials/{retired}").json()["viewer_url"] is None
    with embedded.client(token=None) as anon:
        pub = anon.get(f"/v1/shared/{secret}").json()
        assert pub["viewer_url"] == f"/viewer/shared/{secret}"
        assert pub["texels_url"] == f"/v1/shared/{secret}/texels"
        assert anon.get(pub["mesh_url"]).status_code == 200
        assert anon.get(f"/v1/materials/{mid}/texels").status_code == 401
    # the shared page loads with no token at all
    page.goto(embedded.base_url + "/dashboard/", wait_until="domcontentloaded")
    page.evaluate("localStorage.clear()")
    open_viewer(page, embedded.base_url + f"/viewer/shared/{secret}")
    assert page.evaluate("window.viewer.atlas.T") == len(texels)
    # the dashboard's materials table links each row to its viewer
    page.goto(embedded.base_url + f"/dashboard/#token={ADMIN}", wait_until="domcontentloaded")
    page.wait_for_function("window.dashboard && window.dashboard.ready", timeout=30_000)
    link = page.wait_for_selector(f"#materials tr[data-id='{mid}'] a.viewer", timeout=30_000)
    assert link.get_attribute("href") == f"/viewer/{mid}"


def _fit_ssf(texels: TexelMap, truth: Microfacet, anisotropic: bool = False) -> SSF:
    """A small SSF fitted to 150 random direction pairs per texel of ``truth``."""
    rng = np.random.default_rng(7)
    t, n = len(texels), 150

    def hemisphere(k: int) -> np.ndarray:
        w = rng.normal(size=(k, 3))
        w[:, 2] = np.abs(w[:, 2]) + 0.05
        return w / np.linalg.norm(w, axis=1, keepdims=True)

    tex = np.repeat(np.arange(t), n)
    wi, wo = hemisphere(t * n), hemisphere(t * n)
    samples = Samples.from_arrays(tex, wi, wo, truth.predict(tex, wi, wo))
    knots = (12, 6, 6, 8) if anisotropic else (12, 6, 6)
    return SSF(components=3, knots=knots, anisotropic=anisotropic, max_iter=10).fit(
        samples, n_texels=t, backend="numpy")


def _ssf_material(embedded: Deployment, quad_material: dict[str, Any],
                  anisotropic: bool) -> dict[str, Any]:
    texels: TexelMap = quad_material["texels"]
    surface = quad_material["surface"]
    if anisotropic:  # tangents turned about the normal, by an angle that varies over the atlas
        a = 0.3 + 2.0 * texels.uv[:, 0].astype(float)
        tangent = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1).astype(np.float32)
        texels = dataclasses.replace(texels, tangent=tangent,
                                     bitangent=np.cross(texels.normal, tangent))
        mesh = quad_material["mesh"]
        surface = Surface(mesh.vertices, mesh.triangles, mesh.triangle_uvs, texels)
    model = _fit_ssf(texels, quad_material["model"], anisotropic)
    mid = publish_material(embedded.services, quad_material["mesh"], texels, model)
    return {**quad_material, "id": mid, "model": model, "truth": quad_material["model"],
            "texels": texels, "surface": surface}


@pytest.fixture(scope="module")
def ssf_material(embedded: Deployment, quad_material: dict[str, Any]) -> dict[str, Any]:
    return _ssf_material(embedded, quad_material, False)


@pytest.fixture(scope="module")
def anisotropic_ssf_material(embedded: Deployment, quad_material: dict[str, Any]
                             ) -> dict[str, Any]:
    """With φh: the texel's tangent (from the texel endpoint) enters the angles."""
    return _ssf_material(embedded, quad_material, True)


@pytest.mark.parametrize("which", ["ssf_material", "anisotropic_ssf_material"])
def test_ssf_viewer_pixels_are_the_python_model(embedded: Deployment, page: Any, which: str,
                                                request: pytest.FixtureRequest) -> None:
    ssf_material: dict[str, Any] = request.getfixturevalue(which)
    m: SSF = ssf_material["model"]
    open_viewer(page, embedded.base_url + f"/viewer/{ssf_material['id']}#token={ADMIN}")
    assert page.evaluate("window.viewer.atlas.model") == "ssf"
    set_camera(page)

    # models/ssf.js on the CPU is SSF.predict (local frame; θh = 0 and grazing included)
    rel = check_local_values(page, m, len(ssf_material["texels"]))
    # The fitted θh factor has a kink at every knot and, through the sqrt warp, a cusp at
    # the mirror direction (value ~ √θh): there the displayed value changes by up to 0.3
    # per pixel, and the rasteriser's sub-pixel vertex snapping alone moves it by ~5e-3
    # (measured: the GPU pixel is the reference shifted by ~1/64 px): check_pixels holds
    # each pixel to 5e-4 beyond how far the reference moves within ±1/32 px and the smooth
    # pixels to 1e-3 flat. Measured (isotropic; anisotropic alike): max 5.0e-3 (3.3e-3) at
    # the cusp, median 7e-5, smooth pixels max 3.4e-4 (3.0e-4); nowhere beyond the spread.
    # Ignoring the tangent frame in the shader gives 2e-2 on the smooth pixels of the
    # anisotropic one.
    shown, inner = check_pixels(page, ssf_material["surface"], m, f"{which} (JS CPU max rel "
                                f"{rel:.2g})")
    assert np.abs(shown[0] - shown[1])[inner].max() > 0.1  # the light moved the pixels


def test_model_switch_between_the_fits_of_a_capture(embedded: Deployment, page: Any,
                                                     ssf_material: dict[str, Any]) -> None:
    """A capture with a microfacet and an SSF fit: the viewer lists both and swaps in place."""
    services = embedded.services
    with services.db.session() as s:
        cap = Capture(rig_kind=RigKind.PLANAR.value, state="committed", name="two fits")
        s.add(cap)
        s.flush()
        cid = cap.id
    args = (services, ssf_material["mesh"], ssf_material["texels"])
    micro = publish_material(*args, ssf_material["truth"], capture_id=cid)
    ssf = publish_material(*args, ssf_material["model"], capture_id=cid)
    with embedded.client() as c:  # what the switch lists
        assert {m["id"] for m in c.get(f"/v1/materials?capture_id={cid}").json()["items"]} \
            == {micro, ssf}
    open_viewer(page, embedded.base_url + f"/viewer/{micro}#token={ADMIN}")
    sel = page.wait_for_selector("#model-switch", state="visible", timeout=30_000)
    options = sel.eval_on_selector_all("option", "os => os.map(o => [o.value, o.textContent])")
    assert {v for v, _ in options} == {micro, ssf}
    assert dict(options)[ssf].startswith("ssf")
    set_camera(page)
    page.select_option("#model-switch", ssf)
    page.wait_for_function(f"window.viewer.ready && window.viewer.material.id === '{ssf}'",
                           timeout=60_000)
    assert page.evaluate("window.viewer.error") is None
    assert page.evaluate("window.viewer.atlas.model") == "ssf"
    assert page.evaluate("location.pathname") == f"/viewer/{ssf}"
    np.testing.assert_allclose(page.evaluate("window.viewer.eye()"), EYE, atol=1e-12)  # kept
    # the switched-in material draws as the SSF (away from the highlight's cusp)
    light = LIGHTS[1]
    want, inner = expected(ssf_material["surface"], ssf_material["model"], light)
    flt, _ = render(page, light)
    spread = np.abs(expected(ssf_material["surface"], ssf_material["model"], light,
                             (SUB, SUB))[0] - want).max(axis=2)
    smooth = inner & (spread < 5e-4)
    assert smooth.sum() > 0.5 * inner.sum()
    assert np.abs(flt - want)[smooth].max() < 1e-3
    page.select_option("#model-switch", micro)
    page.wait_for_function(f"window.viewer.ready && window.viewer.material.id === '{micro}'",
                           timeout=60_000)
    assert page.evaluate("window.viewer.atlas.model") == "microfacet"


def _glb(data: bytes) -> tuple[dict[str, Any], bytes]:
    """JSON and BIN chunks of a GLB, checking its container structure (glTF 2.0 §4.4)."""
    import json
    import struct

    magic, version, length = struct.unpack_from("<III", data, 0)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    n_js, t_js = struct.unpack_from("<II", data, 12)
    assert t_js == 0x4E4F534A and n_js % 4 == 0
    doc = json.loads(data[20:20 + n_js])
    n_bin, t_bin = struct.unpack_from("<II", data, 20 + n_js)
    assert t_bin == 0x004E4942 and 28 + n_js + n_bin == len(data)
    return doc, data[28 + n_js:]


def test_glb_export_of_a_microfacet_material(embedded: Deployment,
                                             quad_material: dict[str, Any]) -> None:
    import cv2

    from fitting.ggx_approx import fit_ggx, fixed_pairs
    from service.export_glb import metallic_roughness
    from tests.integration.test_exports import wait_export

    mid = quad_material["id"]
    texels: TexelMap = quad_material["texels"]
    # what the export job bakes: the glTF lobe (F90 = 1) fitted to the material, here at
    # the fixed directions (this fit has no sample store among its ancestors)
    m, _err = fit_ggx(quad_material["model"].predict, len(texels), *fixed_pairs(len(texels)))
    with embedded.client() as c:
        r = wait_export(c, f"/v1/materials/{mid}/export/glb")
    assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
    doc, binary = _glb(r.content)
    assert doc["asset"]["version"] == "2.0" and len(binary) == doc["buffers"][0]["byteLength"]
    for v in doc["bufferViews"]:
        assert v["byteOffset"] + v["byteLength"] <= len(binary)
    acc = doc["accessors"]
    n = 3 * len(quad_material["mesh"].triangles)
    assert [a["count"] for a in acc] == [n, n, n]
    assert [a["type"] for a in acc] == ["VEC3", "VEC3", "VEC2"]
    prim = doc["meshes"][0]["primitives"][0]
    assert set(prim["attributes"]) == {"POSITION", "NORMAL", "TEXCOORD_0"}
    pbr = doc["materials"][prim["material"]]["pbrMetallicRoughness"]
    images = []
    for key in ("baseColorTexture", "metallicRoughnessTexture"):
        img = doc["images"][doc["textures"][pbr[key]["index"]]["source"]]
        view = doc["bufferViews"][img["bufferView"]]
        png = binary[view["byteOffset"]:view["byteOffset"] + view["byteLength"]]
        im = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        assert im.shape[:2] == ATLAS
        images.append(im[texels.ij[:, 0], texels.ij[:, 1]].astype(float) / 255)
    base, metal, rough = metallic_roughness(m.diffuse_, m.specular_, m.roughness_)
    np.testing.assert_allclose(images[1][:, 1], rough, atol=0.5 / 255 + 1e-9)
    np.testing.assert_allclose(images[1][:, 2], metal, atol=0.5 / 255 + 1e-9)
    np.testing.assert_allclose(images[0], srgb(base), atol=0.5 / 255 + 1e-9)
    # the mapping keeps the diffuse and F0 luminances (glTF: c_diff = C(1 − m),
    # F0 = 0.04(1 − m) + C m), and a dielectric F0 ≤ 0.04 is metallic 0 with C = a
    # where baseColor is not clipped at 1
    luma = np.array([0.2126, 0.7152, 0.0722])
    ok = (base < 1).all(axis=1)
    assert ok.mean() > 0.9
    b, mt = base[ok], metal[ok, None]
    np.testing.assert_allclose((b * (1 - mt)) @ luma, m.diffuse_[ok] @ luma, rtol=1e-9)
    np.testing.assert_allclose((0.04 * (1 - mt) + b * mt) @ luma, m.specular_[ok] @ luma,
                               rtol=1e-9)
    b2, m2, _ = metallic_roughness(np.array([[0.5, 0.4, 0.3]]), np.full((1, 3), 0.03),
                                   np.array([0.5]))
    assert m2[0] == 0 and np.allclose(b2, [[0.49, 0.39, 0.29]])


def test_viewer_draws_a_materials_refined_normals(embedded: Deployment, page: Any,
                                                 tmp_path: Path) -> None:
    """(Last in the module: it publishes a material, and the tests above take the quad's
    as the newest.) A version-2 microfacet package (``refine_normals``: a normal per texel in its own
    frame, here tilted up to ~25° across the atlas) is drawn with those normals: the pixels
    are the Python model's (whose ``predict`` turns the texel map's directions into the
    refined frames), to the same tolerances as the plain material's."""
    mesh = _quad()
    texels = texel_map(mesh, ATLAS)
    arrays = _model(texels).to_arrays()
    u, v = texels.uv[:, 0].astype(float), texels.uv[:, 1].astype(float)
    n = np.stack([0.45 * (u - 0.5), 0.35 * (v - 0.5), np.ones(len(texels))], 1)
    arrays["normal"] = n / np.linalg.norm(n, axis=1, keepdims=True)
    arrays["meta"]["version"] = 2
    model = Microfacet.from_arrays(arrays)
    flat = _model(texels)
    mid = publish_material(embedded.services, mesh, texels, model)
    surface = Surface(mesh.vertices, mesh.triangles, mesh.triangle_uvs, texels)
    open_viewer(page, embedded.base_url + f"/viewer/{mid}#token={ADMIN}")
    set_camera(page)
    for light in LIGHTS:
        want, inner = expected(surface, model, light)
        plain, _ = expected(surface, flat, light)
        assert np.abs(want - plain)[inner].max() > 0.05  # the normals matter to these pixels
        flt, u8 = render(page, light)
        err = np.abs(flt - want)[inner]
        assert err.max() < 3e-3, f"float target off by {err.max():.2g} (light {light})"
    page.evaluate("window.viewer.resize(512, 384); window.viewer.renderOnce()")
    shot = tmp_path / "viewer.png"
    page.locator("#view").screenshot(path=str(shot))
    assert shot.stat().st_size > 1000
    assert page.is_visible("#light-dot")  # the light's marker, over the canvas
    page.screenshot(path=str(tmp_path / "viewer-page.png"))

