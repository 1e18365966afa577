// The material viewer: the registered mesh with its material evaluated per fragment from
// per-texel textures on the mesh's UV atlas (docs/material-format.md). One module per model
// in models/ (picked by the package's model name) gives the textures, the GLSL of the value
// at an atlas pixel and the same evaluation on the CPU; this file does the atlas filtering,
// the camera, the light and the display transform.
// /viewer/{material_id} (token from "#token=…" or the dashboard's localStorage) or
// /viewer/shared/{secret} (the link is the credential). With several drawable fits of the
// same capture, a model switch (#model-switch) loads another in place. Drag: orbit;
// shift+drag or right drag: move the light; wheel: zoom; the slider: exposure (EV).
// A registered shot (compare.js: photo comparison) replaces the orbit camera by its own
// (state.shot: K, cam_from_world, width, height) until the camera is dragged.
// Progressive: the package is streamed (package.js streamPackage) and drawn as soon as the
// arrays its header calls required are in (the per-texel detail that has not arrived drawn
// as 0), redrawn as the rest arrives (#progress, with the model's word on what is arriving:
// its module's prefixInfo(header, rows), e.g. an ssf's "component k of C"), and last from
// the whole package; "?progressive=0"
// fetches it whole first. window.viewer.frames lists the frames drawn while loading
// ({received, total, at}: performance.now()), streamEnd the stream's end ({at}), readyAt
// when the full-detail frame was drawn.
// Click (no drag) on the mesh: the texel inspector (inspector.js) plots that texel's samples
// against the model.
// window.viewer drives it from tests: set({camera, light, exposure}), resize(w, h), renderOnce(), readPixels(), readFloat(), readLinear(), pick(x, y).

import * as BRDF from "./brdf.js";
import { readPackage, streamPackage } from "./package.js";
import { initInspector } from "./inspector.js";
import { parsePly } from "./ply.js";
import { initCompare } from "./compare.js";

const $ = (s) => document.querySelector(s);
const state = {
  camera: { target: [0, 0, 0], distance: 1, yaw: -Math.PI / 2, pitch: 0.6, fovy: 40 },
  light: { position: [0, 0, 1], intensity: [1, 1, 1] },
  exposure: 0,
  fixedSize: false,
  shot: null,  // a registered camera the view is snapped to (compare.js), or null: the orbit
};
window.viewer = { ready: false, error: null, brdf: BRDF, state, frames: [], streamEnd: null };

function setStatus(text, cls = "") {
  const el = $("#status");
  el.textContent = text;
  el.className = cls;
}

// ------------------------------------------------------------------ token and addresses
function tokenFromFragment() {
  const params = new URLSearchParams(location.hash.replace(/^#/, ""));
  const t = params.get("token");
  if (t) {
    localStorage.setItem("matacq-token", t);
    params.delete("token");
    const rest = params.toString();
    history.replaceState(null, "", location.pathname + location.search + (rest ? `#${rest}` : ""));
  }
  return localStorage.getItem("matacq-token") || "";
}

function source() {
  const parts = location.pathname.replace(/\/+$/, "").split("/");
  const i = parts.indexOf("viewer");
  if (parts[i + 1] === "shared") return { shared: true, url: `/v1/shared/${parts[i + 2]}` };
  return { shared: false, url: `/v1/materials/${parts[i + 1]}` };
}

async function fetchOk(url, token, as = "json") {
  const r = await fetch(url, token ? { headers: { Authorization: `Bearer ${token}` } } : {});
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail || detail; } catch { /* not JSON */ }
    throw new Error(`${r.status} ${detail} (${url})`);
  }
  if (as === "response") return r;
  return as === "json" ? r.json() : r.arrayBuffer();
}

// ------------------------------------------------------------------ models
// The modules of the sample models by package model name (service/schemas.py SAMPLE_VIEWERS);
// each exports build(). Every dense model (pca, tucker, cp, cta, kcta, std, the completion
// models …) is drawn from its package's directional part by models/dense.js, whatever its
// name (docs/material-format.md, "Dense models between captured directions").
export const MODELS = {
  microfacet: () => import("./models/microfacet.js"),
  ssf: () => import("./models/ssf.js"),
};
const DENSE = () => import("./models/dense.js");

