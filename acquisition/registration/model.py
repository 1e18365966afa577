"""The sparse reconstruction every registration step passes on: poses, intrinsics and
points as plain arrays. Its own module so that the steps that only read it (Sim3, meshing,
stereo) do not import the one that runs pycolmap."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass
class SparseModel:
    """A sparse reconstruction as plain arrays (frame: ``sfm`` or ``rig``)."""

    frame: str
    source: str  # "sfm", "known_poses", "colmap_model"
    cam_from_world: dict[str, F64]  # registered views only, 3×4
    intrinsics: dict[str, tuple[str, F64]]  # sensor id → (COLMAP model, params)
    points: F64  # (N,3)
    point_errors: F64  # (N,) mean reprojection error of each track, px
    track_lengths: NDArray[np.int64]  # (N,)
    keypoints: dict[str, int] = field(default_factory=dict)
    attempts: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def mean_reprojection_error(self) -> float:
        if not self.points.size:
            return float("nan")
        return float(np.average(self.point_errors, weights=self.track_lengths))

    @property
    def median_reprojection_error(self) -> float:
        return float(np.median(self.point_errors)) if self.points.size else float("nan")

    def centres(self) -> dict[str, F64]:
        return {v: -m[:, :3].T @ m[:, 3] for v, m in self.cam_from_world.items()}
