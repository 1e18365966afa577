// The `ssf` model (fitting/ssf/, docs/material-format.md "ssf"): per texel
//   value_k = cos θi · Σ_c S[t, c, k] · Π_d f_c,d(a_d),   a = (θh, θd, φd[, φh])
// with each factor piecewise linear in a warped angle coordinate.
// On the GPU: the factors are 1D lookups with linear filtering, one R32F texture per axis of
// (K + 1) × C texels (row c = component c; a periodic axis repeats knot 0 in column K), and
// the coefficients an RGBA32F texture array on the atlas, layer c = S[·, c, :] (alpha 1 on
// texels); the texel frame is two atlas textures (normal, tangent; common.js
// TEXEL_FRAME_GLSL, coefficientLayers, frameTextures). On the CPU: the same
// formula in float64, with the two-tap interpolation of fitting/ssf/angles.py.
// Coefficients, by the arrays present (docs/material-format.md, "ssf"): ssf arrays version 2
// stores one (T, 3) array `coefficients/<c>` per component, written in component order (a
// prefix of the package holds the first components of every texel: drawn with the rest 0,
// the truncation of the sum); version 1 one texel-major `coefficients` (T, C, 3).

import { TEXEL_FRAME_GLSL, atlasIndex, coefficientLayers, frameTextures, texelFrames, worldValue }
  from "./common.js";

export const name = "ssf";

// GLSL: `vec4 ssfAngles(vec3 wi, vec3 wo)`, (θh, θd, φd, φh) of local unit directions (also
// used by models/dense.js).
export const ANGLES_GLSL = /* glsl */ `
// (θh, θd, φd, φh) of local unit directions, as fitting/ssf/angles.py; θ from atan2 of
// (sin, cos), which keeps float32 accurate near θh = 0 where the sqrt warp is steep.
vec4 ssfAngles(vec3 wi, vec3 wo) {
  vec3 h = normalize(wi + wo);
  float st = length(h.xy);
  bool flat_ = st < 1e-6;
  float cp = flat_ ? 1.0 : h.x / st, sp = flat_ ? 0.0 : h.y / st;
  float dx = h.z * (cp * wi.x + sp * wi.y) - st * wi.z, dy = cp * wi.y - sp * wi.x;
  return vec4(atan(st, h.z), atan(length(cross(wi, h)), dot(wi, h)), mod(atan(dy, dx), PI),
              mod(atan(sp, cp), 2.0 * PI));
}
`;
const HALF_PI = Math.PI / 2;

// Rusinkiewicz angles of local unit directions (fitting/ssf/angles.py half_difference):
// {theta_h, theta_d, phi_d, phi_h, cos_i}.
export function halfDifference(wi, wo) {
  let hx = wi[0] + wo[0]; let hy = wi[1] + wo[1]; let hz = wi[2] + wo[2];
  const rxy2 = hx * hx + hy * hy;
  const inv = 1 / Math.sqrt(Math.max(rxy2 + hz * hz, 1e-30));
  hx *= inv; hy *= inv; hz *= inv;
  const r = Math.sqrt(rxy2) * inv;
  const flat = r < 1e-6;
  const cx = flat ? 1 : hx / r;
  const sy = flat ? 0 : hy / r;
  const cosD = wi[0] * hx + wi[1] * hy + wi[2] * hz;
  const acos = (x) => Math.acos(Math.min(Math.max(x, -1), 1));
  const mod = (x, m) => ((x % m) + m) % m;
  const dx = hz * (cx * wi[0] + sy * wi[1]) - r * wi[2];
  const dy = cx * wi[1] - sy * wi[0];
  return { theta_h: acos(hz), theta_d: acos(cosD), phi_d: mod(Math.atan2(dy, dx), Math.PI),
    phi_h: mod(Math.atan2(sy, cx), 2 * Math.PI), cos_i: Math.max(wi[2], 0) };
}

