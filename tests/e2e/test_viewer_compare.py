"""The viewer's photo comparison in a real browser: on a synthetic planar capture fitted
through the service (register → extract with held-out shots → microfacet fit), the viewer
snaps to a held-out shot's registered camera and light, and its error map and RMS over the
object pixels are the Python computation of the same quantity (``acquisition.relight``:
``relight`` through the pixel centres, ``error_map``, ``image_error``) from the same
material (the package), camera and light (the shot listing) and photo (the photo endpoint,
itself checked against the capture's EXR / exposure)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from acquisition import relight as R
from acquisition.imageio import read_image
from acquisition.registration.outputs import read_ply
from acquisition.synthetic import render_capture
from acquisition.texels import TexelMap
from fitting.registry import load_model
from service.routes.viewer import photo_bytes as read_photo_bytes
from service.routes.viewer import read_photo
from storage import jobs as jobrepo
from storage.package import read_package
from tests.integration.conftest import ADMIN, Deployment
from tests.integration.test_pipeline import finish, ingest

pytestmark = [pytest.mark.browser, pytest.mark.slow]

WIDTH = 96  # photo side (pixels): the registration needs this many (64 finds no points)


@pytest.fixture(scope="module")
def fitted(embedded: Deployment, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("compare")
    manifest = render_capture("planar", root, size="tiny", seed=4, n_views=4, n_lights=6,
                              image_size=WIDTH, texture_size=256)
    _cap, jobs = ingest(embedded, manifest, {
        "register": {"atlas_resolution": 48}, "extract": {"holdout_fraction": 0.2},
        "fits": [{"model": "microfacet", "params": {}}]})
    done = finish(embedded, jobs)
    assert done[-1]["kind"] == "fit"
    return {"id": done[-1]["id"], "manifest": json.loads(manifest.read_text()), "root": root}


def _python_comparison(embedded: Deployment, mid: str, shot: dict[str, Any],
                       photo: np.ndarray) -> dict[str, Any]:
    services = embedded.services
    with embedded.client() as c:
        header, arrays = read_package(c.get(f"/v1/materials/{mid}/package").content)
    model = load_model(header["model"], {**arrays, **header["meta"]}, {})
    with services.db.session() as s:
        arts = jobrepo.nearest_ancestor_artifacts(s, mid, ("mesh.ply", "texels.zarr"))
    assert arts is not None
    mesh = read_ply(services.blobs.path(arts["mesh.ply"]["sha256"]))
    texels = TexelMap.load(services.settings.data_dir / arts["texels.zarr"]["meta"]["path"])
    surface = R.Surface(mesh.vertices, mesh.triangles, mesh.triangle_uvs, texels)
    cam = shot["camera"]
    pred, hit = R.relight(surface, {"K": cam["K"], "cam_from_world": cam["cam_from_world"],
                                    "width": cam["width"], "height": cam["height"],
                                    "distortion": cam["distortion"]},
                          np.asarray(shot["light_position"]), np.asarray(shot["intensity"]),
                          model.predict, supersample=1)
    mask = hit & ((np.abs(photo).sum(axis=2) > 0) | (np.abs(pred).sum(axis=2) > 0))
    err = R.error_map(pred, photo, mask)
    return {"pred": pred, "mask": mask, "error": err,
            "rms": math.sqrt(float(np.mean(err[mask] ** 2))),
            "rel_rms": R.image_error(pred, photo, mask)["rel_rms"]}


def test_photo_comparison_rms_is_the_python_computation(embedded: Deployment, page: Any,
                                                         fitted: dict[str, Any],
                                                         tmp_path: Path) -> None:
    mid = fitted["id"]
    with embedded.client() as c:
        listing = c.get(f"/v1/materials/{mid}/shots")
        assert listing.status_code == 200, listing.text
        shots = listing.json()
        report = c.get(f"/v1/jobs/{mid}/artifacts/report.json").json()
        held = sorted(report["heldout"]["images"])
        assert shots["heldout"] == held and held
        flags = [s["heldout"] for s in shots["items"]]
        assert flags == sorted(flags, reverse=True)  # held-out shots first
        assert {s["id"] for s in shots["items"] if s["heldout"]} == set(held)
        shot = shots["items"][0]
        cam = shot["camera"]
        assert (cam["width"], cam["height"], cam["reduction"]) == (WIDTH, WIDTH, 1)
        r = c.get(shot["photo_url"])
        assert r.status_code == 200 and r.headers["content-type"] == \
            "application/vnd.matacq.image"
        etag = r.headers["etag"]
        assert c.get(shot["photo_url"], headers={"If-None-Match": etag}).status_code == 304
        photo = read_photo(r.content).astype(np.float64)
        assert c.get(f"/v1/materials/{mid}/shots/99999/photo").status_code == 404
        secret = c.post(f"/v1/materials/{mid}/shares").json()["url"].rsplit("/", 1)[-1]
    with embedded.client(token=None) as anon:  # a share link compares without a token
        pub = anon.get(f"/v1/shared/{secret}/shots").json()
        assert [s["id"] for s in pub["items"]] == [s["id"] for s in shots["items"]]
        assert pub["items"][0]["camera"] == cam
        r = anon.get(pub["items"][0]["photo_url"])
        assert r.status_code == 200 and r.content == read_photo_bytes(photo)
        assert "public" in r.headers["cache-control"]
        assert anon.get(f"/v1/materials/{mid}/shots").status_code == 401
    # the photo is the capture's EXR over its exposure time (linear radiance per second)
    im = next(i for i in fitted["manifest"]["images"]
              if i["view"] == shot["view"] and i["light"] == shot["light"]
              and i["file"].endswith(".exr"))
    exr = read_image(fitted["root"] / im["file"]).astype(np.float64)[..., :3]
    np.testing.assert_allclose(photo, exr / im.get("exposure_s", 1.0), rtol=1e-6, atol=1e-9)

    py = _python_comparison(embedded, mid, shot, photo)
    assert py["mask"].sum() > 0.2 * WIDTH * WIDTH

    page.goto(embedded.base_url + f"/viewer/{mid}#token={ADMIN}", wait_until="domcontentloaded")
    page.wait_for_function("window.viewer && (window.viewer.ready || window.viewer.error)",
                           timeout=60_000)
    assert page.evaluate("window.viewer.error") is None
    assert page.evaluate("window.viewer.compareError ?? null") is None
    options = page.eval_on_selector_all("#shot-picker option", "os => os.map(o => o.value)")
    assert options[1] == str(shot["id"])  # after the "pick a shot" placeholder: held-out first
    page.select_option("#shot-picker", str(shot["id"]))
    page.wait_for_function("window.viewer.compare.result && !window.viewer.compare.busy "
                           "&& document.querySelector('#compare-rms').textContent !== '–'",
                           timeout=60_000)
    assert page.evaluate("window.viewer.error") is None
    res = page.evaluate("window.viewer.compare.result.rms")
    rel = page.evaluate("window.viewer.compare.result.relRms")
    shown = float(page.text_content("#compare-rms"))
    js_err = np.asarray(page.evaluate("window.viewer.compare.errorMap()")).reshape(WIDTH, WIDTH)
    np.testing.assert_allclose(page.evaluate("window.viewer.eye()"), cam["eye"], atol=1e-12)
    js_mask = js_err >= 0
    both = js_mask & py["mask"]
    differ = int((js_mask != py["mask"]).sum())
    de = np.abs(js_err - py["error"])[both]
    print(f"shot {shot['id']} ({shot['view']} × {shot['light']}): RMS viewer {res:.6f} Python "
          f"{py['rms']:.6f} (rel diff {abs(res - py['rms']) / py['rms']:.2g}); relative RMS "
          f"viewer {rel:.6f} Python {py['rel_rms']:.6f}; object pixels {int(js_mask.sum())} "
          f"/ {int(py['mask'].sum())}, {differ} differ; per-pixel |Δe| max {de.max():.2g} "
          f"median {np.median(de):.2g}")
    lin = np.asarray(page.evaluate("Array.from(window.viewer.readLinear())")).reshape(
        WIDTH, WIDTH, 4)
    dl = np.abs(lin[..., :3] - py["pred"])[both].max(axis=1) / (py["pred"][both].max(axis=1)
                                                                 + 1e-12)
    print(f"  linear render rel diff: median {np.median(dl):.2g} p99 {np.percentile(dl, 99):.2g}"
          f" max {dl.max():.2g}")
    # Measured over two runs (shot 4, v000 × l004; the fit differs a little run to run): RMS
    # viewer / Python 0.5057 / 0.5068 and 0.5042 / 0.5044 (0.22 %, 0.03 %), relative RMS
    # 1.946 / 1.971 and 1.974 / 1.975 (1.3 %, 0.07 %); 49 and 2 of ~4900 object pixels differ,
    # on the two rows where the quad's edge lies on pixel centres (the rasteriser covers them,
    # the photo sees the object there, the float32 ray cast misses); linear render vs Python
    # median 0.27 %, p99 1.5-2.1 %; per-pixel |Δe| median 1.8e-3, max 0.05-0.07. What is
    # left is the rasteriser's sub-pixel vertex snapping on a texture with about one texel
    # per pixel. Tolerances: RMS 1 %, relative RMS 3 % (it is dominated by the highlight's
    # steep pixels), |Δe| median 5e-3 / p99 5e-2.
    assert differ <= 0.02 * py["mask"].sum()
    assert np.median(dl) < 1e-2
    assert np.median(de) < 5e-3 and np.percentile(de, 99) < 5e-2
    assert abs(res - py["rms"]) <= 0.01 * py["rms"], (res, py["rms"])
    assert abs(rel - py["rel_rms"]) <= 0.03 * py["rel_rms"], (rel, py["rel_rms"])
    assert abs(shown - res) < 1e-4  # what the page prints is the value
    # the page: side by side, then the split wipe; screenshots for CI
    assert page.is_visible("#compare-photo") and page.is_visible("#compare-error")
    page.locator("#stage").screenshot(path=str(tmp_path / "compare-side.png"))
    page.select_option("#compare-mode", "split")
    assert page.is_visible("#compare-split") and page.is_visible("#compare-photo")
    assert not page.is_visible("#compare-error")
    page.locator("#stage").screenshot(path=str(tmp_path / "compare-split.png"))
    page.click("#compare-leave")
    assert page.evaluate("window.viewer.state.shot") is None