// The material (models/common.js) of a package and texel map: by the package's model name,
// or, for a dense model, by its directional part (header.meta.directional).
export async function buildMaterial(pkg, texels) {
  const model = pkg.header.model;
  if (MODELS[model]) return (await MODELS[model]()).build(pkg, texels);
  if (pkg.header.meta && pkg.header.meta.directional) return (await DENSE()).build(pkg, texels);
  throw new Error(`the viewer draws ${Object.keys(MODELS).join(", ")} materials and dense models `
    + `with a directional part (header.meta.directional); this ${model} package has none`);
}

// ------------------------------------------------------------------ GL
const VS = `#version 300 es
in vec3 aPos; in vec2 aUV;
uniform mat4 uViewProj;
out vec3 vPos; out vec2 vUV;
void main() { vPos = aPos; vUV = aUV; gl_Position = uViewProj * vec4(aPos, 1.0); }`;

const fragmentShader = (material) => `#version 300 es
precision highp float; precision highp int; precision highp sampler2D;
in vec3 vPos; in vec2 vUV;
uniform ivec2 uSize;  // W, H
uniform vec3 uEye, uLight, uIntensity;
uniform float uExposure;  // 2^EV
uniform int uLinear;  // 1: linear radiance, unclamped, alpha 1 on the mesh (photo comparison)
out vec4 outColor;
${BRDF.GLSL}
${material.glsl}
void main() {
  float W = float(uSize.x), H = float(uSize.y);
  float x = clamp(vUV.x * W - 0.5, -1.0, W), y = clamp((1.0 - vUV.y) * H - 0.5, -1.0, H);
  float x0 = floor(x), y0 = floor(y), fx = x - x0, fy = y - y0;
  vec3 toL = uLight - vPos;
  float d2 = dot(toL, toL);
  vec3 wi = normalize(toL), wo = normalize(uEye - vPos);
  vec3 sum = vec3(0.0); float tot = 0.0;
  for (int k = 0; k < 4; k++) {
    int col = int(x0) + (k & 1), row = int(y0) + (k >> 1);
    float w = ((k & 1) == 1 ? fx : 1.0 - fx) * ((k >> 1) == 1 ? fy : 1.0 - fy);
    if (col < 0 || row < 0 || col >= uSize.x || row >= uSize.y || w <= 0.0) continue;
    ivec2 p = ivec2(col, row);
    if (!isTexel(p)) continue;
    tot += w;
    sum += w * texelValue(p, wi, wo);
  }
  vec3 L = tot > 0.0 ? sum / tot * uIntensity / d2 : vec3(0.0);
  outColor = uLinear == 1 ? vec4(L, 1.0) : vec4(srgbEncode(clamp(L * uExposure, 0.0, 1.0)), 1.0);
}`;

function compile(gl, type, src) {
  const s = gl.createShader(type);
  gl.shaderSource(s, src);
  gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
  return s;
}

// A texture of a model's description (models/common.js): RGBA32F or R32F, 2D or a 2D array,
// NEAREST (atlas images, read with texelFetch) or LINEAR (the angular lookups).
function uploadTexture(gl, d) {
  const t = gl.createTexture();
  const target = d.kind === "array" ? gl.TEXTURE_2D_ARRAY : gl.TEXTURE_2D;
  const [internal, format] = d.format === "r32f" ? [gl.R32F, gl.RED] : [gl.RGBA32F, gl.RGBA];
  gl.bindTexture(target, t);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  if (d.kind === "array") {
    gl.texImage3D(target, 0, internal, d.width, d.height, d.layers, 0, format, gl.FLOAT, d.data);
  } else {
    gl.texImage2D(target, 0, internal, d.width, d.height, 0, format, gl.FLOAT, d.data);
  }
  const filter = d.linear ? gl.LINEAR : gl.NEAREST;
  gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, filter);
  gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, filter);
  gl.texParameteri(target, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
  gl.texParameteri(target, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
  return { texture: t, target, name: d.name };
}

// ------------------------------------------------------------------ camera maths
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const dot3 = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];

export function eyeOf(c) {
  const cp = Math.cos(c.pitch);
  return [c.target[0] + c.distance * cp * Math.cos(c.yaw), c.target[1] + c.distance * cp * Math.sin(c.yaw),
    c.target[2] + c.distance * Math.sin(c.pitch)];
}

