// Photo comparison: the material against the photos of its capture, from the registered
// cameras under the registered lights (GET {material}/shots, held-out shots first; the photo
// of one: GET …/shots/{id}/photo, linear radiance in the MTQI float32 container,
// service/routes/viewer.py). Picking a shot (#shot-picker) snaps the viewer to its camera
// (state.shot: pinhole K and pose, the canvas at the photo's size) and light, and shows the
// photo beside the render (#compare-mode "side"), under a split wipe ("split", position
// #compare-split) or the error map alone ("error").
//
// The error is the fit report's (acquisition/relight.py error_map, relight_report.py): per
// pixel e = min(|mean_c render − mean_c photo| / (|mean_c photo| + ε), 1), ε = 1 % of the
// 99th percentile (numpy's linear interpolation) of the photo's channel mean over the object
// pixels; object pixels are those the mesh covers at the pixel centre where the photo or the
// render is non-zero. #compare-rms prints √(mean e²) over them, #compare-relrms the report's
// relative RMS √(Σ(render − photo)² / Σ photo²) over all channels, #compare-pixels their count.
// The render is linear radiance (value · I / d², no exposure, no clamp) read from a float
// target; photo and render are displayed at the viewer's exposure, set on a pick so that the
// photo's 99th percentile over the object maps to 1. window.viewer.compare drives it in tests.

const $ = (s) => document.querySelector(s);

// An MTQI/1 image: {width, height, channels, data: Float32Array (rows top to bottom)}.
export function decodePhoto(buf) {
  const dv = new DataView(buf);
  const magic = String.fromCharCode(...new Uint8Array(buf, 0, 4));
  if (magic !== "MTQI" || dv.getUint32(4, true) !== 1) throw new Error("not an MTQI/1 image");
  const width = dv.getUint32(8, true); const height = dv.getUint32(12, true);
  const channels = dv.getUint32(16, true);
  const n = width * height * channels;
  const data = new Float32Array(n);
  for (let i = 0; i < n; i++) data[i] = dv.getFloat32(20 + 4 * i, true);
  return { width, height, channels, data };
}

// numpy.percentile(values, q) with its default linear interpolation.
export function percentile(values, q) {
  const a = Float64Array.from(values).sort();
  if (!a.length) return NaN;
  const idx = (q / 100) * (a.length - 1);
  const lo = Math.floor(idx); const hi = Math.min(lo + 1, a.length - 1);
  return a[lo] + (a[hi] - a[lo]) * (idx - lo);
}

// The comparison of a linear render (RGBA, A > 0 on the mesh) with a photo (RGB), both
// rows top to bottom at one size: the error map (−1 outside the object), its RMS, the
// relative RMS, ε, the object pixel count and the photo's 99th percentile over the object.
export function compareImages(render, photo, width, height) {
  const n = width * height;
  const mask = new Uint8Array(n);
  const ybar = new Float64Array(n); const pbar = new Float64Array(n);
  const inside = []; const rgb = [];
  for (let i = 0; i < n; i++) {
    const p = [render[4 * i], render[4 * i + 1], render[4 * i + 2]];
    const y = [photo[3 * i], photo[3 * i + 1], photo[3 * i + 2]];
    const hit = render[4 * i + 3] > 0;
    const lit = Math.abs(y[0]) + Math.abs(y[1]) + Math.abs(y[2]) > 0 || Math.abs(p[0]) + Math.abs(p[1]) + Math.abs(p[2]) > 0;
    ybar[i] = (y[0] + y[1] + y[2]) / 3; pbar[i] = (p[0] + p[1] + p[2]) / 3;
    if (hit && lit) { mask[i] = 1; inside.push(ybar[i]); rgb.push(...y); }
  }
  const eps = Math.max(inside.length ? 0.01 * percentile(inside, 99) : 0, 1e-12);
  const error = new Float32Array(n).fill(-1);
  let s2 = 0; let num = 0; let den = 0; let count = 0;
  for (let i = 0; i < n; i++) {
    if (!mask[i]) continue;
    const e = Math.min(Math.abs(pbar[i] - ybar[i]) / (Math.abs(ybar[i]) + eps), 1);
    error[i] = e; s2 += e * e; count++;
    for (let c = 0; c < 3; c++) {
      const d = render[4 * i + c] - photo[3 * i + c];
      num += d * d; den += photo[3 * i + c] ** 2;
    }
  }
  return { error, mask, eps, pixels: count, rms: count ? Math.sqrt(s2 / count) : NaN,
    relRms: den > 0 ? Math.sqrt(num / den) : NaN, scale: rgb.length ? percentile(rgb, 99) : NaN };
}

// Matplotlib's inferno, as the degree-6 polynomial fit of Matt Zucker (CC0): t ∈ [0, 1] → RGB.
const INFERNO = [
  [0.0002189403691192265, 0.001651004631001012, -0.01948089843709184],
  [0.1065134194856116, 0.5639564367884091, 3.932712388889277],
  [11.60249308247187, -3.972853965665698, -15.9423941062914],
  [-41.70399613139459, 17.43639888205313, 44.35414519872813],
  [77.162935699427, -33.40235894210092, -81.80730925738993],
  [-71.31942824499214, 32.62606426397723, 73.20951985803202],
  [25.13112622477341, -12.24266895238567, -23.07032500287172]];
export function inferno(t) {
  return [0, 1, 2].map((c) => {
    let v = 0;
    for (let k = INFERNO.length - 1; k >= 0; k--) v = v * t + INFERNO[k][c];
    return Math.round(255 * Math.min(Math.max(v, 0), 1));
  });
}

