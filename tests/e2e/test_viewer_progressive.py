"""Progressive loading and the texel inspector of the viewer, in a real browser.

The package is served by a throttled server (a thread here, in chunks of 2 KiB) that holds
back its last chunk until the test has seen the viewer draw a frame: a first frame drawn
before the last byte is then a fact of the order of events, not of timing. The material is
an SSF on a planar quad with a 24 × 32 atlas (768 texels, so its coefficients span many
chunks): the angular tables of a small fitted SSF with per-texel coefficients that vary over
the atlas. Its fit descends from an ``extract`` job whose sample store holds, per texel,
samples of a microfacet material at random local direction pairs: the inspector's endpoint
must answer the store's values, and the inspector must plot them against ``SSF.predict``.
"""

from __future__ import annotations

import io
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from acquisition.jsonable import jsonable
from acquisition.registration.atlas import texel_map
from acquisition.samples_store import SampleStore, SampleStoreWriter
from acquisition.texels import TexelMap
from fitting.ssf import SSF
from service.jobs.context import JobContext
from storage.materials import PACKAGE
from storage.package import read_package, split_model_arrays, write_package
from tests.e2e.test_viewer import _fit_ssf, _model, _publish, _quad
from tests.integration.conftest import ADMIN, Deployment
from tests.support.registration import register_outputs

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ATLAS = (24, 32)
SAMPLES_PER_TEXEL = 40
CHUNK = 2048
HOLD = 4096  # the bytes held back (the last ~340 texels' coefficients of the last component)


def _big_ssf(texels: TexelMap) -> SSF:
    """A small fitted SSF's angular tables with coefficients for every texel of ``texels``
    that vary smoothly over the atlas (the fit itself is test_viewer's business)."""
    small_texels = texel_map(_quad(), (6, 8))
    fitted = _fit_ssf(small_texels, _model(small_texels))
    small = fitted.to_arrays()
    u, v = texels.uv[:, 0].astype(float), texels.uv[:, 1].astype(float)
    base = fitted.coefficients_.mean(axis=0)  # (C, 3)
    scale = np.stack([0.4 + u, 0.5 + 0.8 * v, 1.2 - 0.6 * u * v], 1)  # (T, 3)
    arrays = {k: a for k, a in small.items() if not k.startswith("coefficients")}
    arrays |= {f"coefficients/{c}": base[c][None] * scale for c in range(len(base))}
    arrays["meta"] = {**small["meta"], "n_texels": len(texels)}
    return SSF.from_arrays(arrays)


def _samples(texels: TexelMap, tmp: Path) -> Path:
    """A sample store: SAMPLES_PER_TEXEL samples of the microfacet truth per texel, local
    frame; every 5th image held out, a few samples weighted 0."""
    rng = np.random.default_rng(11)
    t = len(texels)
    tex = np.repeat(np.arange(t), SAMPLES_PER_TEXEL)

    def hemisphere(k: int) -> np.ndarray:
        w = rng.normal(size=(k, 3))
        w[:, 2] = np.abs(w[:, 2]) + 0.05
        return w / np.linalg.norm(w, axis=1, keepdims=True)

    wi, wo = hemisphere(len(tex)), hemisphere(len(tex))
    value = _model(texels).predict(tex, wi, wo)
    image = np.tile(np.arange(SAMPLES_PER_TEXEL), t)
    weight = np.where(rng.random(len(tex)) < 0.05, 0.0, 1.0)
    w = SampleStoreWriter(tmp / "samples.zarr", t, holdout_images=range(0, SAMPLES_PER_TEXEL, 5))
    w.append(tex, image, wi, wo, value, weight)
    w.finish()
    return tmp / "samples.zarr"