// Column-major view-projection of a camera at `eye` looking at `target`, z up, vertical fov.
export function viewProj(eye, target, fovyDeg, aspect, near, far) {
  const f = BRDF.normalize(sub(target, eye));
  const r = BRDF.normalize(cross(f, [0, 0, 1]));
  const u = cross(r, f);
  const view = [r[0], u[0], -f[0], 0, r[1], u[1], -f[1], 0, r[2], u[2], -f[2], 0,
    -dot3(r, eye), -dot3(u, eye), dot3(f, eye), 1];
  const t = 1 / Math.tan((fovyDeg * Math.PI) / 360);
  const proj = [t / aspect, 0, 0, 0, 0, t, 0, 0, 0, 0, (far + near) / (near - far), -1,
    0, 0, (2 * far * near) / (near - far), 0];
  const out = new Array(16).fill(0);
  for (let i = 0; i < 4; i++) for (let j = 0; j < 4; j++) for (let k = 0; k < 4; k++) {
    out[j * 4 + i] += proj[k * 4 + i] * view[j * 4 + k];
  }
  return out;
}

// Column-major view-projection of a registered camera (service/routes/viewer.py, ShotCamera):
// cam_from_world [R | t] (OpenCV axes: x right, y down, z forward) and K in the COLMAP
// convention (pixel corners at integers, so u ∈ [0, W] maps straight onto NDC [−1, 1]):
// x_ndc = 2u/W − 1, y_ndc = 1 − 2v/H, clip w = z_cam. Distortion is not drawn.
export function shotViewProj(shot, near, far) {
  const { K, cam_from_world: P, width: W, height: H } = shot;
  const a = (far + near) / (far - near); const b = (-2 * far * near) / (far - near);
  const rows = [  // clip = M · [R t] · X, M's rows
    [2 * K[0][0] / W, 2 * K[0][1] / W, 2 * K[0][2] / W - 1, 0],
    [0, -2 * K[1][1] / H, 1 - 2 * K[1][2] / H, 0],
    [0, 0, a, b],
    [0, 0, 1, 0]];
  const E = [...P, [0, 0, 0, 1]];
  const out = new Array(16).fill(0);
  for (let i = 0; i < 4; i++) for (let j = 0; j < 4; j++) for (let k = 0; k < 4; k++) {
    out[j * 4 + i] += rows[i][k] * E[k][j];
  }
  return out;
}

