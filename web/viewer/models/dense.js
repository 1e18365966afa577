// Every dense-tensor model (pca, tucker, cp, cta, kcta, std, the completion models …; any
// package with header.meta.directional; docs/material-format.md "Dense models between
// captured directions", fitting/tensor/directional.py): the package's directional part,
//   value_c = cos θi · Σ_k f_k(θh, θd, φd) · S[t, k, c]
// with f_k trilinear on a knot grid in the SSF's warped coordinates (θh sqrt, θd linear,
// φd π-periodic; the knot coordinates are ssf.js's knotCoordinate).
// On the GPU: the table is one R32F 2D texture with LINEAR filtering, of (K_θh + 1) columns
// (θh knots; the last repeats knot K_θh − 1) and K · K_φd blocks of (K_θd + 1) rows (block
// k·K_φd + j = term k at φd knot j; its last row repeats knot K_θd − 1), so a bilinear
// lookup gives (θh, θd) and two of them, mixed, φd; the coefficients are an RGBA32F texture
// array on the atlas, layer k = S[·, k, :]; the texel frame two atlas textures, as ssf.js
// (common.js TEXEL_FRAME_GLSL, coefficientLayers, frameTextures).
// On the CPU: the same in float64 (`localValue`, `value`).

import { TEXEL_FRAME_GLSL, atlasIndex, coefficientLayers, frameTextures, texelFrames, worldValue }
  from "./common.js";
import { ANGLES_GLSL, halfDifference, knotCoordinate } from "./ssf.js";

export const name = "dense";

// Two taps (lo, hi, alpha) of axis {warp, knots} at angle a (fitting/ssf/angles.py taps).
function taps(axis, a) {
  const K = axis.knots;
  const x = knotCoordinate(axis, a);
  let lo = Math.floor(x); let al = x - lo;
  if (axis.warp === "periodic") { lo = ((lo % K) + K) % K; return [lo, (lo + 1) % K, al]; }
  if (lo > K - 2) { lo = K - 2; al = 1; }
  return [lo, lo + 1, al];
}

// f_k at the angles of (wi, wo): the table's trilinear interpolation, a Float64Array(K).
export function angularTerms(m, ang) {
  const [kh, kd, kp] = m.axes.map((ax) => ax.knots);
  const [h, d, p] = m.axes.map((ax) => taps(ax, ang[ax.name]));
  const out = new Float64Array(m.K);
  for (let k = 0; k < m.K; k++) {
    let s = 0;
    for (let c = 0; c < 8; c++) {
      const ih = c & 4 ? h[1] : h[0]; const id = c & 2 ? d[1] : d[0]; const ip = c & 1 ? p[1] : p[0];
      const w = (c & 4 ? h[2] : 1 - h[2]) * (c & 2 ? d[2] : 1 - d[2]) * (c & 1 ? p[2] : 1 - p[2]);
      s += w * m.table[((k * kh + ih) * kd + id) * kp + ip];
    }
    out[k] = s;
  }
  return out;
}

// value_c (cos θi · ρ) of texel t at local directions wi, wo.
export function denseValue(m, t, wi, wo) {
  const ang = halfDifference(wi, wo);
  const f = angularTerms(m, ang);
  const out = [0, 0, 0];
  for (let k = 0; k < m.K; k++) {
    for (let c = 0; c < 3; c++) out[c] += f[k] * m.S[(t * m.K + k) * 3 + c];
  }
  return out.map((x) => x * ang.cos_i);
}