@pytest.fixture(scope="module")
def progressive_material(embedded: Deployment, tmp_path_factory: pytest.TempPathFactory
                         ) -> dict[str, Any]:
    mesh = _quad()
    texels = texel_map(mesh, ATLAS)
    model = _big_ssf(texels)
    store = _samples(texels, tmp_path_factory.mktemp("samples"))
    services = embedded.services

    register = register_outputs(mesh, texels)

    def extract(ctx: JobContext) -> dict[str, Any]:
        import shutil

        out = ctx.attempt_dir("extract") / "samples.zarr"
        shutil.copytree(store, out)
        ctx.put_tree("samples.zarr", out, meta={"texels": len(texels)})
        return {"samples": SAMPLES_PER_TEXEL * len(texels)}

    def fit(ctx: JobContext) -> dict[str, Any]:
        arrays, meta = split_model_arrays(model.to_arrays())
        buf = io.BytesIO()
        write_package(buf, model="ssf", arrays=arrays, meta=jsonable(meta))
        ctx.put_artifact(PACKAGE, buf.getvalue(), media_type="application/vnd.matacq.material",
                         meta={"model": "ssf"})
        return {"model": "ssf"}

    reg = _publish(services, "register", {}, [], register)
    ext = _publish(services, "extract", {}, [reg], extract)
    mid = _publish(services, "fit", {"model": "ssf", "params": {}}, [ext], fit)
    return {"id": mid, "texels": texels, "model": model, "store": store}