// Index coordinate x (in knot intervals) of angle a on an axis {warp, range, knots}.
export function knotCoordinate(axis, a) {
  const k = axis.knots; const hi = axis.range[1];
  if (axis.warp === "periodic") return (a * k) / hi;
  const u = Math.min(Math.max(a, 0), hi) / hi;
  return (k - 1) * (axis.warp === "sqrt" ? Math.sqrt(u) : u);
}

// Two-tap linear interpolation of factor row c (a Float32Array (C, K), C order) at x.
function factorAt(f, K, c, x, periodic) {
  let lo = Math.floor(x); let al = x - lo; let hi;
  if (periodic) { lo = ((lo % K) + K) % K; hi = (lo + 1) % K; }
  else { if (lo > K - 2) { lo = K - 2; al = 1; } hi = lo + 1; }
  return (1 - al) * f[c * K + lo] + al * f[c * K + hi];
}

// value_k (cos θi · ρ̃_k) of texel t at local directions wi, wo: the model on the CPU.
export function ssfValue(m, t, wi, wo) {
  const ang = halfDifference(wi, wo);
  const out = [0, 0, 0];
  for (let c = 0; c < m.C; c++) {
    let p = 1;
    m.axes.forEach((ax, d) => {
      p *= factorAt(m.factors[d], ax.knots, c, knotCoordinate(ax, ang[ax.name]), ax.warp === "periodic");
    });
    for (let k = 0; k < 3; k++) out[k] += p * m.S[(t * m.C + c) * 3 + k];
  }
  return out.map((x) => x * ang.cos_i);
}

// S (T, C, 3) texel-major, float32, of a package's arrays in either layout (version 1's
// `coefficients` as it is; version 2's `coefficients/<c>` interleaved).
export function coefficients(a, C) {
  if (a.coefficients) {
    const [T, C1, three] = a.coefficients.shape;
    if (three !== 3 || C1 !== C) {
      throw new Error(`coefficients must be (T, ${C}, 3), got (${a.coefficients.shape})`);
    }
    return { T, S: a.coefficients.data };
  }
  const parts = [];
  for (let c = 0; c < C; c++) {
    const p = a[`coefficients/${c}`];
    if (!p) throw new Error(`the package has no array coefficients/${c} (nor coefficients)`);
    if (p.shape.length !== 2 || p.shape[1] !== 3 || (c && p.shape[0] !== parts[0].shape[0])) {
      throw new Error(`coefficients/${c} must be (T, 3), got (${p.shape})`);
    }
    parts.push(p);
  }
  const T = parts[0].shape[0];
  const S = new Float32Array(T * C * 3);
  parts.forEach((p, c) => {
    const d = p.data;
    for (let t = 0; t < T; t++) {
      const o = (t * C + c) * 3;
      S[o] = d[3 * t]; S[o + 1] = d[3 * t + 1]; S[o + 2] = d[3 * t + 2];
    }
  });
  return { T, S };
}

// What a prefix of an ssf package holds, for the progress line: "component k of C" while
// component k (1-based) of the version-2 layout is arriving; "" for version 1 (texel by
// texel) or once every coefficient is in. `rows`: package.js prefixStatus's.
export function prefixInfo(header, rows) {
  const meta = header.meta && header.meta.meta;
  const C = meta && meta.components;
  if (!C || !rows) return "";
  const byName = Object.fromEntries(header.arrays.map((e) => [e.name, e]));
  for (let c = 0; c < C; c++) {
    const e = byName[`coefficients/${c}`];
    if (!e) return "";
    if (rows[e.name] < e.shape[0]) return `component ${c + 1} of ${C}`;
  }
  return "";
}

