"""Tiny synthetic captures for the registration tests (rendered once per session)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from acquisition.manifest import ResolvedCapture, parse_manifest, resolve
from acquisition.synthetic import render_capture


def load(manifest: Path) -> ResolvedCapture:
    m, problems = parse_manifest(manifest.read_text())
    assert m is not None, problems
    return resolve(m)


def files_of(root: Path, overrides: dict[str, Path] | None = None) -> Callable[[str], Path]:
    over = overrides or {}
    return lambda rel: over.get(rel, root / rel)


@pytest.fixture(scope="session")
def known_dome(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """8 views with known poses, 4 lights, the mesh uploaded in another frame."""
    return render_capture("dome", tmp_path_factory.mktemp("known_dome"), size="tiny", seed=0,
                          geometry="unknown").parent


@pytest.fixture(scope="session")
def sfm_dome(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """24 views of 512 px with approximate poses (0.5° / 3 mm), 8 lights: the SfM path.
    (At 256 px SfM's camera centres are off by ~0.8 % of the object size after the best
    Sim3: too close to the issue's 1 % to test it; 512 px gives ~0.2 %.)"""
    return render_capture("dome", tmp_path_factory.mktemp("sfm_dome"), size="tiny", seed=0,
                          n_views=24, n_lights=8, poses="approximate", image_size=512).parent


@pytest.fixture(scope="session")
def sfm_coaxial(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """24 coaxial views of 512 px (the camera and its light moved round a 144° arc),
    poses unknown, a baseline scale reference. (8 views span only 54°: the hull keeps
    lobes no view can carve, 10 % of the object size off.)"""
    return render_capture("coaxial", tmp_path_factory.mktemp("sfm_coaxial"), size="tiny",
                          seed=0, poses="unknown", image_size=512, n_views=24).parent
