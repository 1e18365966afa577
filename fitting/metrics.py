"""Error metrics shared by every model (DESIGN.md, Conventions: Errors)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray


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
    acc = GroupErrors()
    acc.add(approx, ref, group, weight)
    return acc.result()


class Sums:
    """:func:`ser` and :func:`rms` (unweighted) of values given a part at a time:
    ``Σ (x̃ − x)²``, ``Σ x²`` and the count, so a caller need not hold them all."""

    def __init__(self) -> None:
        self.err2 = self.ref2 = 0.0
        self.n = 0

    def add(self, approx: ArrayLike, ref: ArrayLike) -> None:
        a = np.asarray(approx, dtype=np.float64)
        b = np.asarray(ref, dtype=np.float64)
        if a.shape != b.shape:
            raise ValueError(f"shape mismatch: {a.shape} vs {b.shape}")
        self.err2 += float(np.sum((a - b) ** 2))
        self.ref2 += float(np.sum(b**2))
        self.n += a.size

    def ser(self) -> float:
        if self.n == 0:
            raise ValueError("no values")
        mse, power = self.err2 / self.n, self.ref2 / self.n
        return mse / power if power > 0 else float("inf") if mse > 0 else 0.0

    def rms(self) -> float:
        if self.n == 0:
            raise ValueError("no values")
        return float(np.sqrt(self.err2 / self.n))


class GroupErrors:
    """:func:`per_group_errors` of rows given a part at a time (the per-group sums and
    the negative count are added up; the result is the same up to rounding)."""

    def __init__(self) -> None:
        self.sums: dict[Any, NDArray[np.float64]] = {}  # err2, ref2, err1, ref1, n
        self.negative = 0
        self.values = 0

    def add(self, approx: ArrayLike, ref: ArrayLike, group: ArrayLike,
            weight: ArrayLike | None = None) -> None:
        a = np.asarray(approx, dtype=np.float64)
        b = np.asarray(ref, dtype=np.float64)
        if a.shape != b.shape:
            raise ValueError(f"shape mismatch: {a.shape} vs {b.shape}")
        a2, b2 = a.reshape(a.shape[0], -1), b.reshape(b.shape[0], -1)
        g = np.asarray(group).reshape(-1)
        w = (np.ones(g.shape[0]) if weight is None
             else np.asarray(weight, dtype=np.float64).reshape(-1))
        keys, inv = np.unique(g, return_inverse=True)
        part = np.stack([
            np.bincount(inv, weights=w * np.sum((a2 - b2) ** 2, axis=1), minlength=keys.size),
            np.bincount(inv, weights=w * np.sum(b2**2, axis=1), minlength=keys.size),
            np.bincount(inv, weights=w * np.sum(np.abs(a2 - b2), axis=1), minlength=keys.size),
            np.bincount(inv, weights=w * np.sum(np.abs(b2), axis=1), minlength=keys.size),
            np.bincount(inv, minlength=keys.size).astype(np.float64)], axis=1)
        for k, row in zip(keys, part, strict=True):
            key = k.item() if hasattr(k, "item") else k
            self.sums[key] = self.sums[key] + row if key in self.sums else row
        self.negative += int(np.count_nonzero(a < 0))
        self.values += a.size

    def result(self) -> dict[str, object]:
        keys = sorted(self.sums)  # np.unique's order
        tab = (np.array([self.sums[k] for k in keys]) if keys else np.zeros((0, 5)))
        err2, ref2, err1, ref1, n = tab.T
        ok = ref2 > 0
        rel_rms = np.sqrt(np.divide(err2, ref2, out=np.full(len(keys), np.nan), where=ok))
        rel_l1 = np.divide(err1, ref1, out=np.full(len(keys), np.nan), where=ref1 > 0)
        good = rel_rms[ok]
        groups = [{"group": k, "rel_rms": float(r), "rel_l1": float(l1), "n": int(c)}
                  for k, r, l1, c in zip(keys, rel_rms, rel_l1, n, strict=True)]
        total2 = float(ref2.sum())
        return {
            "rel_rms": float(np.sqrt(err2.sum() / total2)) if total2 > 0 else float("nan"),
            "rel_rms_median": float(np.median(good)) if good.size else float("nan"),
            "rel_rms_p90": float(np.percentile(good, 90)) if good.size else float("nan"),
            "rel_rms_max": float(good.max()) if good.size else float("nan"),
            "rel_l1_median": (float(np.nanmedian(rel_l1)) if np.isfinite(rel_l1).any()
                              else float("nan")),
            "negative_fraction": self.negative / self.values if self.values else 0.0,
            "groups": groups,
        }
