"""What extraction reports: :class:`ExtractReport` (the job's ``report.json``) and the
:class:`ShotOutcome` of one shot, which the driver adds to it (:meth:`ExtractReport.add`)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: The mask reasons counted in :attr:`ExtractReport.masked`.
MASK_REASONS = ("saturated", "underexposed", "invalid", "mixed", "grazing", "missing_image")


@dataclass
class ShotOutcome:
    """The samples of one shot and what the report learns from it."""

    samples: dict[str, NDArray[Any]]  # the store's columns: texel, image, wi, wo, value, weight
    record: dict[str, Any]  # its :attr:`ExtractReport.per_image` entry
    in_view: int
    visible: int
    lit: int
    masked: dict[str, int] = field(default_factory=dict)  # samples masked, by reason
    warnings: list[str] = field(default_factory=list)


@dataclass
class ExtractReport:
    """JSON-able outcome of :func:`~acquisition.extract.extract` (``to_dict``)."""

    store: str
    n_texels: int
    n_images: int  # manifest images used
    n_shots: int  # after merging brackets
    n_candidates: int = 0  # shots × texels
    n_in_view: int = 0  # projected inside the image, in front, facing the camera
    n_visible: int = 0
    n_lit: int = 0  # visible and not in cast shadow: the samples
    n_samples: int = 0  # rows written
    n_weighted: int = 0  # rows with weight > 0
    masked: dict[str, int] = field(default_factory=lambda: dict.fromkeys(MASK_REASONS, 0))
    holdout_images: list[int] = field(default_factory=list)
    hdr: str = "linear"
    dense: dict[str, Any] | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    per_image: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    options: dict[str, Any] = field(default_factory=dict)

    def add(self, shot: ShotOutcome, candidates: int) -> None:
        """Count one shot of ``candidates`` texels (its warnings are the driver's)."""
        self.n_candidates += candidates
        self.n_in_view += shot.in_view
        self.n_visible += shot.visible
        self.n_lit += shot.lit
        for reason, n in shot.masked.items():
            self.masked[reason] += n
        self.per_image.append(shot.record)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def empty_samples(n: int = 0) -> dict[str, NDArray[Any]]:
    """``n`` rows of zeros in the store's columns."""
    return {"texel": np.zeros(n, np.int32), "image": np.zeros(n, np.int32),
            "wi": np.zeros((n, 3), np.float32), "wo": np.zeros((n, 3), np.float32),
            "value": np.zeros((n, 3), np.float32), "weight": np.zeros(n, np.float32)}
