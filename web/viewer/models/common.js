// What every model module shares: the texel map's atlas layout (docs/material-format.md,
// "Texel ↔ UV") and texture descriptions the viewer uploads as they are.
//
// A model module exports `name`, `build(pkg, texels)` and, optionally,
// `prefixInfo(header, rows)` (what a prefix of its package holds, for the progress line:
// ssf.js's "component k of C"), and `build` returns a material:
//   {H, W, T, model, textures, glsl, texelIndex(row, col), value(row, col, wi, wo), info}
// - textures: [{name, kind: "2d" | "array", width, height, layers, format: "rgba32f" | "r32f",
//   data: Float32Array, linear}] bound to the sampler uniforms of the same name;
// - glsl: declares those samplers and defines `bool isTexel(ivec2 p)` and
//   `vec3 texelValue(ivec2 p, vec3 wi, vec3 wo)`: cos θi · ρ at atlas pixel p for unit
//   directions in the rig (world) frame, 0 where either is below the texel's horizon;
//   the viewer's shader (PI and srgbEncode from brdf.js precede it) does the atlas filtering;
// - value(row, col, wi, wo): the same on the CPU (float64), null where (row, col) is no texel.

// Texel index of each atlas pixel (−1: no texel), checking the texel map against the package.
export function atlasIndex(texels, T) {
  const [H, W] = texels.header.meta.resolution;
  const ij = texels.arrays.ij;
  if (ij.shape[0] !== T) throw new Error(`the texel map has ${ij.shape[0]} texels, the material ${T}`);
  const index = new Int32Array(H * W).fill(-1);
  for (let t = 0; t < T; t++) index[ij.data[2 * t] * W + ij.data[2 * t + 1]] = t;
  const texelIndex = (row, col) => (row < 0 || col < 0 || row >= H || col >= W ? -1 : index[row * W + col]);
  return { H, W, index, texelIndex };
}

const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];

// Per-texel frames (rows tangent, bitangent = normal × tangent, normal) from the texel map; a
// map without tangents (older service) gets any tangent ⟂ normal (enough for isotropic models).
export function texelFrames(texels, T) {
  const n = texels.arrays.normal.data;
  const tg = texels.arrays.tangent ? texels.arrays.tangent.data : null;
  const frames = new Float64Array(T * 9);
  for (let t = 0; t < T; t++) {
    const nn = [n[3 * t], n[3 * t + 1], n[3 * t + 2]];
    let tt;
    if (tg) tt = [tg[3 * t], tg[3 * t + 1], tg[3 * t + 2]];
    else {
      const a = Math.abs(nn[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
      const c = cross(a, nn);
      const l = Math.hypot(...c);
      tt = cross(nn, c.map((x) => x / l));
    }
    frames.set([...tt, ...cross(nn, tt), ...nn], 9 * t);
  }
  return { frames, hasTangent: Boolean(tg) };
}

// A world direction in texel t's local frame.
export function toLocal(frames, t, w) {
  const f = frames.subarray(9 * t, 9 * t + 9);
  return [0, 1, 2].map((r) => f[3 * r] * w[0] + f[3 * r + 1] * w[1] + f[3 * r + 2] * w[2]);
}

// value(row, col, wiW, woW) of a model evaluated in each texel's local frame by
// localValue(t, wi, wo): null off the texels, 0 below either direction's horizon.
export function worldValue(texelIndex, frames, localValue) {
  return (row, col, wiW, woW) => {
    const t = texelIndex(row, col);
    if (t < 0) return null;
    const wi = toLocal(frames, t, wiW); const wo = toLocal(frames, t, woW);
    if (wi[2] <= 0 || wo[2] <= 0) return [0, 0, 0];
    return localValue(t, wi, wo);
  };
}

// An H × W RGBA32F atlas image: each texel's 4 values from fill(t) (4 numbers), 0 elsewhere.
export function atlasImage(H, W, T, ij, fill) {
  const img = new Float32Array(H * W * 4);
  for (let t = 0; t < T; t++) img.set(fill(t), (ij[2 * t] * W + ij[2 * t + 1]) * 4);
  return img;
}

// GLSL shared by the models drawn in each texel's local frame (ssf.js, dense.js): declares
// the per-texel coefficient layers `uS` (an RGBA32F atlas array, `coefficientLayers`) and the
// texel frame `uFrameN`, `uFrameT` (`frameTextures`), defines `isTexel` and
// `bool texelLocal(p, wiW, woW, out wi, out wo)`: the world directions in texel p's frame
// (tangent, normal × tangent, normal), false below either direction's horizon (the value
// is then 0, as worldValue's).
export const TEXEL_FRAME_GLSL = /* glsl */ `
precision highp sampler2DArray;
uniform sampler2DArray uS;
uniform sampler2D uFrameN, uFrameT;
bool isTexel(ivec2 p) { return texelFetch(uFrameN, p, 0).a >= 0.5; }
bool texelLocal(ivec2 p, vec3 wiW, vec3 woW, out vec3 wi, out vec3 wo) {
  vec3 n = texelFetch(uFrameN, p, 0).xyz, t = texelFetch(uFrameT, p, 0).xyz, b = cross(n, t);
  wi = vec3(dot(t, wiW), dot(b, wiW), dot(n, wiW));
  wo = vec3(dot(t, woW), dot(b, woW), dot(n, woW));
  return wi.z > 0.0 && wo.z > 0.0;
}
`;

// The `uS` texture of TEXEL_FRAME_GLSL: layer k of the atlas array holds S[t, k, :] (S a
// (T, K, 3) C-order array), alpha 1 on texels.
export function coefficientLayers(H, W, T, ij, S, K) {
  const layers = new Float32Array(K * H * W * 4);
  for (let k = 0; k < K; k++) {
    layers.set(atlasImage(H, W, T, ij, (t) => [S[(t * K + k) * 3], S[(t * K + k) * 3 + 1],
      S[(t * K + k) * 3 + 2], 1]), k * H * W * 4);
  }
  return { name: "uS", kind: "array", width: W, height: H, layers: K, format: "rgba32f", linear: false,
    data: layers };
}

// The `uFrameN`, `uFrameT` textures of TEXEL_FRAME_GLSL from texelFrames' frames (alpha 1 on
// texels: isTexel).
export function frameTextures(H, W, T, ij, frames) {
  const img = (row) => atlasImage(H, W, T, ij, (t) => [...frames.subarray(9 * t + 3 * row, 9 * t + 3 * row + 3), 1]);
  return [
    { name: "uFrameN", kind: "2d", width: W, height: H, format: "rgba32f", linear: false, data: img(2) },
    { name: "uFrameT", kind: "2d", width: W, height: H, format: "rgba32f", linear: false, data: img(0) },
  ];
}
