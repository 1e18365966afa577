"""The web viewer's loading and shading cost, per model (issue 15).

    PYTHONPATH=. .venv/bin/python bench/viewer.py [--atlas 192] [--repeat 3] [--mbps 0]

A medium material on the planar quad of ``tests/e2e/test_viewer.py`` (an ``--atlas``²
texel map: 36 864 texels by default), as ``microfacet`` and as ``ssf`` (3 components,
knots 12×6×6: the angular tables of a small fitted SSF, coefficients varying over the
atlas), published into an embedded service on loopback and opened in headless Chromium
(SwiftShader, as the browser tests). Per model:

* package bytes;
* time to the first frame (streamed: from the coarse prefix) and to the full-detail frame,
  from navigation start, each over the time to the full-detail frame of a viewer that
  fetches the package whole (``?progressive=0``) in the same run — a fresh browser context
  per load (no cache), the two kinds alternating, after one warm-up load, the median of
  ``--repeat`` loads (no frame while loading: the first frame is the full one); ``--mbps N`` throttles the
  network to N MB/s (Chromium's own emulation) to show what a slow link gives;
* the shader's cost per frame at 512² with the quad filling the view, over a
  one-texture-lookup shader (``texelFetch`` of an RGBA32F texture, full-screen) on a 512²
  canvas in the same page: median of 7 frames, each closed by a 1-pixel ``readPixels``.
"""

from __future__ import annotations

import argparse
import io
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

BASELINE = """async () => {
  const c = document.createElement('canvas'); c.width = 512; c.height = 512;
  const gl = c.getContext('webgl2', { antialias: false, preserveDrawingBuffer: true });
  const sh = (t, s) => { const x = gl.createShader(t); gl.shaderSource(x, s); gl.compileShader(x);
    if (!gl.getShaderParameter(x, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(x)); return x; };
  const p = gl.createProgram();
  gl.attachShader(p, sh(gl.VERTEX_SHADER, `#version 300 es
    void main() { vec2 v = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
      gl_Position = vec4(v * 2.0 - 1.0, 0.0, 1.0); }`));
  gl.attachShader(p, sh(gl.FRAGMENT_SHADER, `#version 300 es
    precision highp float; uniform highp sampler2D uT; out vec4 o;
    void main() { o = texelFetch(uT, ivec2(gl_FragCoord.xy) % 256, 0); }`));
  gl.linkProgram(p); gl.useProgram(p);
  const t = gl.createTexture(); gl.bindTexture(gl.TEXTURE_2D, t);
  const data = new Float32Array(256 * 256 * 4).map((_, i) => (i % 97) / 97);
  gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, 256, 256, 0, gl.RGBA, gl.FLOAT, data);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  gl.viewport(0, 0, 512, 512);
  const px = new Uint8Array(4); const times = [];
  for (let k = 0; k < 8; k++) {
    const t0 = performance.now();
    gl.clear(gl.COLOR_BUFFER_BIT); gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
    if (k) times.push(performance.now() - t0);
  }
  return times;
}"""

MODEL_FRAMES = """() => {
  window.viewer.resize(512, 512);
  window.viewer.set({camera: {eye: [0.0, -0.02, 0.1], target: [0, 0, 0], fovy: 40},
                     light: {position: [0.02, 0.03, 0.08], intensity: [0.01, 0.01, 0.01]}});
  const gl = document.querySelector('#view').getContext('webgl2');
  const px = new Uint8Array(4); const times = [];
  for (let k = 0; k < 8; k++) {
    const t0 = performance.now();
    window.viewer.renderOnce();
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
    if (k) times.push(performance.now() - t0);
  }
  return times;
}"""


def _materials(services: Any, atlas: int) -> dict[str, tuple[str, int]]:
    from acquisition.jsonable import jsonable
    from acquisition.registration.atlas import texel_map
    from storage.package import split_model_arrays, write_package
    from tests.e2e.test_viewer import _model, _quad, publish_material
    from tests.e2e.test_viewer_progressive import _big_ssf

    mesh = _quad()
    texels = texel_map(mesh, (atlas, atlas))
    out = {}
    for name, model in (("microfacet", _model(texels)), ("ssf", _big_ssf(texels))):
        mid = publish_material(services, mesh, texels, model)
        arrays, meta = split_model_arrays(model.to_arrays())
        size = write_package(io.BytesIO(), model=name, arrays=arrays, meta=jsonable(meta))
        out[name] = (mid, size)
    return out


