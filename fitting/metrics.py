"""Error metrics shared by every model (DESIGN.md, Conventions: Errors)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def _weighted(x: ArrayLike, ref: ArrayLike, weight: ArrayLike | None) -> tuple[float, float]:
    a = np.asarray(x, dtype=np.float64)
    b = np.asarray(ref, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"shape mismatch: {a.shape} vs {b.shape}")
    err = (a - b) ** 2
    sq = b**2
    if weight is None:
        return float(err.mean()), float(sq.mean())
    w = np.broadcast_to(np.asarray(weight, dtype=np.float64), a.shape)
    total = float(w.sum())
    if total <= 0:
        raise ValueError("weights sum to zero")
    return float((w * err).sum() / total), float((w * sq).sum() / total)


def ser(approx: ArrayLike, ref: ArrayLike, weight: ArrayLike | None = None) -> float:
    """Signal-to-error ratio as the tutorial uses it: mean((X - X~)^2) / mean(X^2)."""
    mse, power = _weighted(approx, ref, weight)
    return mse / power if power > 0 else float("inf") if mse > 0 else 0.0


def rms(approx: ArrayLike, ref: ArrayLike, weight: ArrayLike | None = None) -> float:
    """Root mean square error sqrt(mean((X - X~)^2)), optionally weighted."""
    mse, _ = _weighted(approx, ref, weight)
    return float(np.sqrt(mse))
