"""Reports are JSON: numpy scalars and arrays become plain numbers and lists, NaN/Inf null."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.integer | np.bool_):
        return x.item()
    if isinstance(x, np.floating | float):
        f = float(x)
        return f if np.isfinite(f) else None
    if isinstance(x, Path):
        return str(x)
    return x
