"""Synthetic captures for the extraction tests: rendered once per session, with the
texel map built from the ground truth (independent of registration) and exact cameras."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from acquisition.extract import ExtractOptions, ExtractReport, extract
from acquisition.manifest import ResolvedCapture
from acquisition.samples_store import SampleStore
from acquisition.synthetic import GroundTruth, load_ground_truth, render_capture
from acquisition.synthetic_texels import texel_map_from_ground_truth
from acquisition.texels import TexelMap

from .gt import files_of, load_capture


@dataclass
class Run:
    manifest: Path
    gt: GroundTruth
    texels: TexelMap
    capture: ResolvedCapture
    report: ExtractReport
    store: SampleStore

    def files(self) -> Any:
        return files_of(self.manifest)


def run_extract(manifest: Path, out: Path, texture: int | None = None,
                capture: ResolvedCapture | None = None, **options: Any) -> Run:
    gt = load_ground_truth(manifest)
    texels = texel_map_from_ground_truth(gt, texture)
    cap = capture or load_capture(manifest)
    report = extract(cap, texels, gt.vertices, gt.triangles, files_of(manifest), out,
                     ExtractOptions.from_params(options))
    return Run(manifest, gt, texels, cap, report, SampleStore.open(out))


@pytest.fixture(scope="session")
def dome_manifest(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # texels of ~3.7 px: every texel has whole pixels in its footprint (see README-extract)
    return render_capture("dome", tmp_path_factory.mktemp("xdome"), size="tiny", seed=0,
                          texture_size=256, image_size=384, registration=False)


@pytest.fixture(scope="session")
def dome(dome_manifest: Path, tmp_path_factory: pytest.TempPathFactory) -> Run:
    return run_extract(dome_manifest, tmp_path_factory.mktemp("xdome_out") / "samples.zarr")


@pytest.fixture(scope="session")
def planar(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """LDR brackets only (8-bit PNG through the manifest's response curve)."""
    m = render_capture("planar", tmp_path_factory.mktemp("xplanar"), size="tiny", seed=0,
                       n_views=4, n_lights=3, brackets=(1 / 16, 1 / 4, 1.0), hdr=False,
                       texture_size=128, registration=False)
    return run_extract(m, tmp_path_factory.mktemp("xplanar_out") / "samples.zarr",
                       chunk_texels=4096)


@pytest.fixture(scope="session")
def coaxial(tmp_path_factory: pytest.TempPathFactory) -> Run:
    m = render_capture("coaxial", tmp_path_factory.mktemp("xcoax"), size="tiny", seed=0,
                       n_views=8, texture_size=256, image_size=384, registration=False)
    return run_extract(m, tmp_path_factory.mktemp("xcoax_out") / "samples.zarr")
