"""Per-stage wall-clock timings, and how much of it is spent inside pycolmap/Open3D calls
and inside matacq's own compiled kernels (the rest is Python glue)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


class Timer:
    """``with timer.stage("matching"):`` accumulates stage time; ``with timer.lib():`` marks
    time spent in library (pycolmap/Open3D) calls. Stages and lib blocks may nest."""

    def __init__(self) -> None:
        self.stages: dict[str, float] = {}
        self.library_s = 0.0
        self.kernel_s = 0.0
        self._depth = 0
        self._start = time.perf_counter()

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.stages[name] = self.stages.get(name, 0.0) + time.perf_counter() - t0

    def add(self, name: str, seconds: float) -> None:
        """Count ``seconds`` timed elsewhere (another thread) to stage ``name``."""
        self.stages[name] = self.stages.get(name, 0.0) + seconds

    @contextmanager
    def lib(self) -> Iterator[None]:
        self._depth += 1
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._depth -= 1
            if self._depth == 0:
                self.library_s += time.perf_counter() - t0

    @contextmanager
    def kernel(self) -> Iterator[None]:
        """Time in matacq's own compiled numeric kernels (the MVS sweep): not library time,
        not glue either; reported on its own."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.kernel_s += time.perf_counter() - t0

    def total(self) -> float:
        return time.perf_counter() - self._start

    def summary(self) -> dict[str, float]:
        total = self.total()
        return {**{k: round(v, 4) for k, v in self.stages.items()},
                "total": round(total, 4), "library": round(self.library_s, 4),
                "kernels": round(self.kernel_s, 4),
                "outside_library_fraction": round(1.0 - self.library_s / total, 4)
                if total > 0 else 0.0,
                "glue_fraction": round(1.0 - (self.library_s + self.kernel_s) / total, 4)
                if total > 0 else 0.0}
