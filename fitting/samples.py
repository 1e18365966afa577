"""Irregular angular samples: the common input of the SSF and the output of extraction.

Columns follow ALGORITHMS.md §1. ``value`` is ``L · d² / I`` (BRDF × cos θi),
linear RGB. A weight of 0 marks a sample that must not influence a fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

COLUMNS = ("texel", "wi", "wo", "value", "weight")


@dataclass(frozen=True)
class Samples:
    texel: NDArray[np.int64]  # (N,)
    wi: NDArray[np.float32]  # (N, 3) unit, local frame, towards the light
    wo: NDArray[np.float32]  # (N, 3) unit, local frame, towards the camera
    value: NDArray[np.float32]  # (N, 3) linear RGB, BRDF * cos(theta_i)
    weight: NDArray[np.float32]  # (N,) >= 0

    def __post_init__(self) -> None:
        n = self.texel.shape[0]
        if self.texel.ndim != 1:
            raise ValueError("texel must be 1-D")
        for name, width in (("wi", 3), ("wo", 3), ("value", 3)):
            arr = getattr(self, name)
            if arr.shape != (n, width):
                raise ValueError(f"{name} must have shape ({n}, {width}), got {arr.shape}")
        if self.weight.shape != (n,):
            raise ValueError(f"weight must have shape ({n},), got {self.weight.shape}")

    @classmethod
    def from_arrays(
        cls,
        texel: NDArray[np.integer] | list[int],
        wi: NDArray[np.floating],
        wo: NDArray[np.floating],
        value: NDArray[np.floating],
        weight: NDArray[np.floating] | None = None,
    ) -> Samples:
        t = np.ascontiguousarray(texel, dtype=np.int64)
        w = (
            np.ones(t.shape[0], dtype=np.float32)
            if weight is None
            else np.ascontiguousarray(weight, dtype=np.float32)
        )
        return cls(
            texel=t,
            wi=np.ascontiguousarray(wi, dtype=np.float32),
            wo=np.ascontiguousarray(wo, dtype=np.float32),
            value=np.ascontiguousarray(value, dtype=np.float32),
            weight=w,
        )

    def __len__(self) -> int:
        return int(self.texel.shape[0])

    def take(self, index: NDArray[np.integer] | NDArray[np.bool_] | slice) -> Samples:
        return Samples(
            texel=self.texel[index],
            wi=self.wi[index],
            wo=self.wo[index],
            value=self.value[index],
            weight=self.weight[index],
        )

    @property
    def nbytes(self) -> int:
        return sum(int(getattr(self, c).nbytes) for c in COLUMNS)
