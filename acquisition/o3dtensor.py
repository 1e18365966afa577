"""NumPy arrays as Open3D tensors, in one place.

``o3d.core.Tensor(array)`` copies the array; Open3D's stubs declare its ``dtype`` and
``device`` required (they are optional at run time), so the call is made here with both
taken from the array, and every caller stays typed.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import open3d as o3d

_CPU = o3d.core.Device("CPU:0")
_DTYPES: dict[np.dtype[np.generic], o3d.core.Dtype] = {
    np.dtype(np.float32): o3d.core.float32,
    np.dtype(np.float64): o3d.core.float64,
    np.dtype(np.int32): o3d.core.int32,
    np.dtype(np.int64): o3d.core.int64,
    np.dtype(np.uint32): o3d.core.uint32,
    np.dtype(np.uint8): o3d.core.uint8,
    np.dtype(np.bool_): o3d.core.bool,
}


def tensor(a: npt.ArrayLike) -> o3d.core.Tensor:
    """A CPU tensor holding a copy of ``a`` (C-contiguous), of the array's own dtype."""
    arr = np.ascontiguousarray(a)
    try:
        dtype = _DTYPES[arr.dtype]
    except KeyError:
        raise TypeError(f"no Open3D dtype for {arr.dtype}") from None
    return o3d.core.Tensor(arr, dtype, _CPU)
