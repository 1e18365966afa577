from __future__ import annotations

from pathlib import Path

import pytest

from acquisition.synthetic import render_capture


@pytest.fixture(scope="session")
def dome_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_capture("dome", tmp_path_factory.mktemp("dome"), size="tiny", seed=0)


@pytest.fixture(scope="session")
def planar_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_capture("planar", tmp_path_factory.mktemp("planar"), size="tiny", seed=0,
                          n_views=4, n_lights=3, brackets=(1 / 16, 1 / 4, 1.0))


@pytest.fixture(scope="session")
def coaxial_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_capture("coaxial", tmp_path_factory.mktemp("coaxial"), size="tiny", seed=0,
                          poses="unknown", geometry="unknown")
