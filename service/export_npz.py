"""A material as one ``.npz``: the package's arrays, the texel map, and a JSON ``metadata``
entry (docs/material-format.md, "npz export"). Opens with ``numpy.load`` alone (no pickle).

Entries: every package array under its own name (``diffuse``, ``residual/…``), as stored;
``texel/ij`` (T, 2) atlas row/column, ``texel/uv`` (T, 2) texel centre on the atlas (v up),
``texel/normal``, ``texel/tangent``, ``texel/bitangent`` (T, 3) the local frame (rows map
rig-frame directions to the local ones the model takes), ``texel/position`` (T, 3) metres;
``metadata``: a 0-d unicode array holding JSON (below). Without a registration among the
fit's ancestors the ``texel/…`` entries are absent and ``metadata.texels`` is null.
"""

from __future__ import annotations

import io
import json
from typing import Any

import numpy as np
from numpy.typing import NDArray

from acquisition.texels import TexelMap

FORMAT = "matacq.material.npz"
VERSION = 1

CONVENTIONS = {
    "directions": "unit vectors in the texel's local frame: +z the normal, wi towards the "
                  "light, wo towards the camera; local = [tangent; bitangent; normal] @ world",
    "value": "cos(theta_i) * brdf (the fitted quantity); radiance under a point light of "
             "intensity I at distance d is value * I / d**2",
    "atlas": "texel t is atlas pixel (row ij[t,0], column ij[t,1]) of an H x W image, row 0 "
             "at the top; its centre is u = (col + 0.5) / W, v = 1 - (row + 0.5) / H",
    "charts": "the texel map records no chart id: charts are the mesh's UV islands "
              "(mesh.ply per-face texcoords); a texel's (u, v) is its place on the atlas",
}


def npz_bytes(header: dict[str, Any], arrays: dict[str, NDArray[Any]],
              texels: TexelMap | None) -> bytes:
    """The npz of a package's ``header`` and ``arrays`` (``storage.package.read_package``)."""
    entries: dict[str, NDArray[Any]] = {name: np.ascontiguousarray(a) for name, a in arrays.items()}
    tex_meta: dict[str, Any] | None = None
    if texels is not None:
        for name in ("ij", "uv", "normal", "tangent", "bitangent", "position"):
            entries[f"texel/{name}"] = np.ascontiguousarray(getattr(texels, name))
        tex_meta = {"resolution": [int(texels.resolution[0]), int(texels.resolution[1])],
                    "n_texels": len(texels)}
    meta = {"format": FORMAT, "version": VERSION, "model": header["model"],
            "colour_space": header.get("colour_space", "linear-srgb"),
            "package_format_version": header.get("format_version"),
            "meta": header.get("meta", {}), "texels": tex_meta, "conventions": CONVENTIONS,
            "arrays": {k: {"dtype": v.dtype.str, "shape": list(v.shape)}
                       for k, v in entries.items()}}
    entries["metadata"] = np.array(json.dumps(meta, allow_nan=False))
    buf = io.BytesIO()
    np.savez_compressed(buf, **entries)  # type: ignore[arg-type]
    return buf.getvalue()
