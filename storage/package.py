"""The material package: what the viewer downloads (ALGORITHMS.md §5).

Layout, all little-endian::

    b"MTQM" | u32 format version | u32 header length | header (UTF-8 JSON) | pad to 16
    | array 0 | pad to 16 | array 1 | …

The header names the model, its JSON-able parameters, the colour space, and
for every array its dtype (``<f2``, ``<f4``, ``<i4`` …), shape and byte
offset from the start of the data section. Arrays are written coarse first
(:func:`coarse_to_fine`: a model's small angular tables and the arrays it cannot draw
without, then the per-texel detail), so a viewer can draw a first frame from a prefix of
the download and refine it as the rest arrives (docs/material-format.md, "Prefixes").

Versions (docs/material-format.md, "Format versions"): the writer writes ``VERSION``;
readers dispatch on the u32 after the magic through ``READERS`` (version → header reader),
so a package written by an older version stays readable after a bump. A new version adds
its reader to the table and keeps the old ones.
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Callable, Mapping, Sequence
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

MAGIC = b"MTQM"
VERSION = 1
ALIGN = 16
FLOAT_DTYPES = {"float16": "<f2", "float32": "<f4"}


class PackageError(ValueError):
    pass


def _pad(n: int) -> int:
    return (-n) % ALIGN


#: Per model, the arrays a prefix must hold before anything can be drawn, in file order
#: (docs/material-format.md, "Prefixes"); the model's other arrays follow in the order
#: :data:`DETAIL` gives, then any remaining ones in the model's order. A name ending in ``*``
#: is a prefix of names (``factor_*``: every factor, in the model's order). A model without
#: an entry here whose package carries a directional part (every dense model's:
#: :data:`DIRECTIONAL_REQUIRED`) is ordered by that part.
REQUIRED: dict[str, tuple[str, ...]] = {
    "microfacet": ("roughness",),
    "ssf": ("knots_*", "factor_*"),
}
#: Per model, its per-texel detail arrays, coarse to fine: what a prefix adds, array by array.
DETAIL: dict[str, tuple[str, ...]] = {
    "microfacet": ("diffuse", "specular", "edge"),
    # component by component (ssf arrays v2: a prefix holds the first components of every
    # texel), or v1's one texel-major array when rewriting an old model's arrays
    "ssf": ("coefficients/*", "coefficients"),
}
#: The directional part (``fitting/tensor/directional.py``, what the viewer draws of any dense
#: model, whatever its name): its angular table is required, its per-texel coefficients the
#: detail; the model's own indexed arrays follow (a reader of those waits for the whole
#: package). One rule for every dense model, so this module keeps no list of their names.
DIRECTIONAL_REQUIRED: tuple[str, ...] = ("directional/table",)
DIRECTIONAL_DETAIL: tuple[str, ...] = ("directional/coefficients",)


def _patterns(model: str, names: Sequence[str]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(required, detail) name patterns of a ``model`` package holding ``names``."""
    if model in REQUIRED:
        return REQUIRED[model], DETAIL.get(model, ())
    if all(n in names for n in DIRECTIONAL_REQUIRED):
        return DIRECTIONAL_REQUIRED, DIRECTIONAL_DETAIL
    return (), ()


def _matches(name: str, pat: str) -> bool:
    return name.startswith(pat[:-1]) if pat.endswith("*") else name == pat


def coarse_to_fine(model: str, names: Sequence[str]) -> list[str]:
    """``names`` in the order a package of ``model`` writes them: the required arrays, the
    detail arrays, then the rest (e.g. a microfacet's ``residual/…``, a dense model's own
    arrays) as given. Models without an entry and without a directional part keep the
    given order."""
    rest = list(names)
    out: list[str] = []
    required, detail = _patterns(model, names)
    for pat in (*required, *detail):
        hit = [n for n in rest if _matches(n, pat)]
        out += hit
        rest = [n for n in rest if n not in hit]
    return out + rest


def required_arrays(model: str, names: Sequence[str]) -> list[str]:
    """Of ``names``, those a prefix of a ``model`` package must hold to be drawn, in file
    order (the header's ``required``)."""
    pats = _patterns(model, names)[0]
    return [n for n in names if any(_matches(n, p) for p in pats)]