// ------------------------------------------------------------------ the viewer
class Viewer {
  constructor(canvas, mesh, material) {
    this.canvas = canvas;
    const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: true });
    if (!gl) throw new Error("this browser has no WebGL2");
    this.gl = gl;
    this.float = Boolean(gl.getExtension("EXT_color_buffer_float"));
    this.floatLinear = Boolean(gl.getExtension("OES_texture_float_linear"));
    this.load(mesh, material);
    const c = state.camera;
    c.target = this.centre;
    c.distance = 2 * this.size;
    this.placeLight(0.3, 0.9, 1.5 * this.size);
  }

  // The mesh and material to draw (the model switch calls it again; camera and light stay).
  load(mesh, material) {
    const gl = this.gl;
    if (material.textures.some((d) => d.linear) && !this.floatLinear) {
      throw new Error("this browser cannot filter float textures (OES_texture_float_linear)");
    }
    const prog = gl.createProgram();
    gl.attachShader(prog, compile(gl, gl.VERTEX_SHADER, VS));
    gl.attachShader(prog, compile(gl, gl.FRAGMENT_SHADER, fragmentShader(material)));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
    this.release();
    this.prog = prog;
    this.loc = Object.fromEntries(["uViewProj", "uSize", "uEye", "uLight", "uIntensity",
      "uExposure", "uLinear", ...material.textures.map((d) => d.name)].map((n) => [n, gl.getUniformLocation(prog, n)]));
    this.vao = gl.createVertexArray();
    gl.bindVertexArray(this.vao);
    this.buffers = [];
    const attr = (name, data, size) => {
      const b = gl.createBuffer();
      this.buffers.push(b);
      gl.bindBuffer(gl.ARRAY_BUFFER, b);
      gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
      const l = gl.getAttribLocation(prog, name);
      gl.enableVertexAttribArray(l);
      gl.vertexAttribPointer(l, size, gl.FLOAT, false, 0, 0);
    };
    attr("aPos", mesh.position, 3);
    attr("aUV", mesh.uv, 2);
    this.count = mesh.triangles * 3;
    this.mesh = mesh;
    this.material = material;
    this.tex = material.textures.map((d) => uploadTexture(gl, d));
    // bounds: where the camera and light start
    const lo = [Infinity, Infinity, Infinity]; const hi = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i < mesh.position.length; i += 3) {
      for (let k = 0; k < 3; k++) {
        lo[k] = Math.min(lo[k], mesh.position[i + k]); hi[k] = Math.max(hi[k], mesh.position[i + k]);
      }
    }
    this.size = Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) || 1;
    this.centre = [0, 1, 2].map((k) => (lo[k] + hi[k]) / 2);
  }

  // Another material of the same shader (a longer prefix of the package): new textures, the
  // program, mesh and camera kept; otherwise load() it.
  update(mesh, material) {
    if (!this.material || material.glsl !== this.material.glsl || mesh !== this.mesh) {
      this.load(mesh, material);
      this.mesh = mesh;
      return;
    }
    const gl = this.gl;
    this.tex.forEach((t) => gl.deleteTexture(t.texture));
    this.material = material;
    this.tex = material.textures.map((d) => uploadTexture(gl, d));
  }

  // Column-major inverse of a 4×4 (the view-projection, to cast rays through pixels).
  static invert(m) {
    const a = (r, c) => m[c * 4 + r];
    const inv = new Array(16);
    const det3 = (r0, r1, r2, c0, c1, c2) => a(r0, c0) * (a(r1, c1) * a(r2, c2) - a(r1, c2) * a(r2, c1))
      - a(r0, c1) * (a(r1, c0) * a(r2, c2) - a(r1, c2) * a(r2, c0)) + a(r0, c2) * (a(r1, c0) * a(r2, c1) - a(r1, c1) * a(r2, c0));
    const others = (k) => [0, 1, 2, 3].filter((x) => x !== k);
    let det = 0;
    for (let r = 0; r < 4; r++) {
      for (let c = 0; c < 4; c++) {
        const [r0, r1, r2] = others(r); const [c0, c1, c2] = others(c);
        const cof = ((r + c) % 2 ? -1 : 1) * det3(r0, r1, r2, c0, c1, c2);
        inv[r * 4 + c] = cof;  // adjugate: transpose of the cofactors, column-major (c, r)
        if (r === 0) det += a(0, c) * cof;
      }
    }
    return inv.map((x) => x / det);
  }

  // The atlas pixel (row, col) of the texel under canvas pixel (x, y) (CSS pixels from the
  // canvas' top left), the nearest texel of the hit's four atlas neighbours; null off the mesh.
  pickTexel(x, y) {
    const rect = this.canvas.getBoundingClientRect();
    const w = this.canvas.width; const h = this.canvas.height;
    const nx = (2 * x) / rect.width - 1; const ny = 1 - (2 * y) / rect.height;
    const inv = Viewer.invert(this.projection(w, h));
    const un = (z) => {
      const v = [0, 1, 2, 3].map((r) => inv[r] * nx + inv[4 + r] * ny + inv[8 + r] * z + inv[12 + r]);
      return [v[0] / v[3], v[1] / v[3], v[2] / v[3]];
    };
    const o = un(-1); const d = BRDF.normalize(sub(un(1), o));
    const P = this.mesh.position; const UV = this.mesh.uv;
    let best = Infinity; let hit = null;
    for (let f = 0; f < this.count / 3; f++) {  // Möller–Trumbore
      const p0 = [P[9 * f], P[9 * f + 1], P[9 * f + 2]];
      const e1 = sub([P[9 * f + 3], P[9 * f + 4], P[9 * f + 5]], p0);
      const e2 = sub([P[9 * f + 6], P[9 * f + 7], P[9 * f + 8]], p0);
      const q = cross(d, e2); const det = dot3(e1, q);
      if (Math.abs(det) < 1e-18) continue;
      const s = sub(o, p0); const u = dot3(s, q) / det;
      if (u < 0 || u > 1) continue;
      const r = cross(s, e1); const v = dot3(d, r) / det;
      if (v < 0 || u + v > 1) continue;
      const t = dot3(e2, r) / det;
      if (t > 0 && t < best) {
        best = t;
        hit = [0, 1].map((k) => (1 - u - v) * UV[6 * f + k] + u * UV[6 * f + 2 + k] + v * UV[6 * f + 4 + k]);
      }
    }
    if (!hit) return null;
    const m = this.material;
    const ax = hit[0] * m.W - 0.5; const ay = (1 - hit[1]) * m.H - 0.5;  // the shader's atlas position
    const cands = [[Math.floor(ay), Math.floor(ax)], [Math.floor(ay), Math.floor(ax) + 1],
      [Math.floor(ay) + 1, Math.floor(ax)], [Math.floor(ay) + 1, Math.floor(ax) + 1]]
      .map(([row, col]) => ({ row, col, d: Math.hypot(row - ay, col - ax), t: m.texelIndex(row, col) }))
      .filter((c) => c.t >= 0).sort((p, q) => p.d - q.d);
    return cands.length ? { row: cands[0].row, col: cands[0].col, texel: cands[0].t, uv: hit } : null;
  }

  release() {
    const gl = this.gl;
    if (!this.prog) return;
    gl.deleteProgram(this.prog);
    gl.deleteVertexArray(this.vao);
    this.buffers.forEach((b) => gl.deleteBuffer(b));
    this.tex.forEach((t) => gl.deleteTexture(t.texture));
  }

  placeLight(azimuth, elevation, distance) {
    const t = state.camera.target;
    const cp = Math.cos(elevation);
    state.light.position = [t[0] + distance * cp * Math.cos(azimuth), t[1] + distance * cp * Math.sin(azimuth),
      t[2] + distance * Math.sin(elevation)];
    state.light.intensity = [distance * distance, distance * distance, distance * distance];
  }

  lightAngles() {
    const d = sub(state.light.position, state.camera.target);
    const r = Math.hypot(...d) || 1;
    return { azimuth: Math.atan2(d[1], d[0]), elevation: Math.asin(d[2] / r), distance: r };
  }

  eye() { return state.shot ? state.shot.eye : eyeOf(state.camera); }

  // near, far and the view-projection of the current camera (the orbit or a snapped shot)
  projection(w, h, far) {
    const c = state.camera;
    const eye = this.eye();
    const dist = state.shot ? Math.hypot(...sub(this.centre, eye)) : c.distance;
    const near = Math.max(dist - 2 * this.size, dist * 1e-3, 1e-4);
    const f = far ?? dist + 4 * this.size;
    return state.shot ? shotViewProj(state.shot, near, f) : viewProj(eye, c.target, c.fovy, w / h, near, f);
  }

  draw(framebuffer = null, w = this.canvas.width, h = this.canvas.height, linear = false) {
    const gl = this.gl;
    gl.bindFramebuffer(gl.FRAMEBUFFER, framebuffer);
    gl.viewport(0, 0, w, h);
    if (linear) gl.clearColor(0, 0, 0, 0); else gl.clearColor(0.12, 0.12, 0.13, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    gl.useProgram(this.prog);
    const eye = this.eye();
    gl.uniformMatrix4fv(this.loc.uViewProj, false, this.projection(w, h));
    gl.uniform1i(this.loc.uLinear, linear ? 1 : 0);
    this.tex.forEach((t, i) => {
      gl.activeTexture(gl.TEXTURE0 + i);
      gl.bindTexture(t.target, t.texture);
      gl.uniform1i(this.loc[t.name], i);
    });
    gl.uniform2i(this.loc.uSize, this.material.W, this.material.H);
    gl.uniform3fv(this.loc.uEye, eye);
    gl.uniform3fv(this.loc.uLight, state.light.position);
    gl.uniform3fv(this.loc.uIntensity, state.light.intensity);
    gl.uniform1f(this.loc.uExposure, 2 ** state.exposure);
    gl.bindVertexArray(this.vao);
    gl.drawArrays(gl.TRIANGLES, 0, this.count);
    if (framebuffer === null) this.markLight(this.projection(w, h, 1));
  }

  // The light's marker (an HTML dot over the canvas) where the light projects; hidden behind
  // the camera.
  markLight(vp) {
    const dot = $("#light-dot");
    if (!dot) return;
    const p = state.light.position;
    const clip = [0, 1, 3].map((r) => vp[r] * p[0] + vp[4 + r] * p[1] + vp[8 + r] * p[2] + vp[12 + r]);
    if (clip[2] <= 0) { dot.hidden = true; return; }
    const rect = this.canvas.getBoundingClientRect();
    dot.hidden = false;
    dot.style.left = `${rect.left + ((clip[0] / clip[2] + 1) / 2) * rect.width}px`;
    dot.style.top = `${rect.top + ((1 - clip[1] / clip[2]) / 2) * rect.height}px`;
  }

  // The displayed values (sRGB-encoded, before 8-bit quantisation) of a float render target
  // of the canvas' size, rows top to bottom (RGBA, float).
  readFloat(linear = false) {
    const gl = this.gl;
    if (!this.float) throw new Error("no EXT_color_buffer_float: float read-back unavailable");
    const w = this.canvas.width; const h = this.canvas.height;
    const fb = gl.createFramebuffer();
    const tex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, tex);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, w, h, 0, gl.RGBA, gl.FLOAT, null);
    const depth = gl.createRenderbuffer();
    gl.bindRenderbuffer(gl.RENDERBUFFER, depth);
    gl.renderbufferStorage(gl.RENDERBUFFER, gl.DEPTH_COMPONENT24, w, h);
    gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
    gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.RENDERBUFFER, depth);
    this.draw(fb, w, h, linear);
    const px = new Float32Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.FLOAT, px);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.deleteFramebuffer(fb); gl.deleteTexture(tex); gl.deleteRenderbuffer(depth);
    return flipRows(px, w, h);
  }

  readPixels() {
    const gl = this.gl;
    const w = this.canvas.width; const h = this.canvas.height;
    const px = new Uint8Array(w * h * 4);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
    return flipRows(px, w, h);
  }
}

