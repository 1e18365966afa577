// Reader of the matacq package container (docs/material-format.md, storage/package.py):
// b"MTQM" | u32 version | u32 header length | JSON header | pad 16 | arrays, each padded to 16.

const ALIGN = 16;
const pad = (n) => (ALIGN - (n % ALIGN)) % ALIGN;

function halfToFloat(h) {
  const s = (h & 0x8000) ? -1 : 1;
  const e = (h >> 10) & 0x1f;
  const f = h & 0x3ff;
  if (e === 0) return s * 2 ** -14 * (f / 1024);
  if (e === 31) return f ? NaN : s * Infinity;
  return s * 2 ** (e - 15) * (1 + f / 1024);
}

// A typed array (float32 for every float dtype) viewing or copying one array's bytes.
function typed(buffer, offset, nbytes, dtype) {
  const n = (k) => nbytes / k;
  switch (dtype) {
    case "<f4": return new Float32Array(buffer, offset, n(4));
    case "<f8": return Float32Array.from(new Float64Array(buffer, offset, n(8)));
    case "<f2": return Float32Array.from(new Uint16Array(buffer, offset, n(2)), halfToFloat);
    case "<i4": return new Int32Array(buffer, offset, n(4));
    case "<i8": return Int32Array.from(new BigInt64Array(buffer, offset, n(8)), Number);
    case "<u4": return new Uint32Array(buffer, offset, n(4));
    case "|u1": case "<u1": return new Uint8Array(buffer, offset, nbytes);
    default: throw new Error(`package array dtype ${dtype} is not supported`);
  }
}

// {header, arrays: {name: {data: TypedArray, shape: [..], dtype}}} of a package's bytes.
export function readPackage(buffer) {
  const bytes = new Uint8Array(buffer);
  const magic = String.fromCharCode(...bytes.subarray(0, 4));
  if (magic !== "MTQM") throw new Error("not a matacq package (bad magic)");
  const view = new DataView(buffer);
  const version = view.getUint32(4, true);
  if (version !== 1) throw new Error(`package format version ${version} is not supported`);
  const n = view.getUint32(8, true);
  const header = JSON.parse(new TextDecoder().decode(bytes.subarray(12, 12 + n)));
  const base = 12 + n + pad(12 + n);
  const arrays = {};
  for (const e of header.arrays) {
    arrays[e.name] = { data: typed(buffer, base + e.offset, e.nbytes, e.dtype), shape: e.shape,
      dtype: e.dtype };
  }
  return { header, arrays };
}