const srgb8 = (x) => {
  const v = Math.min(Math.max(x, 0), 1);
  return Math.round(255 * (v <= 0.0031308 ? 12.92 * v : 1.055 * v ** (1 / 2.4) - 0.055));
};

function paint(canvas, width, height, pixel) {
  canvas.width = width; canvas.height = height;
  const ctx = canvas.getContext("2d");
  const img = ctx.createImageData(width, height);
  for (let i = 0; i < width * height; i++) {
    const [r, g, b] = pixel(i);
    img.data.set([r, g, b, 255], 4 * i);
  }
  ctx.putImageData(img, 0, 0);
}

export async function initCompare({ viewer, state, api, base, token, fetchOk, canvas, redraw }) {
  const bar = $("#compare-bar"); const stage = $("#stage");
  const picker = $("#shot-picker"); const mode = $("#compare-mode"); const split = $("#compare-split");
  const photoCanvas = $("#compare-photo"); const errorCanvas = $("#compare-error");
  const cmp = { shots: [], current: null, photo: null, result: null, busy: false };
  api.compare = cmp;
  const list = await fetchOk(`${base}/shots`, token);
  cmp.shots = list.items;
  if (!cmp.shots.length) return cmp;
  const none = document.createElement("option");
  none.value = ""; none.textContent = "— pick a shot —";
  picker.replaceChildren(none, ...cmp.shots.map((s) => {
    const o = document.createElement("option");
    o.value = String(s.id);
    o.textContent = `${s.heldout ? "held-out · " : ""}${s.view} × ${s.light} (#${s.id})`;
    return o;
  }));
  bar.hidden = false;
  const bars = $("#compare-colourbar");
  paint(bars, 128, 1, (i) => inferno(i / 127));

  const showPhoto = () => {
    const p = cmp.photo;
    if (!p) return;
    const g = 2 ** state.exposure;
    paint(photoCanvas, p.width, p.height, (i) => [0, 1, 2].map((c) => srgb8(p.data[3 * i + c] * g)));
  };
  const layout = () => {
    const on = Boolean(state.shot);
    const m = mode.value;
    stage.classList.toggle("compare", on);
    stage.classList.toggle("split", on && m === "split");
    photoCanvas.hidden = !on || m === "error";
    errorCanvas.hidden = !on || m === "split";
    split.hidden = !on || m !== "split";
    photoCanvas.style.clipPath = on && m === "split" ? `inset(0 0 0 ${100 * Number(split.value)}%)` : "";
  };

  // The comparison of the current shot: render (linear), error map, numbers on the page.
  cmp.update = () => {
    const s = cmp.current; const p = cmp.photo;
    const lin = viewer.readFloat(true);
    const r = compareImages(lin, p.data, p.width, p.height);
    cmp.result = r;
    paint(errorCanvas, p.width, p.height, (i) => (r.mask[i] ? inferno(r.error[i]) : [40, 40, 44]));
    $("#compare-rms").textContent = r.rms.toFixed(4);
    $("#compare-relrms").textContent = r.relRms.toFixed(4);
    $("#compare-pixels").textContent = `${r.pixels} object pixels · ε ${r.eps.toExponential(3)}`
      + (s.camera.distortion.some((d) => d !== 0) ? " · photo undistorted to the pinhole view" : "");
    return r;
  };

  // Snap to shot `id`: its camera, light and photo; then compare.
  cmp.pick = async (id) => {
    const s = cmp.shots.find((x) => x.id === Number(id));
    if (!s) throw new Error(`no shot ${id}`);
    cmp.busy = true;
    try {
      const p = decodePhoto(await fetchOk(s.photo_url, token, "bytes"));
      if (p.width !== s.camera.width || p.height !== s.camera.height) {
        throw new Error(`shot ${id}: photo ${p.width}×${p.height}, camera ${s.camera.width}×${s.camera.height}`);
      }
      cmp.current = s; cmp.photo = p;
      state.shot = s.camera;
      state.fixedSize = true;
      canvas.width = s.camera.width; canvas.height = s.camera.height;
      state.light.position = s.light_position.slice();
      state.light.intensity = s.intensity.slice();
      // the orbit continues from this eye when the camera is dragged
      const t = viewer.centre; const d = s.camera.eye.map((x, k) => x - t[k]); const rr = Math.hypot(...d);
      Object.assign(state.camera, { target: t, distance: rr, yaw: Math.atan2(d[1], d[0]), pitch: Math.asin(d[2] / rr) });
      const r = cmp.update();
      if (r.scale > 0) {
        state.exposure = -Math.log2(r.scale);
        $("#exposure").value = state.exposure;
      }
      picker.value = String(s.id);
      layout(); showPhoto(); redraw();
      return { rms: r.rms, relRms: r.relRms, eps: r.eps, pixels: r.pixels, exposure: state.exposure };
    } finally { cmp.busy = false; }
  };
  // the error map as numbers (−1 outside the object), rows top to bottom
  cmp.errorMap = () => Array.from(cmp.result.error);
  cmp.leave = () => {
    state.shot = null; state.fixedSize = false; cmp.current = null;
    picker.value = ""; layout(); redraw();
  };
  api.leaveShot = cmp.leave;

  picker.addEventListener("change", () => {
    if (!picker.value) { cmp.leave(); return; }
    cmp.pick(picker.value).catch((e) => { api.error = String(e.message || e); });
  });
  mode.addEventListener("change", layout);
  split.addEventListener("input", layout);
  $("#exposure").addEventListener("input", showPhoto);
  $("#compare-leave").addEventListener("click", () => cmp.leave());
  return cmp;
}