class _Throttled:
    """Serves one body in CHUNK-byte pieces, 20 ms apart, holding its last HOLD bytes back
    until ``release`` is set; CORS-open (the viewer's page is another origin)."""

    def __init__(self, body: bytes) -> None:
        self.body, self.release, self.sent_all = body, threading.Event(), threading.Event()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def _cors(self) -> None:
                self.send_header("Access-Control-Allow-Origin", "*")
                self.send_header("Access-Control-Allow-Headers", "Authorization")

            def do_OPTIONS(self) -> None:
                self.send_response(204)
                self._cors()
                self.end_headers()

            def do_GET(self) -> None:
                import time

                self.send_response(200)
                self._cors()
                self.send_header("Content-Type", "application/vnd.matacq.material")
                self.send_header("Content-Length", str(len(outer.body)))
                self.end_headers()
                head = outer.body[:-HOLD]
                for i in range(0, len(head), CHUNK):
                    self.wfile.write(head[i:i + CHUNK])
                    self.wfile.flush()
                    time.sleep(0.02)
                outer.release.wait(120)
                self.wfile.write(outer.body[-HOLD:])
                self.wfile.flush()
                outer.sent_all.set()

            def log_message(self, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/package"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self) -> _Throttled:
        self.thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release.set()
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def throttled(embedded: Deployment, progressive_material: dict[str, Any]) -> Iterator[_Throttled]:
    with embedded.client() as c:
        body = c.get(f"/v1/materials/{progressive_material['id']}/package").content
    with _Throttled(body) as t:
        yield t


SIZE = (48, 36)
EYE = [0.03, -0.07, 0.09]


def _final_frame(page: Any) -> np.ndarray:
    """Linear radiance and coverage (alpha) of a fixed camera and light."""
    w, h = SIZE
    page.evaluate("([w, h, e]) => { window.viewer.resize(w, h);"
                  " window.viewer.set({camera: {eye: e, target: [0, 0, 0], fovy: 50},"
                  " light: {position: [0.02, 0.04, 0.08], intensity: [0.01, 0.01, 0.01]},"
                  " exposure: 0}); window.viewer.renderOnce(); }", [w, h, EYE])
    return np.asarray(page.evaluate("Array.from(window.viewer.readLinear())"), float
                      ).reshape(h, w, 4)


READ_CANVAS = """() => { const c = document.querySelector('#view');
  const gl = c.getContext('webgl2'); const px = new Uint8Array(c.width * c.height * 4);
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  gl.readPixels(0, 0, c.width, c.height, gl.RGBA, gl.UNSIGNED_BYTE, px);
  let s = ''; for (let i = 0; i < px.length; i += 8192) s += String.fromCharCode(...px.subarray(i, i + 8192));
  return btoa(s); }"""


def _canvas(page: Any) -> np.ndarray:
    """The canvas' 8-bit pixels as drawn (base64 across: a long array is slow to pass)."""
    import base64

    return np.frombuffer(base64.b64decode(page.evaluate(READ_CANVAS)), np.uint8).astype(float)


def test_first_frame_before_the_last_byte_and_final_frame_is_the_full_render(
        embedded: Deployment, page: Any, browser: Any, progressive_material: dict[str, Any],
        throttled: _Throttled) -> None:
    mid = progressive_material["id"]
    total = len(throttled.body)
    header, _ = read_package(throttled.body)
    names = [e["name"] for e in header["arrays"]]
    c = header["meta"]["meta"]["components"]
    assert c >= 2 and names[-c:] == [f"coefficients/{k}" for k in range(c)]
    assert header["required"] == names[:-c]  # the coefficients, component by component, last
    coeff = header["arrays"][-1]
    assert coeff["nbytes"] > 2 * HOLD  # the held-back bytes are within the last component

    def rewrite(route: Any) -> None:  # the material record points the viewer at the throttle
        r = route.fetch()
        route.fulfill(response=r, json={**r.json(), "package_url": throttled.url})

    page.route(f"**/v1/materials/{mid}", rewrite)
    page.set_viewport_size({"width": 640, "height": 400})  # frames cost per pixel
    page.goto(embedded.base_url + f"/viewer/{mid}#token={ADMIN}", wait_until="domcontentloaded")
    page.wait_for_function("window.viewer.frames.length > 0 || window.viewer.error",
                           timeout=60_000)
    assert page.evaluate("window.viewer.error") is None
    assert not throttled.sent_all.is_set()  # the last bytes are still held back
    first = page.evaluate("window.viewer.frames[0]")
    assert first["total"] == total and first["received"] < total
    assert page.is_visible("#progress")
    assert "%" in page.inner_text("#progress-text")
    # the stream stalls inside the last component (HOLD < its bytes): the line says so
    page.wait_for_function(f"document.querySelector('#progress-text').textContent"
                           f".includes('component {c} of {c}')", timeout=30_000)
    assert not throttled.sent_all.is_set()
    assert page.evaluate("window.viewer.ready") is False
    partial = _canvas(page)
    throttled.release.set()
    page.wait_for_function("window.viewer.ready || window.viewer.error", timeout=60_000)
    assert page.evaluate("window.viewer.error") is None
    assert throttled.sent_all.is_set()
    frames = page.evaluate("window.viewer.frames")
    end = page.evaluate("window.viewer.streamEnd")
    assert frames[0]["at"] < end["at"]  # drawn before the stream ended
    assert all(f["received"] < total for f in frames)
    assert page.is_hidden("#progress")
    full_drawn = _canvas(page)
    # the prefix lacked coefficients: the first frame is not the final one
    assert np.abs(partial - full_drawn).max() > 20
    progressive = _final_frame(page)

    # the same material loaded whole (no throttle, no streaming) in another page
    ctx = browser.new_context(viewport={"width": 1200, "height": 800})
    try:
        other = ctx.new_page()
        errors: list[str] = []
        other.on("pageerror", lambda e: errors.append(str(e)))
        other.goto(embedded.base_url + f"/viewer/{mid}?progressive=0#token={ADMIN}",
                   wait_until="domcontentloaded")
        other.wait_for_function("window.viewer.ready || window.viewer.error", timeout=60_000)
        assert other.evaluate("window.viewer.error") is None
        assert other.evaluate("window.viewer.frames") == []
        whole = _final_frame(other)
        assert errors == []
    finally:
        ctx.close()
    on = whole[..., 3] > 0
    assert on.sum() > 0.3 * on.size and whole[on][:, :3].max() > 1e-3
    err = np.abs(progressive - whole).max()
    print(f"{len(frames)} progressive frames, first at {first['received']}/{total} bytes; "
          f"final vs whole render max |diff| {err:.3g}")
    assert err <= 1e-6, f"final progressive frame differs from the whole render by {err:.3g}"


def test_texel_samples_endpoint_and_the_inspector(embedded: Deployment, page: Any,
                                                  progressive_material: dict[str, Any]) -> None:
    mid = progressive_material["id"]
    texels: TexelMap = progressive_material["texels"]
    store = SampleStore.open(progressive_material["store"])
    with embedded.client() as c:
        t = 100
        got = c.get(f"/v1/materials/{mid}/texels/{t}/samples").json()
        s, image = store.read_texels(t, t + 1)
        assert got["texel"] == t and got["n_samples"] == got["returned"] == SAMPLES_PER_TEXEL
        np.testing.assert_array_equal(np.asarray(got["wi"], np.float32), s.wi)
        np.testing.assert_array_equal(np.asarray(got["wo"], np.float32), s.wo)
        np.testing.assert_array_equal(np.asarray(got["value"], np.float32), s.value)
        np.testing.assert_array_equal(np.asarray(got["weight"], np.float32), s.weight)
        np.testing.assert_array_equal(got["image"], image)
        assert got["holdout"] == [i % 5 == 0 for i in image.tolist()]
        few = c.get(f"/v1/materials/{mid}/texels/{t}/samples?limit=7").json()
        assert few["returned"] == 7 and few["n_samples"] == SAMPLES_PER_TEXEL
        assert few["wi"][0] == got["wi"][0] and few["wi"][-1] == got["wi"][-1]
        assert c.get(f"/v1/materials/{mid}/texels/{len(texels)}/samples").status_code == 404
        assert c.get(f"/v1/materials/{mid}/texels/-1/samples").status_code == 422
        assert c.get(f"/v1/materials/{mid}/texels/0/samples?limit=0").status_code == 422
        secret = c.post(f"/v1/materials/{mid}/shares").json()["url"].rsplit("/", 1)[-1]
    with embedded.client(token=None) as anon:
        assert anon.get(f"/v1/materials/{mid}/texels/{t}/samples").status_code == 401
        assert anon.get(f"/v1/shared/{secret}/texels/{t}/samples").json() == got

    # the inspector: a click on the canvas' centre picks the texel the ray hits there
    page.goto(embedded.base_url + f"/viewer/{mid}#token={ADMIN}", wait_until="domcontentloaded")
    page.wait_for_function("window.viewer.ready || window.viewer.error", timeout=60_000)
    assert page.evaluate("window.viewer.error") is None
    page.evaluate("([e]) => { window.viewer.set({camera: {eye: e, target: [0, 0, 0], fovy: 50}});"
                  " window.viewer.renderOnce(); }", [EYE])
    box = page.locator("#view").bounding_box()
    fx, fy = 0.37, 0.58  # not the centre: the pick must follow the pixel
    page.mouse.click(box["x"] + fx * box["width"], box["y"] + fy * box["height"])
    page.wait_for_function("window.viewer.inspector && window.viewer.inspector.samples",
                           timeout=30_000)
    ins = page.evaluate("window.viewer.inspector")
    # where that pixel's ray meets the quad (z = 0), in the viewer's camera
    w_px, h_px = page.evaluate("[document.querySelector('#view').width,"
                               " document.querySelector('#view').height]")
    eye = np.asarray(EYE)
    f = -eye / np.linalg.norm(eye)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    th = np.tan(np.radians(50) / 2)
    d = f + (2 * fx - 1) * th * w_px / h_px * r + (1 - 2 * fy) * th * u
    p = eye - eye[2] / d[2] * d
    uv = (p[:2] + 0.05) / 0.1
    H, W = ATLAS
    ay, ax = (1 - uv[1]) * H - 0.5, uv[0] * W - 0.5
    row, col = int(round(ay)), int(round(ax))
    want_t = int(np.flatnonzero((texels.ij[:, 0] == row) & (texels.ij[:, 1] == col))[0])
    assert (ins["row"], ins["col"], ins["texel"]) == (row, col, want_t)
    with embedded.client() as c:
        assert ins["samples"] == c.get(f"/v1/materials/{mid}/texels/{want_t}/samples").json()
    wi, wo = np.asarray(ins["samples"]["wi"]), np.asarray(ins["samples"]["wo"])
    want = progressive_material["model"].predict(np.full(len(wi), want_t), wi, wo)
    rel = np.abs(np.asarray(ins["predicted"]) - want).max() / np.abs(want).max()
    assert rel < 1e-4, f"inspector's model values off by {rel:.2g}"
    assert page.is_visible("#inspector")
    assert page.locator("#inspector-plot circle.sample").count() == SAMPLES_PER_TEXEL
    assert page.locator("#inspector-plot path.model").count() == SAMPLES_PER_TEXEL
    value = np.asarray(ins["samples"]["value"])
    ok = np.asarray(ins["samples"]["weight"]) > 0
    rms = np.sqrt(np.mean((np.asarray(ins["predicted"])[ok] - value[ok]) ** 2))
    assert abs(ins["rms"] - rms) <= 1e-9 * max(rms, 1e-12)
    assert str(want_t) in page.inner_text("#inspector-title")
    # a drag is not a click: it orbits, the inspection stays
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx + 40, cy, steps=3)
    page.mouse.up()
    assert page.evaluate("window.viewer.inspector.texel") == want_t
