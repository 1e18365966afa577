// The `microfacet` model (fitting/microfacet.py, docs/material-format.md): one GGX lobe per
// texel, its parameters as RGBA32F atlas textures: uA = diffuse.rgb, roughness;
// uB = F0.rgb, 1 on texels; uC = F90.rgb; uN = the texel normal (the refined one of a
// version-2 package, in the rig frame). The BRDF itself (GLSL and CPU) is brdf.js.

import { microfacetBrdf } from "../brdf.js";
import { atlasImage, atlasIndex } from "./common.js";

export const name = "microfacet";

const GLSL = /* glsl */ `
uniform sampler2D uA, uB, uC, uN;
bool isTexel(ivec2 p) { return texelFetch(uB, p, 0).a >= 0.5; }
vec3 texelValue(ivec2 p, vec3 wi, vec3 wo) {
  vec4 A = texelFetch(uA, p, 0);
  vec3 B = texelFetch(uB, p, 0).rgb, C = texelFetch(uC, p, 0).rgb, n = texelFetch(uN, p, 0).xyz;
  return microfacetBrdf(A.rgb, B, C, A.a, n, wi, wo) * dot(n, wi);
}`;

// A version-2 package's `normal` (each texel's refined normal n' in its own local frame,
// docs/material-format.md) in the rig frame: n'x T + n'y B + n'z N with the texel map's
// tangent T, normal N and B = N × T. The lobe is isotropic, so n' is all it needs.
export function refinedNormals(local, normal, tangent, T) {
  const out = new Float32Array(3 * T);
  for (let t = 0; t < T; t++) {
    const [nx, ny, nz] = [normal[3 * t], normal[3 * t + 1], normal[3 * t + 2]];
    const [tx, ty, tz] = [tangent[3 * t], tangent[3 * t + 1], tangent[3 * t + 2]];
    const [bx, by, bz] = [ny * tz - nz * ty, nz * tx - nx * tz, nx * ty - ny * tx];
    const [u, v, w] = [local[3 * t], local[3 * t + 1], local[3 * t + 2]];
    const x = u * tx + v * bx + w * nx, y = u * ty + v * by + w * ny, z = u * tz + v * bz + w * nz;
    const len = Math.hypot(x, y, z) || 1;
    out[3 * t] = x / len; out[3 * t + 1] = y / len; out[3 * t + 2] = z / len;
  }
  return out;
}

export function build(pkg, texels) {
  const a = pkg.arrays;
  for (const k of ["diffuse", "specular", "edge", "roughness"]) {
    if (!a[k]) throw new Error(`the package has no array ${k}`);
  }
  const T = a.roughness.shape[0];
  const { H, W, texelIndex } = atlasIndex(texels, T);
  const ij = texels.arrays.ij.data;
  const rgb = (arr, t) => [arr[3 * t], arr[3 * t + 1], arr[3 * t + 2]];
  const nrm = a.normal ? refinedNormals(a.normal.data, texels.arrays.normal.data,
    texels.arrays.tangent.data, T) : texels.arrays.normal.data;
  const params = (t) => ({ diffuse: rgb(a.diffuse.data, t), specular: rgb(a.specular.data, t),
    edge: rgb(a.edge.data, t), roughness: a.roughness.data[t] });
  const img = (fill) => ({ kind: "2d", width: W, height: H, format: "rgba32f", linear: false,
    data: atlasImage(H, W, T, ij, fill) });
  const textures = [
    { name: "uA", ...img((t) => [...rgb(a.diffuse.data, t), a.roughness.data[t]]) },
    { name: "uB", ...img((t) => [...rgb(a.specular.data, t), 1]) },
    { name: "uC", ...img((t) => [...rgb(a.edge.data, t), 0]) },
    { name: "uN", ...img((t) => [...rgb(nrm, t), 0]) },
  ];
  const texel = (row, col) => {
    const t = texelIndex(row, col);
    return t < 0 ? null : { index: t, params: params(t), normal: rgb(nrm, t) };
  };
  const value = (row, col, wi, wo) => {
    const tx = texel(row, col);
    if (!tx) return null;
    const n = tx.normal;
    const ci = n[0] * wi[0] + n[1] * wi[1] + n[2] * wi[2];
    return microfacetBrdf(tx.params, n, wi, wo).map((x) => x * ci);
  };
  const residual = pkg.header.arrays.some((e) => e.name.startsWith("residual/"));
  return { model: name, H, W, T, textures, glsl: GLSL, texelIndex, texel, value, params,
    info: residual ? "residual SSF not shown" : "" };
}
