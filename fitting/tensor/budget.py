"""Size budgets of the dense models, and what a fit will hold and write (before it runs).

**Budget.** A dense model's default is a compression ``ratio``: its package (the arrays of
``to_arrays()``) is to take about ``ratio`` times the bytes of the tensor in the same
storage dtype, i.e. ``ratio × entries`` stored floats. Where the model's ranks (clusters,
atoms, components) are not given, ``fit`` derives them from the tensor's shape and the
ratio (each model documents its formula ``floats(shape, ranks)``); explicit ranks win.
Per-mode ranks are grown one at a time (:func:`grow_ranks`), always the mode with the
smallest fraction of its useful rank, while the package stays within the budget: the
texel mode (large, expensive per rank) gets what the view, light and channel modes leave.

**Estimate.** ``model.estimate(shape)`` (an unfitted model with its params; ``shape`` is
``(views, lights, texels, channels)`` or any tensor shape) gives an :class:`Estimate`:
``package_bytes`` (what ``to_arrays()`` will hold, from the ranks ``fit`` will use) and
``peak_bytes``, an upper bound of the memory ``fit`` allocates on a float32 input with a
mask (float64 working copies of the tensor and the model's largest temporaries, each
term written in ``basis``). Both are checked against measurement in
``tests/unit/fitting/tensor/test_budget.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

#: The default compression ratio of every dense model: the package is 1/16 of the tensor.
DEFAULT_RATIO = 1 / 16

#: Bytes of a float64 working array element.
F8 = 8


@dataclass(frozen=True)
class Estimate:
    """What fitting a model to a tensor of a given shape holds and writes."""

    #: upper bound of the bytes ``fit`` allocates at its peak (the model's own work)
    peak_bytes: int
    #: bytes of the package (``to_arrays()``)
    package_bytes: int
    #: how both were reckoned (the ranks used and the dominant terms)
    basis: str

    def to_dict(self) -> dict[str, Any]:
        return {"peak_bytes": int(self.peak_bytes), "package_bytes": int(self.package_bytes),
                "basis": self.basis}


def entries(shape: Sequence[int]) -> int:
    return int(math.prod(int(s) for s in shape))


def budget_floats(shape: Sequence[int], ratio: float) -> float:
    """Stored floats a package of compression ``ratio`` may hold: ``ratio × entries``."""
    return float(ratio) * entries(shape)


def check_ratio(ratio: Any) -> None:
    """``ValueError`` unless ``ratio`` is None or a number in (0, 1]."""
    if ratio is None:
        return
    if isinstance(ratio, bool) or not isinstance(ratio, int | float) or not 0 < ratio <= 1:
        raise ValueError(f"ratio must be a number in (0, 1], got {ratio!r}")


#: JSON Schema bounds of the budget parameter (``GET /v1/models`` shows them).
RATIO_BOUNDS: dict[str, float] = {"exclusiveMinimum": 0.0, "maximum": 1.0}


def grow_ranks(caps: Sequence[int], cost: Callable[[list[int]], float], budget: float,
               max_steps: int = 1 << 16) -> list[int]:
    """Per-mode ranks from all ones: repeatedly add one to the rank of the mode with the
    smallest ``rank / cap`` whose increment keeps ``cost(ranks) ≤ budget`` (ties: the lower
    mode), until no mode can grow. ``cost`` may return ``inf`` for an infeasible
    combination. All ones when even those exceed the budget (the smallest model)."""
    ranks = [1] * len(caps)
    for _ in range(max_steps):
        best: tuple[float, int] | None = None
        for n, cap in enumerate(caps):
            if ranks[n] >= cap:
                continue
            trial = ranks.copy()
            trial[n] += 1
            if cost(trial) <= budget:
                key = (ranks[n] / cap, n)
                best = key if best is None or key < best else best
        if best is None:
            break
        ranks[best[1]] += 1
    return ranks


def clip(v: float, lo: int, hi: int) -> int:
    return int(max(lo, min(hi, math.floor(v))))


def gib(n: float) -> str:
    return f"{n / (1 << 30):.3g} GiB" if n >= 1 << 30 else f"{n / (1 << 20):.3g} MiB"


def itemsize(dtype: str) -> int:
    return {"float16": 2, "float32": 4, "float64": 8}.get(dtype, 4)


def index_bytes(n: int) -> int:
    """Bytes of the smallest unsigned index type for ``n`` items (``base.index_dtype``)."""
    return 1 if n <= 1 << 8 else 2 if n <= 1 << 16 else 4
