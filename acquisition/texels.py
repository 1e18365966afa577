"""The texel map: where each surface texel of a material lives, and its shading frame.

Written by the ``register`` job, read by ``extract``. Only texels covered by the
atlas are stored, densely numbered ``0..T-1``; ``ij`` maps each back to its
(row, column) in the ``H × W`` atlas image (row 0 at the top: ``row = (1 − v)·H``,
the OBJ/OpenGL v-up convention that Open3D's UV atlas uses). Frames are
right-handed: ``tangent × bitangent = normal``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from numpy.typing import NDArray

ARRAYS = ("position", "normal", "tangent", "bitangent", "uv", "ij", "area")


def texel_centre_uv(rows: NDArray[np.integer], cols: NDArray[np.integer],
                    resolution: tuple[int, int]) -> NDArray[np.float64]:
    """(N, 2) UV of the centres of atlas texels (rows[i], cols[i]) of an (H, W) atlas:
    ``u = (col + ½) / W``, ``v = 1 − (row + ½) / H`` (v up, row 0 at the top)."""
    h, w = resolution
    r = np.asarray(rows, dtype=np.float64)
    c = np.asarray(cols, dtype=np.float64)
    return np.stack([(c + 0.5) / w, 1.0 - (r + 0.5) / h], axis=-1)


@dataclass
class TexelMap:
    position: NDArray[np.float32]  # (T, 3) rig frame, metres
    normal: NDArray[np.float32]  # (T, 3) unit
    tangent: NDArray[np.float32]  # (T, 3) unit, ⟂ normal
    bitangent: NDArray[np.float32]  # (T, 3) unit, normal × tangent
    uv: NDArray[np.float32]  # (T, 2) texel centre in [0, 1]²
    ij: NDArray[np.int32]  # (T, 2) row, column in the atlas image
    area: NDArray[np.float32]  # (T,) surface area each texel covers, m²
    resolution: tuple[int, int]  # (H, W) of the atlas image
    attrs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = self.position.shape[0]
        for name, shape in (("position", (t, 3)), ("normal", (t, 3)), ("tangent", (t, 3)),
                            ("bitangent", (t, 3)), ("uv", (t, 2)), ("ij", (t, 2)), ("area", (t,))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {getattr(self, name).shape}")

    def __len__(self) -> int:
        return int(self.position.shape[0])

    def frames(self) -> NDArray[np.float32]:
        """(T, 3, 3) rows tangent, bitangent, normal: world → local is ``frames @ v``."""
        return np.stack([self.tangent, self.bitangent, self.normal], axis=1)

    def image(self, values: NDArray[Any], fill: float = 0.0) -> NDArray[Any]:
        """Scatter per-texel values (T, …) into the H × W atlas image."""
        h, w = self.resolution
        out = np.full((h, w, *values.shape[1:]), fill, dtype=values.dtype)
        out[self.ij[:, 0], self.ij[:, 1]] = values
        return out

    def save(self, path: str | Path) -> None:
        root = zarr.open_group(str(path), mode="w")
        for name in ARRAYS:
            arr = np.ascontiguousarray(getattr(self, name))
            root.create_array(name, data=arr, chunks=(min(len(arr), 1 << 16), *arr.shape[1:]))
        root.attrs.update({"resolution": list(self.resolution), "format": "matacq.texels/1",
                           **self.attrs})

    @classmethod
    def load(cls, path: str | Path) -> TexelMap:
        root = zarr.open_group(str(path), mode="r")
        attrs = dict(root.attrs)
        if attrs.get("format") != "matacq.texels/1":
            raise ValueError(f"{path} is not a matacq texel map")
        arrays = {name: _read_array(root, name) for name in ARRAYS}
        res = attrs.pop("resolution")
        if not (isinstance(res, list | tuple) and len(res) == 2
                and isinstance(h := res[0], int) and isinstance(w := res[1], int)):
            raise ValueError(f"{path}: resolution {res!r} is not two integers")
        attrs.pop("format")
        return cls(**arrays, resolution=(h, w), attrs=attrs)


def _read_array(root: zarr.Group, name: str) -> NDArray[Any]:
    node = root[name]
    if not isinstance(node, zarr.Array):
        raise ValueError(f"{root.store_path}: {name!r} is not an array")
    return np.asarray(node[...])
