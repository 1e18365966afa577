"""Bad data: NaN images and all-saturated brackets give masked samples and warnings."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from acquisition.imageio import read_image, write_exr, write_ldr

from .conftest import Run, run_extract


def _redirect(run: Run, replaced: dict[str, Path]) -> Callable[[str], Path]:
    base = run.files()
    return lambda rel: replaced.get(rel, base(rel))


def test_nan_image_is_masked_with_warning(dome: Run, tmp_path: Path) -> None:
    from acquisition.extract import ExtractOptions, extract

    images = [im for im in dome.capture.images if im.view == "v000"]
    cap = replace(dome.capture, images=images)
    bad = images[1]
    img = read_image(dome.files()(bad.file))
    img[::2] = np.nan  # every other row
    write_exr(tmp_path / "nan.exr", img)
    missing = images[2]
    rep = extract(cap, dome.texels, dome.gt.vertices, dome.gt.triangles,
                  _redirect(dome, {bad.file: tmp_path / "nan.exr",
                                   missing.file: tmp_path / "does-not-exist.exr"}),
                  tmp_path / "s.zarr", ExtractOptions(dense=False))
    json.dumps(rep.to_dict())
    per = {p["id"]: p for p in rep.per_image}
    assert per[bad.index]["invalid"] > 0.3 * per[bad.index]["lit"]
    assert any(f"image {bad.index}" in w and "NaN" in w for w in rep.warnings)
    assert any(f"image {missing.index}" in w and "cannot be read" in w for w in rep.warnings)
    from acquisition.samples_store import SampleStore

    s, im = SampleStore.open(tmp_path / "s.zarr").read_all()
    assert np.isfinite(s.value).all()
    assert (s.weight[im == missing.index] == 0).all()
    assert per[missing.index]["samples"] > 0  # masked rows, not dropped
    good = per[images[0].index]
    assert good["weighted"] > 0.8 * good["lit"]


def test_all_saturated_bracket_is_masked_with_warning(planar: Run, tmp_path: Path) -> None:
    first = [im for im in planar.capture.images if im.bracket == planar.capture.images[0].bracket]
    sat = tmp_path / "sat.png"
    h = planar.capture.sensors["cam"].height
    w = planar.capture.sensors["cam"].width
    write_ldr(sat, np.full((h, w, 3), 255), bits=8)
    base = planar.files()
    files = {im.file: sat for im in first}
    cap = replace(planar.capture, images=[im for im in planar.capture.images
                                          if im.view == first[0].view])
    from acquisition.extract import ExtractOptions, extract

    rep = extract(cap, planar.texels, planar.gt.vertices, planar.gt.triangles,
                  lambda rel: files.get(rel, base(rel)), tmp_path / "s.zarr",
                  ExtractOptions(dense=False))
    per = {p["id"]: p for p in rep.per_image}
    sid = min(im.index for im in first)
    assert per[sid]["saturated"] == per[sid]["lit"] > 0 and per[sid]["weighted"] == 0
    assert any(f"image {sid}" in x and "saturated" in x for x in rep.warnings)
    others = [p for k, p in per.items() if k != sid]
    assert all(p["weighted"] > 0.9 * p["lit"] for p in others)
    _ = run_extract  # the fixtures' helper is shared
