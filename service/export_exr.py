"""A microfacet material's parameter maps baked into its UV atlas as one multi-channel
OpenEXR (docs/material-format.md, "EXR export"), written with the OpenEXR bindings the
ingest reads EXR with (``acquisition/imageio.py``).

Channels, FLOAT (32-bit) unless said, H × W of the texel map's atlas (row 0 at the top, as
``texel/ij``): ``diffuse.R/G/B``, ``specular.R/G/B`` (F0), ``edge.R/G/B`` (F90),
``roughness.Y`` (perceptual r, α = r²), and ``texel`` (UINT: texel index + 1, 0 on
pixels that are no texel). Pixels that are no texel hold the nearest texel's values (so
filtering at chart edges does not blend in zeros); ``texel`` tells them apart. The header
attribute ``matacq`` is JSON naming the channels, the colour space and the conventions.
Linear values, ZIP compression.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from acquisition.texels import TexelMap

MAPS = (("diffuse", "RGB"), ("specular", "RGB"), ("edge", "RGB"), ("roughness", "Y"))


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


def exr_channels(texels: TexelMap, arrays: dict[str, Any]) -> dict[str, NDArray[Any]]:
    """Channel name → H × W pixels of a microfacet material's maps."""
    h, w = texels.resolution
    ri, ci = _nearest_fill(texels)
    out: dict[str, NDArray[Any]] = {}
    for name, comps in MAPS:
        values = np.asarray(arrays[name], dtype=np.float32).reshape(len(texels), -1)
        img = texels.image(values)[ri, ci]
        for k, c in enumerate(comps):
            out[f"{name}.{c}"] = np.ascontiguousarray(img[..., k], dtype=np.float32)
    index = np.zeros((h, w), dtype=np.uint32)
    index[texels.ij[:, 0], texels.ij[:, 1]] = np.arange(1, len(texels) + 1, dtype=np.uint32)
    out["texel"] = index
    return out


def exr_bytes(header: dict[str, Any], texels: TexelMap, arrays: dict[str, Any]) -> bytes:
    import OpenEXR

    channels = exr_channels(texels, arrays)
    info = {"format": "matacq.material.exr", "version": 1, "model": header["model"],
            "colour_space": header.get("colour_space", "linear-srgb"),
            "channels": {n: ("texel index + 1, 0 = no texel" if n == "texel" else n)
                         for n in channels},
            "roughness": "alpha = roughness**2", "rows": "row 0 at the top (atlas row)"}
    exr_header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
                  "matacq": json.dumps(info)}
    with tempfile.TemporaryDirectory(prefix="matacq-exr-") as tmp:
        path = Path(tmp) / "material.exr"
        OpenEXR.File(exr_header, channels).write(str(path))
        return path.read_bytes()
