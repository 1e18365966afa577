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


def per_group_errors(approx: ArrayLike, ref: ArrayLike, group: ArrayLike,
                     weight: ArrayLike | None = None) -> dict[str, object]:
    """Relative errors per group (e.g. per held-out image) and their spread.

    Per group ``g``: relative RMS ``sqrt(Σ w (x̃ − x)² / Σ w x²)`` and relative L1
    ``Σ w |x̃ − x| / Σ w |x|`` over the group's rows (all channels). Unlike a pooled SER,
    a few very bright entries cannot hide that most groups are wrong: the summary gives
    the median, 90th percentile and maximum over groups, and the fraction of negative
    predictions. ``groups`` lists ``{"group", "rel_rms", "rel_l1", "n"}``.
    """
    a = np.asarray(approx, dtype=np.float64)
    b = np.asarray(ref, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"shape mismatch: {a.shape} vs {b.shape}")
    a2, b2 = a.reshape(a.shape[0], -1), b.reshape(b.shape[0], -1)
    g = np.asarray(group).reshape(-1)
    w = np.ones(g.shape[0]) if weight is None else np.asarray(weight, dtype=np.float64).reshape(-1)
    keys, inv = np.unique(g, return_inverse=True)
    err2 = np.bincount(inv, weights=w * np.sum((a2 - b2) ** 2, axis=1), minlength=keys.size)
    ref2 = np.bincount(inv, weights=w * np.sum(b2**2, axis=1), minlength=keys.size)
    err1 = np.bincount(inv, weights=w * np.sum(np.abs(a2 - b2), axis=1), minlength=keys.size)
    ref1 = np.bincount(inv, weights=w * np.sum(np.abs(b2), axis=1), minlength=keys.size)
    n = np.bincount(inv, minlength=keys.size)
    ok = ref2 > 0
    rel_rms = np.sqrt(np.divide(err2, ref2, out=np.full(keys.size, np.nan), where=ok))
    rel_l1 = np.divide(err1, ref1, out=np.full(keys.size, np.nan), where=ref1 > 0)
    good = rel_rms[ok]
    groups = [{"group": k.item() if hasattr(k, "item") else k, "rel_rms": float(r),
               "rel_l1": float(l1), "n": int(c)}
              for k, r, l1, c in zip(keys, rel_rms, rel_l1, n, strict=True)]
    total2 = float(ref2.sum())
    return {
        "rel_rms": float(np.sqrt(err2.sum() / total2)) if total2 > 0 else float("nan"),
        "rel_rms_median": float(np.median(good)) if good.size else float("nan"),
        "rel_rms_p90": float(np.percentile(good, 90)) if good.size else float("nan"),
        "rel_rms_max": float(good.max()) if good.size else float("nan"),
        "rel_l1_median": float(np.nanmedian(rel_l1)) if np.isfinite(rel_l1).any() else float("nan"),
        "negative_fraction": float(np.mean(a < 0)) if a.size else 0.0,
        "groups": groups,
    }