def _load(browser: Any, url: str, mbps: float) -> dict[str, Any]:
    ctx = browser.new_context(viewport={"width": 512, "height": 560})
    try:
        page = ctx.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        if mbps > 0:
            cdp = ctx.new_cdp_session(page)
            cdp.send("Network.enable")
            cdp.send("Network.emulateNetworkConditions", {
                "offline": False, "latency": 0, "uploadThroughput": -1,
                "downloadThroughput": mbps * 1e6})
        page.goto(url, wait_until="domcontentloaded")
        page.wait_for_function("window.viewer.ready || window.viewer.error", timeout=600_000)
        if page.evaluate("window.viewer.error") or errors:
            raise RuntimeError(f"viewer failed: {page.evaluate('window.viewer.error')} {errors}")
        got = page.evaluate("({frames: window.viewer.frames, ready: window.viewer.readyAt})")
        got["first"] = got["frames"][0]["at"] if got["frames"] else got["ready"]
        return got
    finally:
        ctx.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--atlas", type=int, default=192, help="atlas side (texels = side²)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--mbps", type=float, default=0.0, help="throttle to this many MB/s (0: off)")
    args = ap.parse_args()

    from playwright.sync_api import sync_playwright

    from tests.e2e.conftest import CHROMIUM
    from tests.integration.conftest import ADMIN, Deployment, _app_factory, _settings_env

    with tempfile.TemporaryDirectory(prefix="bench-viewer-") as tmp:
        env = _settings_env(Path(tmp))
        dep = Deployment("embedded", env, _app_factory(env))
        dep.start()
        try:
            mats = _materials(dep.services, args.atlas)
            rows = []
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=[
                    "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                    "--ignore-gpu-blocklist", "--disable-quic"])
                for name, (mid, size) in mats.items():
                    base = f"{dep.base_url}/viewer/{mid}"
                    whole, first, full, n_frames = [], [], [], []
                    _load(browser, f"{base}#token={ADMIN}", args.mbps)  # warm-up, not counted
                    for _ in range(args.repeat):
                        w = _load(browser, f"{base}?progressive=0#token={ADMIN}", args.mbps)
                        s = _load(browser, f"{base}#token={ADMIN}", args.mbps)
                        whole.append(w["ready"])
                        first.append(s["first"])
                        full.append(s["ready"])
                        n_frames.append(len(s["frames"]))
                    ctx = browser.new_context(viewport={"width": 700, "height": 700})
                    page = ctx.new_page()
                    page.goto(f"{base}?progressive=0#token={ADMIN}", wait_until="domcontentloaded")
                    page.wait_for_function("window.viewer.ready || window.viewer.error",
                                           timeout=600_000)
                    model_ms = statistics.median(page.evaluate(MODEL_FRAMES))
                    base_ms = statistics.median(page.evaluate(BASELINE))
                    ctx.close()
                    wm = statistics.median(whole)
                    rows.append((name, size, statistics.median(first), statistics.median(full), wm,
                                 int(np.median(n_frames)), model_ms, base_ms))
                browser.close()
        finally:
            dep.stop()
    side = args.atlas
    print(f"\nmedium material: {side}×{side} atlas ({side * side} texels), loopback"
          f"{f', throttled to {args.mbps:g} MB/s' if args.mbps else ''}; median of {args.repeat}"
          " loads (ms from navigation start)\n")
    print("| model | package KiB | first frame / whole load | full detail / whole load | "
          "frames while loading | shader 512² / one lookup | (ms: first, full, whole; "
          "frame, lookup) |")
    print("|---|---|---|---|---|---|---|")
    for name, size, f, full_, w, nf, m, b in rows:
        print(f"| {name} | {size / 1024:.0f} | {f / w:.2f} | {full_ / w:.2f} | {nf} | "
              f"{m / b:.1f}× | {f:.0f}, {full_:.0f}, {w:.0f}; {m:.1f}, {b:.1f} |")


if __name__ == "__main__":
    main()
