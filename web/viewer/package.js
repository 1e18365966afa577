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

// The header and the data section's start of a package's first bytes (a Uint8Array), or
// null when they do not hold the whole header yet.
export function readLayout(bytes) {
  if (bytes.length < 12) return null;
  const magic = String.fromCharCode(...bytes.subarray(0, 4));
  if (magic !== "MTQM") throw new Error("not a matacq package (bad magic)");
  const view = new DataView(bytes.buffer, bytes.byteOffset, 12);
  const version = view.getUint32(4, true);
  if (version !== 1) throw new Error(`package format version ${version} is not supported`);
  const n = view.getUint32(8, true);
  if (bytes.length < 12 + n) return null;
  const header = JSON.parse(new TextDecoder().decode(bytes.subarray(12, 12 + n)));
  const base = 12 + n + pad(12 + n);
  const end = Math.max(base, ...header.arrays.map((e) => base + e.offset + e.nbytes + pad(e.nbytes)));
  return { header, base, total: end };
}

// {header, arrays: {name: {data: TypedArray, shape: [..], dtype}}} of a package's bytes.
export function readPackage(buffer) {
  const layout = readLayout(new Uint8Array(buffer));
  if (!layout) throw new Error("package truncated inside its header");
  const { header, base } = layout;
  const arrays = {};
  for (const e of header.arrays) {
    arrays[e.name] = { data: typed(buffer, base + e.offset, e.nbytes, e.dtype), shape: e.shape,
      dtype: e.dtype };
  }
  return { header, arrays };
}

// How much of each array a prefix of `received` bytes holds (docs/material-format.md,
// "Prefixes"): `rows` (name → whole rows arrived: entries along its first axis, texels),
// `complete` (every array whole) and `drawable` (the header's `required` arrays whole: a
// renderer can draw the prefix, the missing detail as 0).
export function prefixStatus(layout, received) {
  const { header, base } = layout;
  const rows = {};
  let complete = true;
  const count = (e) => (e.shape.length ? e.shape[0] : 1);
  for (const e of header.arrays) {
    const n = count(e);
    const rowBytes = n ? e.nbytes / n : 0;
    const got = Math.min(Math.max(received - base - e.offset, 0), e.nbytes);
    rows[e.name] = rowBytes ? Math.floor(got / rowBytes) : n;
    if (rows[e.name] !== n) complete = false;
  }
  const byName = Object.fromEntries(header.arrays.map((e) => [e.name, e]));
  // a package from before the header named its required arrays: drawable when whole
  const drawable = header.required ? header.required.every((k) => byName[k] && rows[k] === count(byName[k]))
    : complete;
  return { rows, complete, drawable };
}

// The arrays of a prefix: readPackage's object, each array at full size with the rows that
// arrived whole and zeros after them, plus prefixStatus's fields.
export function readPrefix(buffer, layout, received) {
  const { header, base } = layout;
  const status = prefixStatus(layout, received);
  const arrays = {};
  for (const e of header.arrays) {
    const n = e.shape.length ? e.shape[0] : 1;
    const whole = status.rows[e.name];
    if (whole === n) {
      arrays[e.name] = { data: typed(buffer, base + e.offset, e.nbytes, e.dtype), shape: e.shape, dtype: e.dtype };
    } else {
      const full = typed(new ArrayBuffer(e.nbytes), 0, e.nbytes, e.dtype);
      full.set(typed(buffer, base + e.offset, whole * (e.nbytes / n), e.dtype));
      arrays[e.name] = { data: full, shape: e.shape, dtype: e.dtype };
    }
  }
  return { header, arrays, ...status };
}

// Reads a fetch Response's body as a package, calling onPrefix({received, total, header,
// status, read}) after each chunk once the header is in (status: prefixStatus's object; read():
// readPrefix's, built on demand: it copies the arrays that are not whole); resolves to the
// whole package (readPackage's object). The body is copied once into a buffer of the size the
// header gives (so a gzip-coded response's progress is in identity bytes).
export async function streamPackage(response, onPrefix) {
  if (!response.body || !response.body.getReader) {
    return readPackage(await response.arrayBuffer());
  }
  const reader = response.body.getReader();
  let head = new Uint8Array(0);
  let layout = null;
  let buffer = null;
  let bytes = null;
  let received = 0;
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    if (!layout) {
      const joined = new Uint8Array(head.length + value.length);
      joined.set(head); joined.set(value, head.length);
      head = joined;
      layout = readLayout(head);
      if (!layout) continue;
      buffer = new ArrayBuffer(layout.total);
      bytes = new Uint8Array(buffer);
      if (head.length > layout.total) throw new Error("package longer than its header says");
      bytes.set(head);
      received = head.length;
      head = null;
    } else {
      if (received + value.length > layout.total) throw new Error("package longer than its header says");
      bytes.set(value, received);
      received += value.length;
    }
    if (onPrefix) {
      const r = received;
      await onPrefix({ received: r, total: layout.total, header: layout.header,
        status: prefixStatus(layout, r),
        read: () => readPrefix(buffer, layout, r) });
    }
  }
  if (!layout || received !== layout.total) {
    throw new Error(`package truncated: ${received} of ${layout ? layout.total : "?"} bytes`);
  }
  return readPackage(buffer);
}
