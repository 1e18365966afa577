"""Peak memory does not grow with the number of images (batches fixed)."""

from __future__ import annotations

import gc
import tracemalloc
from dataclasses import replace
from pathlib import Path

from acquisition.extract import ExtractOptions, extract

from .conftest import Run


def _peak(run: Run, n_views: int, out: Path) -> tuple[int, int]:
    views = list(run.capture.views)[:n_views]
    cap = replace(run.capture, images=[im for im in run.capture.images if im.view in views])
    gc.collect()
    tracemalloc.start()
    try:
        rep = extract(cap, run.texels, run.gt.vertices, run.gt.triangles, run.files(), out,
                      ExtractOptions(batch_images=4, chunk_samples=1 << 14, dense=False))
        _cur, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak, rep.n_samples


def test_peak_memory_flat_in_image_count(dome: Run, tmp_path: Path) -> None:
    p8, n8 = _peak(dome, 2, tmp_path / "a.zarr")  # 8 images
    p32, n32 = _peak(dome, 8, tmp_path / "b.zarr")  # 32 images
    print(f"peak 8 images {p8 / 2**20:.1f} MiB ({n8} samples), "
          f"32 images {p32 / 2**20:.1f} MiB ({n32} samples)")
    assert n32 > 3 * n8
    assert p32 < 1.3 * p8