def write_package(
    out: BinaryIO,
    *,
    model: str,
    arrays: Mapping[str, NDArray[Any]],
    meta: Mapping[str, Any] | None = None,
    order: Sequence[str] | None = None,
    float_dtype: str = "float32",
    colour_space: str = "linear-srgb",
) -> int:
    """Write a package; returns its size in bytes. Floats are stored as ``float_dtype``.
    Arrays go in ``order`` when given (the rest after it, sorted), else coarse to fine
    (:func:`coarse_to_fine`)."""
    if float_dtype not in FLOAT_DTYPES:
        raise PackageError(f"float_dtype must be one of {sorted(FLOAT_DTYPES)}")
    if order is None:
        names = coarse_to_fine(model, list(arrays))
    else:
        names = list(order)
        names += sorted(set(arrays) - set(names))
    entries, blobs, offset = [], [], 0
    for name in names:
        a = np.asarray(arrays[name])
        if a.dtype.kind == "f":
            a = a.astype(FLOAT_DTYPES[float_dtype])
        elif a.dtype.kind in "iu":
            a = a.astype(a.dtype.newbyteorder("<"))
        elif a.dtype.kind == "b":
            a = a.astype("u1")
        else:
            raise PackageError(f"array {name!r} has unsupported dtype {a.dtype}")
        raw = np.ascontiguousarray(a).tobytes()
        entries.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape),
                        "offset": offset, "nbytes": len(raw)})
        blobs.append(raw)
        offset += len(raw) + _pad(len(raw))
    header = json.dumps({"format": "matacq.material", "format_version": VERSION, "model": model,
                         "colour_space": colour_space, "meta": dict(meta or {}),
                         "required": required_arrays(model, names),
                         "arrays": entries}, separators=(",", ":"), allow_nan=False).encode()
    head = MAGIC + struct.pack("<II", VERSION, len(header)) + header
    out.write(head + b"\0" * _pad(len(head)))
    total = len(head) + _pad(len(head))
    for raw in blobs:
        out.write(raw + b"\0" * _pad(len(raw)))
        total += len(raw) + _pad(len(raw))
    return total


def package_bytes(**kw: Any) -> bytes:
    buf = io.BytesIO()
    write_package(buf, **kw)
    return buf.getvalue()


HeaderReader = Callable[[memoryview], tuple[dict[str, Any], int]]


def _read_header_v1(mv: memoryview) -> tuple[dict[str, Any], int]:
    """Version 1: u32 header length, UTF-8 JSON header, data section at the next multiple
    of 16; array offsets relative to the data section."""
    if len(mv) < 12:
        raise PackageError("package truncated before its header length")
    (n,) = struct.unpack("<I", mv[8:12])
    if len(mv) < 12 + n:
        raise PackageError("package truncated inside its header")
    try:
        header = json.loads(bytes(mv[12: 12 + n]))
    except ValueError as exc:
        raise PackageError(f"package header is not JSON: {exc}") from None
    start = 12 + n
    return header, start + _pad(start)


#: Header readers by format version. Each returns ``(header, data start)`` with the header
#: in the current shape (a reader of an old version converts), so ``read_package`` and the
#: callers need not know the version.
READERS: dict[int, HeaderReader] = {1: _read_header_v1}


def format_version(data: bytes | memoryview) -> int:
    """The format version of a package (the u32 after the magic)."""
    mv = memoryview(data)
    if len(mv) < 8 or bytes(mv[:4]) != MAGIC:
        raise PackageError("not a matacq material package")
    return int(struct.unpack("<I", mv[4:8])[0])


def read_header(data: bytes | memoryview) -> tuple[dict[str, Any], int]:
    """The header and the offset of the data section, by the reader of the package's
    format version."""
    version = format_version(data)
    reader = READERS.get(version)
    if reader is None:
        raise PackageError(f"package format version {version} is not supported (this reader "
                           f"knows {sorted(READERS)})")
    return reader(memoryview(data))


def read_package(data: bytes | memoryview) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
    header, base = read_header(data)
    mv = memoryview(data)
    arrays = {}
    for e in header["arrays"]:
        lo = base + e["offset"]
        arrays[e["name"]] = np.frombuffer(mv[lo: lo + e["nbytes"]], dtype=e["dtype"]).reshape(e["shape"])
    return header, arrays


def split_model_arrays(d: Mapping[str, Any]) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """Split a model's ``to_arrays()`` dict into arrays and JSON-able metadata."""
    arrays: dict[str, NDArray[Any]] = {}
    meta: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, np.ndarray) and v.ndim > 0:
            arrays[k] = v
        elif isinstance(v, np.ndarray | np.generic):
            meta[k] = v.item()
        else:
            meta[k] = v
    return arrays, meta
