// Binary little-endian PLY as the registration writes it (acquisition/registration/outputs.py
// write_ply): vertices x y z [nx ny nz], faces "list uchar int vertex_indices" and optionally
// "list uchar float texcoord" (u0 v0 u1 v1 u2 v2, v up). Returns per-corner (unindexed)
// arrays ready for drawArrays: position, normal, uv (Float32Array, 3 corners per triangle).

const SIZES = { char: 1, uchar: 1, int8: 1, uint8: 1, short: 2, ushort: 2, int16: 2, uint16: 2,
  int: 4, uint: 4, int32: 4, uint32: 4, float: 4, float32: 4, double: 8, float64: 8 };

function reader(view, type) {
  switch (type) {
    case "char": case "int8": return (o) => view.getInt8(o);
    case "uchar": case "uint8": return (o) => view.getUint8(o);
    case "short": case "int16": return (o) => view.getInt16(o, true);
    case "ushort": case "uint16": return (o) => view.getUint16(o, true);
    case "int": case "int32": return (o) => view.getInt32(o, true);
    case "uint": case "uint32": return (o) => view.getUint32(o, true);
    case "float": case "float32": return (o) => view.getFloat32(o, true);
    case "double": case "float64": return (o) => view.getFloat64(o, true);
    default: throw new Error(`PLY type ${type} is not supported`);
  }
}

export function parsePly(buffer) {
  const bytes = new Uint8Array(buffer);
  const head = new TextDecoder("ascii").decode(bytes.subarray(0, Math.min(bytes.length, 4096)));
  const end = head.indexOf("end_header\n");
  if (!head.startsWith("ply\n") || end < 0) throw new Error("not a PLY file");
  const lines = head.slice(0, end).split("\n");
  if (!lines.some((l) => l.startsWith("format binary_little_endian"))) {
    throw new Error("only binary little-endian PLY is supported");
  }
  const elements = [];
  for (const l of lines) {
    const w = l.trim().split(/\s+/);
    if (w[0] === "element") elements.push({ name: w[1], count: Number(w[2]), props: [] });
    else if (w[0] === "property" && w[1] === "list") {
      elements.at(-1).props.push({ list: true, countType: w[2], type: w[3], name: w[4] });
    } else if (w[0] === "property") elements.at(-1).props.push({ type: w[1], name: w[2] });
  }
  const view = new DataView(buffer);
  let off = end + "end_header\n".length;
  const out = {};
  for (const el of elements) {
    const cols = Object.fromEntries(el.props.map((p) => [p.name, []]));
    const rd = el.props.map((p) => ({ p, r: reader(view, p.type),
      rc: p.list ? reader(view, p.countType) : null }));
    for (let i = 0; i < el.count; i++) {
      for (const { p, r, rc } of rd) {
        if (p.list) {
          const n = rc(off); off += SIZES[p.countType];
          const v = new Array(n);
          for (let k = 0; k < n; k++) { v[k] = r(off); off += SIZES[p.type]; }
          cols[p.name].push(v);
        } else { cols[p.name].push(r(off)); off += SIZES[p.type]; }
      }
    }
    out[el.name] = { count: el.count, cols };
  }
  const v = out.vertex.cols;
  const f = out.face;
  const faces = f.cols.vertex_indices;
  const tc = f.cols.texcoord;
  const hasN = "nx" in v;
  let tris = 0;
  for (const idx of faces) tris += Math.max(idx.length - 2, 0);
  const position = new Float32Array(tris * 9);
  const normal = new Float32Array(tris * 9);
  const uv = new Float32Array(tris * 6);
  let t = 0;
  faces.forEach((idx, fi) => {
    for (let k = 1; k + 1 < idx.length; k++) {  // fan; registration faces are triangles
      const corners = [0, k, k + 1];
      corners.forEach((c, j) => {
        const vi = idx[c];
        position.set([v.x[vi], v.y[vi], v.z[vi]], (3 * t + j) * 3);
        if (hasN) normal.set([v.nx[vi], v.ny[vi], v.nz[vi]], (3 * t + j) * 3);
        if (tc) uv.set([tc[fi][2 * c], tc[fi][2 * c + 1]], (3 * t + j) * 2);
      });
      t += 1;
    }
  });
  return { position, normal, uv, triangles: tris, hasUV: Boolean(tc), vertices: out.vertex.count };
}