function glsl(axes, K) {
  const lit = (x) => (Number.isInteger(x) ? x.toFixed(1) : String(x));
  const [h, d, p] = axes;
  const coord = (ax, a) => {
    const u = `clamp(${a} / ${lit(ax.range[1])}, 0.0, 1.0)`;
    return `(${lit(ax.knots)} - 1.0) * ${ax.warp === "sqrt" ? `sqrt(${u})` : u}`;
  };
  const rows = K * p.knots * (d.knots + 1);
  return /* glsl */ `
${TEXEL_FRAME_GLSL}uniform sampler2D uTable;
${ANGLES_GLSL}vec3 texelValue(ivec2 p, vec3 wiW, vec3 woW) {
  vec3 wi, wo;
  if (!texelLocal(p, wiW, woW, wi, wo)) return vec3(0.0);
  vec3 ang = ssfAngles(wi, wo).xyz;
  float s = (${coord(h, "ang.x")} + 0.5) / ${lit(h.knots + 1)};
  float yd = ${coord(d, "ang.y")} + 0.5;
  float xp = ang.z * (${lit(p.knots)} / ${lit(p.range[1])});
  float fp = floor(xp), ap = xp - fp;
  int j0 = int(mod(fp, ${lit(p.knots)})), j1 = j0 + 1 == ${p.knots} ? 0 : j0 + 1;
  vec3 sum = vec3(0.0);
  for (int k = 0; k < ${K}; k++) {
    float r0 = (float((k * ${p.knots} + j0) * ${d.knots + 1}) + yd) / ${lit(rows)};
    float r1 = (float((k * ${p.knots} + j1) * ${d.knots + 1}) + yd) / ${lit(rows)};
    float f = (1.0 - ap) * texture(uTable, vec2(s, r0)).r + ap * texture(uTable, vec2(s, r1)).r;
    sum += f * texelFetch(uS, ivec3(p, k), 0).rgb;
  }
  return wi.z * sum;
}`;
}

export function build(pkg, texels) {
  const meta = pkg.header.meta && pkg.header.meta.directional;
  if (!meta || meta.format !== "matacq.directional") {
    throw new Error("the package has no directional part (header.meta.directional): refit it with this service");
  }
  if (meta.version > 1) throw new Error(`directional part version ${meta.version} is newer than this viewer`);
  const want = [["theta_h", "sqrt"], ["theta_d", "linear"], ["phi_d", "periodic"]];
  const axes = meta.axes;
  if (axes.length !== 3 || axes.some((ax, i) => ax.name !== want[i][0] || ax.warp !== want[i][1])) {
    throw new Error(`directional axes ${JSON.stringify(axes)} are not (θh sqrt, θd linear, φd periodic)`);
  }
  const a = pkg.arrays;
  const tab = a["directional/table"]; const coef = a["directional/coefficients"];
  if (!tab || !coef) throw new Error("the package has no directional/table or directional/coefficients");
  const [K, kh, kd, kp] = tab.shape;
  if (kh !== axes[0].knots || kd !== axes[1].knots || kp !== axes[2].knots) {
    throw new Error(`directional/table is (${tab.shape}), the header's knots ${axes.map((x) => x.knots)}`);
  }
  const [T, K2, three] = coef.shape;
  if (K2 !== K || three !== 3) throw new Error(`directional/coefficients is (${coef.shape}), want (T, ${K}, 3)`);
  const { H, W, texelIndex } = atlasIndex(texels, T);
  const { frames } = texelFrames(texels, T);
  const ij = texels.arrays.ij.data;
  const S = coef.data; const table = tab.data;
  // the table texture: column ih, row (k·Kφ + j)·(Kd + 1) + id; last column/row repeated
  const tw = kh + 1; const th = K * kp * (kd + 1);
  const img = new Float32Array(tw * th);
  for (let k = 0; k < K; k++) {
    for (let j = 0; j < kp; j++) {
      for (let r = 0; r <= kd; r++) {
        const id = Math.min(r, kd - 1);
        const row = (k * kp + j) * (kd + 1) + r;
        for (let col = 0; col <= kh; col++) {
          const ih = Math.min(col, kh - 1);
          img[row * tw + col] = table[((k * kh + ih) * kd + id) * kp + j];
        }
      }
    }
  }
  const textures = [
    coefficientLayers(H, W, T, ij, S, K),  // layer k = S[·, k, :]
    ...frameTextures(H, W, T, ij, frames),
    { name: "uTable", kind: "2d", width: tw, height: th, format: "r32f", linear: true, data: img },
  ];
  const model = { K, T, axes, table, S };
  const localValue = (t, wi, wo) => denseValue(model, t, wi, wo);
  const value = worldValue(texelIndex, frames, localValue);
  return { model: pkg.header.model, H, W, T, K, axes, textures, glsl: glsl(axes, K), texelIndex, value,
    localValue, info: `${pkg.header.model}: ${K} terms over (θh, θd, φd) knots ${axes.map((x) => x.knots).join("×")}` };
}