function flipRows(px, w, h) {
  const out = new px.constructor(px.length);
  const row = w * 4;
  for (let y = 0; y < h; y++) out.set(px.subarray((h - 1 - y) * row, (h - y) * row), y * row);
  return out;
}

// ------------------------------------------------------------------ page
function fitCanvas(canvas) {
  if (state.fixedSize) return;
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
  const h = Math.max(1, Math.round(canvas.clientHeight * dpr));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
}

function controls(v) {
  const canvas = v.canvas;
  let frame = 0;
  const redraw = () => {
    if (frame) return;
    frame = requestAnimationFrame(() => { frame = 0; fitCanvas(canvas); v.draw(); info(v); });
  };
  let drag = null;
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, x0: e.clientX, y0: e.clientY, light: e.shiftKey || e.button === 2 };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointerup", (e) => {
    const click = drag && !drag.light && e.button === 0
      && Math.hypot(e.clientX - drag.x0, e.clientY - drag.y0) < 3;
    drag = null;
    if (click && window.viewer.inspect) {
      const rect = canvas.getBoundingClientRect();
      window.viewer.inspect(e.clientX - rect.left, e.clientY - rect.top);
    }
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dx = (e.clientX - drag.x) * 0.01; const dy = (e.clientY - drag.y) * 0.01;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.light) {
      const a = v.lightAngles();
      v.placeLight(a.azimuth - dx, Math.min(Math.max(a.elevation + dy, -1.55), 1.55), a.distance);
    } else {
      if (state.shot) window.viewer.leaveShot?.();
      const c = state.camera;
      c.yaw -= dx;
      c.pitch = Math.min(Math.max(c.pitch + dy, -1.55), 1.55);
    }
    redraw();
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    state.camera.distance *= Math.exp(e.deltaY * 0.001);
    redraw();
  }, { passive: false });
  $("#exposure").addEventListener("input", (e) => { state.exposure = Number(e.target.value); redraw(); });
  window.addEventListener("resize", redraw);
  return redraw;
}

