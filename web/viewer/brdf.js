// The microfacet BRDF of fitting/microfacet.py (docs/material-format.md): one GGX lobe per
// texel, height-correlated Smith G2, Schlick Fresnel with free F0 (specular) and F90 (edge),
// α = roughness². The same formula twice: GLSL for the fragment shader, and a float64 CPU
// evaluation (for tests and for anyone checking a pixel), plus the atlas lookup and the
// display transform both share.

export const GLSL = /* glsl */ `
const float PI = 3.141592653589793;

// ρ (1/sr) per channel at unit directions in any frame whose normal is n.
vec3 microfacetBrdf(vec3 a, vec3 b, vec3 c, float r, vec3 n, vec3 wi, vec3 wo) {
  float ci = dot(n, wi);
  float co = dot(n, wo);
  if (ci <= 0.0 || co <= 0.0) return vec3(0.0);
  vec3 h = normalize(wi + wo);
  float ch = clamp(dot(n, h), 0.0, 1.0);
  float alpha = r * r;
  float a2 = alpha * alpha;
  float den = ch * ch * (a2 - 1.0) + 1.0;
  float D = a2 / (PI * den * den);
  float ti = max(1.0 - ci * ci, 0.0) / (ci * ci);
  float to = max(1.0 - co * co, 0.0) / (co * co);
  float G = 1.0 / (0.5 * sqrt(1.0 + a2 * ti) + 0.5 * sqrt(1.0 + a2 * to));
  float spec = D * G / (4.0 * ci * co);
  float d = 1.0 - clamp(dot(wi, h), 0.0, 1.0);
  float s = d * d * d * d * d;
  return a / PI + spec * (b * (1.0 - s) + c * s);
}

float srgbEncode1(float x) {
  return x <= 0.0031308 ? 12.92 * x : 1.055 * pow(x, 1.0 / 2.4) - 0.055;
}
vec3 srgbEncode(vec3 x) {
  return vec3(srgbEncode1(x.r), srgbEncode1(x.g), srgbEncode1(x.b));
}
`;

const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const clamp = (x, lo, hi) => Math.min(Math.max(x, lo), hi);
export function normalize(v) {
  const l = Math.hypot(v[0], v[1], v[2]) || 1e-30;
  return [v[0] / l, v[1] / l, v[2] / l];
}

// ρ per channel: p = {diffuse: [3], specular: [3], edge: [3], roughness}, unit n, wi, wo.
export function microfacetBrdf(p, n, wi, wo) {
  const ci = dot(n, wi);
  const co = dot(n, wo);
  if (ci <= 0 || co <= 0) return [0, 0, 0];
  const h = normalize([wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]]);
  const ch = clamp(dot(n, h), 0, 1);
  const alpha = p.roughness * p.roughness;
  const a2 = alpha * alpha;
  const den = ch * ch * (a2 - 1) + 1;
  const D = a2 / (Math.PI * den * den);
  const ti = Math.max(1 - ci * ci, 0) / (ci * ci);
  const to = Math.max(1 - co * co, 0) / (co * co);
  const G = 1 / (0.5 * Math.sqrt(1 + a2 * ti) + 0.5 * Math.sqrt(1 + a2 * to));
  const spec = D * G / (4 * ci * co);
  const d = 1 - clamp(dot(wi, h), 0, 1);
  const s = d ** 5;
  return [0, 1, 2].map((k) => p.diffuse[k] / Math.PI + spec * (p.specular[k] * (1 - s) + p.edge[k] * s));
}

export const srgbEncode1 = (x) => (x <= 0.0031308 ? 12.92 * x : 1.055 * x ** (1 / 2.4) - 0.055);
// What the screen shows for radiance L (RGB) at exposure 2^ev.
export const display = (L, ev) => L.map((x) => srgbEncode1(clamp(x * 2 ** ev, 0, 1)));

// Bilinear atlas taps at (u, v) (v up) of an H × W atlas: [{row, col, w}] (4 of them, before
// dropping the ones that are no texel), as acquisition.relight.Surface.texel_taps.
export function atlasTaps(u, v, H, W) {
  const x = clamp(u * W - 0.5, -1, W);
  const y = clamp((1 - v) * H - 0.5, -1, H);
  const x0 = Math.floor(x);
  const y0 = Math.floor(y);
  const fx = x - x0;
  const fy = y - y0;
  return [
    { row: y0, col: x0, w: (1 - fx) * (1 - fy) }, { row: y0, col: x0 + 1, w: fx * (1 - fy) },
    { row: y0 + 1, col: x0, w: (1 - fx) * fy }, { row: y0 + 1, col: x0 + 1, w: fx * fy },
  ];
}

// Radiance (RGB) at surface point `pos` with atlas coordinates (u, v), seen from `eye`, under a
// point light {position, intensity}; `material.value(row, col, wi, wo)` (models/common.js) is
// cos θi · ρ of the texel at (row, col) for world directions, or null where it is no texel.
export function shade(material, pos, u, v, eye, light) {
  const taps = atlasTaps(u, v, material.H, material.W);
  const toL = [0, 1, 2].map((k) => light.position[k] - pos[k]);
  const d2 = dot(toL, toL);
  const wi = normalize(toL);
  const wo = normalize([0, 1, 2].map((k) => eye[k] - pos[k]));
  const out = [0, 0, 0];
  let tot = 0;
  for (const t of taps) {
    if (t.w <= 0) continue;
    const val = material.value(t.row, t.col, wi, wo);
    if (!val) continue;
    tot += t.w;
    for (let k = 0; k < 3; k++) out[k] += t.w * val[k];
  }
  if (tot <= 0) return [0, 0, 0];
  return out.map((x, k) => (x / tot) * light.intensity[k] / d2);
}