function glsl(axes, C) {
  const samplers = axes.map((_, d) => `uF${d}`).join(", ");
  const lit = (x) => (Number.isInteger(x) ? x.toFixed(1) : String(x));  // a GLSL float literal
  const component = { theta_h: "x", theta_d: "y", phi_d: "z", phi_h: "w" };
  const coord = (ax) => {
    const k = lit(ax.knots); const hi = lit(ax.range[1]); const a = `ang.${component[ax.name]}`;
    if (ax.warp === "periodic") return `${a} * (${k} / ${hi})`;
    const u = `clamp(${a} / ${hi}, 0.0, 1.0)`;
    return `(${k} - 1.0) * ${ax.warp === "sqrt" ? `sqrt(${u})` : u}`;
  };
  const lookups = axes.map((ax, d) => `  float s${d} = (${coord(ax)} + 0.5) / ${lit(ax.knots + 1)};`).join("\n");
  const product = axes.map((_, d) => `texture(uF${d}, vec2(s${d}, tc)).r`).join(" * ");
  return /* glsl */ `
${TEXEL_FRAME_GLSL}uniform sampler2D ${samplers};
${ANGLES_GLSL}vec3 texelValue(ivec2 p, vec3 wiW, vec3 woW) {
  vec3 wi, wo;
  if (!texelLocal(p, wiW, woW, wi, wo)) return vec3(0.0);
  vec4 ang = ssfAngles(wi, wo);
${lookups}
  vec3 sum = vec3(0.0);
  for (int c = 0; c < ${C}; c++) {
    float tc = (float(c) + 0.5) / ${lit(C)};
    sum += ${product} * texelFetch(uS, ivec3(p, c), 0).rgb;
  }
  return wi.z * sum;
}`;
}

export function build(pkg, texels) {
  const meta = pkg.header.meta && pkg.header.meta.meta;
  if (!meta || meta.format !== "matacq.ssf") throw new Error("not an ssf package (header.meta.meta.format)");
  if (meta.version > 2) throw new Error(`ssf package version ${meta.version} is newer than this viewer`);
  const a = pkg.arrays;
  const C = meta.components ?? (a.coefficients ? a.coefficients.shape[1] : undefined);
  if (!Number.isInteger(C) || C < 1) throw new Error("the ssf package does not say its components (header.meta.meta.components)");
  const { T, S } = coefficients(a, C);
  const axes = meta.axes;
  const known = { theta_h: ["sqrt"], theta_d: ["linear"], phi_d: ["periodic"], phi_h: ["periodic"] };
  for (const ax of axes) {
    if (!(known[ax.name] || []).includes(ax.warp)) {
      throw new Error(`ssf axis ${ax.name} with warp ${ax.warp} is not one this viewer knows`);
    }
  }
  const factors = axes.map((ax) => {
    const f = a[`factor_${ax.name}`];
    if (!f) throw new Error(`the package has no array factor_${ax.name}`);
    if (f.shape[0] !== C || f.shape[1] !== ax.knots) {
      throw new Error(`factor_${ax.name} is (${f.shape}), the header says (${C}, ${ax.knots})`);
    }
    return f.data;
  });
  const { H, W, texelIndex } = atlasIndex(texels, T);
  const { frames, hasTangent } = texelFrames(texels, T);
  if (axes.length === 4 && !hasTangent) throw new Error("an anisotropic ssf needs the texel tangents");
  const ij = texels.arrays.ij.data;
  const textures = [
    coefficientLayers(H, W, T, ij, S, C),  // layer c = S[·, c, :]
    ...frameTextures(H, W, T, ij, frames),
    ...axes.map((ax, d) => {
      const K = ax.knots; const img = new Float32Array((K + 1) * C);
      for (let c = 0; c < C; c++) {
        img.set(factors[d].subarray(c * K, (c + 1) * K), c * (K + 1));
        img[c * (K + 1) + K] = ax.warp === "periodic" ? factors[d][c * K] : factors[d][c * K + K - 1];
      }
      return { name: `uF${d}`, kind: "2d", width: K + 1, height: C, format: "r32f", linear: true, data: img };
    }),
  ];
  const model = { C, T, axes, factors, S };
  const localValue = (t, wi, wo) => ssfValue(model, t, wi, wo);
  const value = worldValue(texelIndex, frames, localValue);
  return { model: name, H, W, T, C, axes, textures, glsl: glsl(axes, C), texelIndex, value,
    localValue, info: `${C} components, knots ${axes.map((x) => x.knots).join("×")}` };
}
