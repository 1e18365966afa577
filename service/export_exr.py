"""A material's factor textures baked into its UV atlas: a zip of one multi-channel
OpenEXR per per-texel array of the package, the glTF lobe's maps (``ggx.exr``), the texel
index (``index.exr``) and a JSON sidecar (``material.json``) naming every file's channels
(docs/material-format.md, "EXR export"); written with the OpenEXR bindings the ingest
reads EXR with (``acquisition/imageio.py``).

FLOAT (32-bit) channels, H × W of the texel map's atlas (row 0 at the top, as
``texel/ij``), ZIP-compressed, linear. Pixels that are no texel hold the nearest texel's
values (so filtering at chart edges does not blend in zeros); ``index.exr`` tells them
apart. Each EXR's header attribute ``matacq`` is JSON naming its channels and conventions.
"""

from __future__ import annotations

import io
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from acquisition.texels import TexelMap


def _nearest_fill(texels: TexelMap) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """For every atlas pixel the (row, column) of the nearest texel pixel."""
    from scipy.ndimage import distance_transform_edt

    h, w = texels.resolution
    empty = np.ones((h, w), dtype=bool)
    empty[texels.ij[:, 0], texels.ij[:, 1]] = False
    if not empty.any() or empty.all():
        rows, cols = np.indices((h, w))
        return rows, cols
    _, (ri, ci) = distance_transform_edt(empty, return_indices=True)
    return ri, ci


def _channel_names(shape: tuple[int, ...]) -> list[str]:
    """Channel names of a per-texel array's trailing shape: RGB, a scalar, else numbered."""
    if shape == ():
        return ["Y"]
    if shape == (3,):
        return ["R", "G", "B"]
    if len(shape) == 2 and shape[1] == 3:  # (components, RGB): c0.R … (one layer each)
        return [f"c{i}.{c}" for i in range(shape[0]) for c in "RGB"]
    return [f"c{i}" for i in range(int(np.prod(shape)))]


def factor_channels(texels: TexelMap, values: NDArray[Any]) -> dict[str, NDArray[np.float32]]:
    """Channel name → H × W float32 pixels of one per-texel array (T, …) on the atlas, the
    pixels that are no texel filled from the nearest texel."""
    ri, ci = _nearest_fill(texels)
    flat = np.asarray(values, dtype=np.float32).reshape(len(texels), -1)
    img = texels.image(flat)[ri, ci]
    return {n: np.ascontiguousarray(img[..., k], dtype=np.float32)
            for k, n in enumerate(_channel_names(tuple(values.shape[1:])))}


def _exr(channels: dict[str, NDArray[Any]], info: dict[str, Any]) -> bytes:
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "matacq": json.dumps(info)}
    with tempfile.TemporaryDirectory(prefix="matacq-exr-") as tmp:
        path = Path(tmp) / "t.exr"
        OpenEXR.File(header, channels).write(str(path))
        return path.read_bytes()


#: arrays that are not per texel ride in the sidecar up to this many values (SSF factors)
SIDECAR_MAX_VALUES = 1 << 16


def exr_archive(header: dict[str, Any], texels: TexelMap, arrays: dict[str, NDArray[Any]],
                extra: dict[str, dict[str, NDArray[Any]]] | None = None,
                notes: dict[str, Any] | None = None) -> bytes:
    """A zip of one multi-channel OpenEXR per factor texture and ``material.json``.

    Factor textures: every package array whose first axis is the texel axis (``T``), baked
    on the atlas as :func:`factor_channels` says (``diffuse.exr`` with R, G, B; an SSF's
    ``coefficients_0.exr`` … one per component, a package of the old texel-major layout's
    ``coefficients.exr`` with ``c0.R`` …), plus ``index.exr`` (``texel``: texel index + 1,
    0 on no texel) and, per entry of ``extra`` (e.g. ``ggx``: the glTF lobe fitted to the
    model), one EXR with a channel group per array. ``material.json`` names every file's
    channels and what they mean, the package header's meta, and the arrays that are not
    per texel (the angular factors, small) as nested lists."""
    import zipfile

    n = len(texels)
    h, w = texels.resolution
    common = {"model": header["model"], "colour_space": header.get("colour_space",
                                                                   "linear-srgb"),
              "rows": "row 0 at the top (atlas row)", "size": [int(h), int(w)]}
    files: dict[str, Any] = {}
    other: dict[str, Any] = {}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as z:
        for name, a in arrays.items():
            arr = np.asarray(a)
            if arr.ndim >= 1 and arr.shape[0] == n and arr.dtype.kind == "f":
                ch = factor_channels(texels, arr)
                fname = name.replace("/", "_") + ".exr"
                info = {**common, "array": name, "shape": list(arr.shape),
                        "channels": list(ch)}
                z.writestr(fname, _exr(ch, info))
                files[fname] = {"array": name, "shape": list(arr.shape), "channels": list(ch)}
            elif arr.size <= SIDECAR_MAX_VALUES:
                other[name] = {"dtype": arr.dtype.str, "shape": list(arr.shape),
                               "values": arr.astype(np.float64 if arr.dtype.kind == "f"
                                                    else arr.dtype).tolist()}
            else:
                other[name] = {"dtype": arr.dtype.str, "shape": list(arr.shape),
                               "values": None, "note": "too large for the sidecar: see the npz"}
        for group, maps in (extra or {}).items():
            ch = {}
            for name, arr in maps.items():
                ch |= {f"{name}.{c}": v for c, v in factor_channels(texels, arr).items()}
            fname = f"{group}.exr"
            z.writestr(fname, _exr(ch, {**common, "group": group, "channels": list(ch)}))
            files[fname] = {"group": group, "channels": list(ch)}
        index = np.zeros((h, w), dtype=np.uint32)
        index[texels.ij[:, 0], texels.ij[:, 1]] = np.arange(1, n + 1, dtype=np.uint32)
        z.writestr("index.exr", _exr({"texel": index}, {**common, "channels": ["texel"]}))
        files["index.exr"] = {"channels": ["texel"],
                              "meaning": "texel index + 1, 0 on pixels that are no texel"}
        sidecar = {"format": "matacq.material.exr-archive", "version": 1, **common,
                   "n_texels": n, "files": files, "arrays": other,
                   "meta": header.get("meta", {}), **(notes or {}),
                   "fill": "pixels that are no texel hold the nearest texel's values "
                           "(index.exr tells them apart)"}
        z.writestr("material.json", json.dumps(sidecar, indent=1, allow_nan=False))
    return buf.getvalue()