function info(v) {
  const l = state.light.position.map((x) => x.toFixed(3)).join(", ");
  $("#exposure-value").textContent = `${state.exposure >= 0 ? "+" : ""}${state.exposure.toFixed(1)} EV`;
  $("#light").textContent = `light at (${l})`;
}

// What the model's module says a prefix holds (its prefixInfo(header, rows), "" without one).
async function prefixInfo(header, status) {
  const load = MODELS[header.model];
  if (!load) return "";
  const mod = await load();
  return mod.prefixInfo ? mod.prefixInfo(header, status.rows) : "";
}

// Package, texel map and mesh of a material record: {pkg, material, mesh}. With `progress`
// ({show(received, total, info), wants(), frame(material, mesh, received, total)}) the package is
// streamed after the texel map and mesh (a prefix is drawn on them: fetched alongside, they
// would share the link and hold the first frame back): show after every chunk; once the
// prefix is drawable and wants() says a frame is due, frame with the prefix's material.
async function loadMaterial(mat, token, progress = null) {
  if (progress) {
    const [texBuf, plyBuf] = await Promise.all([fetchOk(mat.texels_url, token, "bytes"),
      fetchOk(mat.mesh_url, token, "bytes")]);
    const texels = readPackage(texBuf);
    const mesh = parsePly(plyBuf);
    if (!mesh.hasUV) throw new Error("the registered mesh has no UVs: nothing maps it to texels");
    const response = await fetchOk(mat.package_url, token, "response");
    const pkg = await streamPackage(response, async ({ received, total, header, status, read }) => {
      progress.show(received, total, await prefixInfo(header, status));
      if (status.drawable && !status.complete && progress.wants()) {
        progress.frame(await buildMaterial(read(), texels), mesh, received, total);
      }
    });
    window.viewer.streamEnd = { at: performance.now() };
    return { pkg, material: await buildMaterial(pkg, texels), mesh };
  }
  const [pkgBuf, texBuf, plyBuf] = await Promise.all([fetchOk(mat.package_url, token, "bytes"),
    fetchOk(mat.texels_url, token, "bytes"), fetchOk(mat.mesh_url, token, "bytes")]);
  const pkg = readPackage(pkgBuf);
  const material = await buildMaterial(pkg, readPackage(texBuf));
  const mesh = parsePly(plyBuf);
  if (!mesh.hasUV) throw new Error("the registered mesh has no UVs: nothing maps it to texels");
  return { pkg, material, mesh };
}

