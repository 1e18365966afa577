// The texel inspector: a click on the mesh (viewer.js) picks the texel under it and plots its
// measured samples (GET …/texels/{t}/samples: the capture's sample store, directions in the
// texel's local frame) against the model's value at the same directions, as an SVG scatter:
// x = θh (degrees), y = the luminance of cos θi · ρ (the fitted quantity); circles the
// samples (filled: training, hollow: held out, grey: weight 0), crosses the model.
// window.viewer.inspector holds the last inspection ({texel, row, col, samples, predicted,
// rms}); window.viewer.inspect(x, y) and inspectTexel(t) drive it from tests.

import * as BRDF from "./brdf.js";

const LUMA = [0.2126, 0.7152, 0.0722];
const luma = (v) => LUMA[0] * v[0] + LUMA[1] * v[1] + LUMA[2] * v[2];
const SVG = "http://www.w3.org/2000/svg";

// The model's cos θi · ρ (RGB) of texel t at local unit directions, or null when the model
// module gives no local evaluation.
export function predict(atlas, t, wi, wo) {
  if (atlas.localValue) return atlas.localValue(t, wi, wo);
  if (atlas.params) {  // microfacet: local frame, normal +z
    if (wi[2] <= 0 || wo[2] <= 0) return [0, 0, 0];
    return BRDF.microfacetBrdf(atlas.params(t), [0, 0, 1], wi, wo).map((x) => x * wi[2]);
  }
  return null;
}

export function thetaH(wi, wo) {
  const h = BRDF.normalize([wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]]);
  return Math.acos(Math.min(Math.max(h[2], -1), 1));
}

function el(name, attrs, text) {
  const e = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, String(v));
  if (text !== undefined) e.textContent = text;
  return e;
}

// Draws samples vs model into the SVG; returns {rms, relRms} over samples of weight > 0.
export function plot(svg, samples, predicted) {
  const W = Number(svg.getAttribute("width")); const H = Number(svg.getAttribute("height"));
  const m = { l: 40, r: 8, t: 8, b: 26 };
  const n = samples.value.length;
  const xs = samples.wi.map((wi, k) => (thetaH(wi, samples.wo[k]) * 180) / Math.PI);
  const ys = samples.value.map(luma);
  const ps = predicted ? predicted.map(luma) : [];
  const yMax = Math.max(1e-6, ...ys, ...ps) * 1.05;
  const X = (x) => m.l + (x / 90) * (W - m.l - m.r);
  const Y = (y) => H - m.b - (y / yMax) * (H - m.t - m.b);
  svg.replaceChildren(el("rect", { x: m.l, y: m.t, width: W - m.l - m.r, height: H - m.t - m.b,
    fill: "none", stroke: "#555" }));
  for (const tick of [0, 30, 60, 90]) {
    svg.append(el("text", { x: X(tick), y: H - m.b + 12, "text-anchor": "middle" }, `${tick}°`));
  }
  svg.append(el("text", { x: (m.l + W) / 2, y: H - 2, "text-anchor": "middle" }, "θh"));
  for (const f of [0, 0.5, 1]) {
    svg.append(el("text", { x: m.l - 3, y: Y(f * yMax) + 3, "text-anchor": "end" },
      (f * yMax).toPrecision(2)));
  }
  let se = 0; let sy = 0; let used = 0;
  for (let k = 0; k < n; k++) {
    const ok = samples.weight[k] > 0;
    const colour = !ok ? "#777" : "#4fc3f7";
    svg.append(el("circle", { cx: X(xs[k]), cy: Y(ys[k]), r: 2.2, stroke: colour,
      fill: samples.holdout[k] || !ok ? "none" : colour, class: "sample" }));
    if (predicted) {
      const x = X(xs[k]); const y = Y(ps[k]);
      svg.append(el("path", { d: `M${x - 2} ${y - 2}L${x + 2} ${y + 2}M${x - 2} ${y + 2}L${x + 2} ${y - 2}`,
        stroke: "#ffb74d", "stroke-width": 1, class: "model" }));
      if (ok) {
        for (let c = 0; c < 3; c++) {
          se += (predicted[k][c] - samples.value[k][c]) ** 2; sy += samples.value[k][c] ** 2;
        }
        used += 1;
      }
    }
  }
  return used ? { rms: Math.sqrt(se / (3 * used)), relRms: Math.sqrt(se / Math.max(sy, 1e-30)) } : null;
}

export function initInspector({ viewer, api, base, token, fetchOk }) {
  const box = document.querySelector("#inspector");
  if (!box) return;
  const svg = document.querySelector("#inspector-plot");
  const title = document.querySelector("#inspector-title");
  const info = document.querySelector("#inspector-info");
  document.querySelector("#inspector-close").addEventListener("click", () => { box.hidden = true; });
  let seq = 0;
  const inspectTexel = async (texel, where = {}) => {
    const mine = ++seq;
    box.hidden = false;
    title.textContent = `texel ${texel}`;
    info.textContent = "loading samples…";
    try {
      const s = await fetchOk(`${base}/texels/${texel}/samples`, token);
      if (mine !== seq) return null;
      const atlas = api.atlas || viewer.material;
      const predicted = atlas.localValue || atlas.params
        ? s.wi.map((wi, k) => predict(atlas, texel, wi, s.wo[k])) : null;
      const err = plot(svg, s, predicted);
      title.textContent = `texel ${texel}${where.row !== undefined ? ` (atlas row ${where.row}, col ${where.col})` : ""}`;
      info.textContent = `${s.returned} of ${s.n_samples} samples`
        + (err ? ` · RMS ${err.rms.toPrecision(3)} · relative ${err.relRms.toPrecision(3)}` : "")
        + (predicted ? "" : " · this model has no local evaluation");
      api.inspector = { texel, ...where, samples: s, predicted, ...(err || {}) };
      return api.inspector;
    } catch (e) {
      info.textContent = String(e.message || e);
      api.inspector = { texel, error: String(e.message || e) };
      return api.inspector;
    }
  };
  api.inspectTexel = inspectTexel;
  api.inspect = (x, y) => {
    const hit = viewer.pickTexel(x, y);
    if (!hit) return null;
    return inspectTexel(hit.texel, { row: hit.row, col: hit.col });
  };
}