// The package's download progress: the bar and its title (bytes of the package's identity
// body, whatever the transfer's coding).
function showProgress(bar, received, total, info = "") {
  if (!bar) return;
  bar.hidden = received >= total;
  bar.max = total; bar.value = received;
  const kb = (x) => (x / 1024).toFixed(x < 10240 ? 1 : 0);
  bar.title = `package ${kb(received)} / ${kb(total)} KiB`;
  const label = $("#progress-text");
  if (label) {
    label.hidden = bar.hidden;
    label.textContent = `${Math.round((100 * received) / total)} % of ${kb(total)} KiB`
      + (info ? ` · ${info}` : "");
  }
}

function showTitle(pkg, material, mesh) {
  $("#title").textContent = `${pkg.header.model} · ${material.T} texels · ${mesh.triangles} triangles`
    + (material.info ? ` · ${material.info}` : "");
}

// The model switch: the other materials the viewer can draw that were fitted to the same
// capture (GET /v1/materials?capture_id=…), newest first; choosing one loads it in place
// (camera, light and exposure stay) and puts its id in the address.
async function modelSwitch(mat, token, onPick) {
  const sel = $("#model-switch");
  if (!mat.capture_id || !sel) return [];
  const list = await fetchOk(`/v1/materials?capture_id=${encodeURIComponent(mat.capture_id)}&limit=100`,
    token);
  const items = list.items.filter((m) => m.viewer_url);  // what the service says it draws
  if (!items.some((m) => m.id === mat.id)) items.unshift(mat);
  if (items.length < 2) return items;
  sel.replaceChildren(...items.map((m) => {
    const o = document.createElement("option");
    o.value = m.id;
    o.textContent = `${m.model}${m.created_at ? ` · ${m.created_at.slice(0, 16).replace("T", " ")}` : ""}`;
    o.selected = m.id === mat.id;
    return o;
  }));
  sel.hidden = false;
  sel.addEventListener("change", () => onPick(items.find((m) => m.id === sel.value)));
  return items;
}

async function main() {
  const src = source();
  const token = src.shared ? "" : tokenFromFragment();
  setStatus("loading…");
  const mat = await fetchOk(src.url, token);
  const canvas = $("#view");
  const progressive = new URLSearchParams(location.search).get("progressive") !== "0";
  let v = null;
  let last = -Infinity;
  const bar = $("#progress");
  // a frame of a prefix: the first once drawable and the package has been arriving for
  // 50 ms (on a fast link it is whole by then, and an early frame would only delay the full
  // one), then at most every 100 ms (each rebuilds the textures; the stream waits meanwhile)
  let started = null;
  const progress = {
    show: (received, total, info) => {
      started ??= performance.now();
      showProgress(bar, received, total, info);
    },
    wants: () => performance.now() - (v ? last : started) >= (v ? 100 : 50),
    frame(material, mesh, received, total) {
      if (!v) {
        fitCanvas(canvas);
        v = new Viewer(canvas, mesh, material);
      } else v.update(mesh, material);
      v.draw();
      last = performance.now();
      window.viewer.frames.push({ received, total, at: last });
      setStatus(`loading… ${Math.round((100 * received) / total)} %`);
    },
  };
  const { pkg, material, mesh } = await loadMaterial(mat, token, progressive ? progress : null);
  showProgress(bar, 1, 1);
  if (!v) {
    fitCanvas(canvas);
    v = new Viewer(canvas, mesh, material);
  } else v.update(mesh, material);
  const redraw = controls(v);
  showTitle(pkg, material, mesh);
  Object.assign(window.viewer, {
    material: mat, atlas: material, mesh, eye: () => v.eye(),
    // the CPU evaluation of the same model: value at atlas pixel (row, col), world directions
    value: (row, col, wi, wo) => window.viewer.atlas.value(row, col, wi, wo),
    shade: (pos, u, vv, eye, light) => BRDF.shade(window.viewer.atlas, pos, u, vv, eye, light),
    set({ camera, light, exposure } = {}) {
      if (camera) {
        if (camera.eye) {  // an eye and a target: the orbit that puts the camera there
          const t = camera.target || state.camera.target;
          const d = sub(camera.eye, t);
          const r = Math.hypot(...d);
          Object.assign(state.camera, { target: t, distance: r, yaw: Math.atan2(d[1], d[0]),
            pitch: Math.asin(d[2] / r) });
        }
        if (camera.fovy) state.camera.fovy = camera.fovy;
      }
      if (light) Object.assign(state.light, light);
      if (exposure !== undefined) { state.exposure = exposure; $("#exposure").value = exposure; }
      info(v);
    },
    resize(w, h) { state.fixedSize = true; canvas.width = w; canvas.height = h; },
    renderOnce() { v.draw(); info(v); },
    readPixels: () => Array.from(v.readPixels()),
    readFloat: () => Array.from(v.readFloat()),
    // linear radiance (RGB) and coverage (A: 1 on the mesh) of the current camera, rows top
    // to bottom, at the canvas' size: what the photo comparison compares
    readLinear: () => v.readFloat(true),
    // the texel under canvas pixel (x, y) (CSS pixels): {row, col, texel, uv} or null
    pick: (x, y) => v.pickTexel(x, y),
    redraw,
    choices: [],
  });
  const pick = async (other) => {
    window.viewer.ready = false;
    setStatus(`loading ${other.model}…`);
    try {
      const next = await loadMaterial(other, token);
      v.load(next.mesh, next.material);
      Object.assign(window.viewer, { material: other, atlas: next.material, mesh: next.mesh });
      showTitle(next.pkg, next.material, next.mesh);
      history.replaceState(null, "", `/viewer/${other.id}${location.hash}`);
      v.draw();
      info(v);
      setStatus("ready", "ok");
      window.viewer.ready = true;
    } catch (e) {
      window.viewer.error = String(e.message || e);
      setStatus(window.viewer.error, "error");
    }
  };
  if (!src.shared) {  // a share link is one material: no listing of the capture's others
    const items = await modelSwitch(mat, token, pick).catch(() => []);  // then no switch
    window.viewer.choices = items.map((m) => ({ id: m.id, model: m.model }));
  }
  initInspector({ viewer: v, api: window.viewer, base: src.url, token, fetchOk });
  await initCompare({ viewer: v, state, api: window.viewer, base: src.url, token, fetchOk,
    canvas, redraw: () => { v.draw(); info(v); } }).catch((e) => {
    window.viewer.compareError = String(e.message || e);  // no comparison: the viewer still draws
  });
  v.draw();
  info(v);
  setStatus("ready", "ok");
  window.viewer.readyAt = performance.now();  // the full-detail frame is drawn
  window.viewer.ready = true;
}

main().catch((e) => {
  window.viewer.error = String(e.message || e);
  setStatus(window.viewer.error, "error");
});
