"""The same capture gives the same outputs (issue 12): registration (known poses with
triangulated SfM points, or pycolmap SfM + Sim3; visual hull + MVS, Poisson, simplification,
the UV atlas, the texel map), extraction and a microfacet fit, run in two fresh processes
with other hash seeds, agree bit for bit on every intermediate and on the material package.
(With ``atlas_method='uvatlas'`` the first test fails at ``mesh``: 8347 against 7846 texels.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from acquisition.synthetic import render_capture

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
#: A small dome: the registration job's defaults but threads = 1, a coarser hull and mesh
#: and a 128² atlas.
REGISTER = {"threads": 1, "hull_resolution": 48, "target_triangles": 4000, "atlas_resolution": 128}


def chain_in_subprocess(manifest: Path, work: Path, hash_seed: str) -> dict[str, Any]:
    env = {**os.environ, "PYTHONHASHSEED": hash_seed,
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-m", "tests.support.determinism", str(manifest),
                          str(work), json.dumps(REGISTER)], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-4000:]
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def assert_same_twice(manifest: Path, tmp_path: Path) -> dict[str, Any]:
    first = chain_in_subprocess(manifest, tmp_path / "a", "1")
    second = chain_in_subprocess(manifest, tmp_path / "b", "2")
    print(json.dumps(first))
    assert first["samples"]["n"] > 0 and first["atlas"]["texels"] > 0
    for key in first:  # each intermediate on its own, so a failure names the first stage
        assert first[key] == second[key], key
    return first


def test_two_runs_on_one_capture_give_identical_packages(tmp_path: Path) -> None:
    manifest = render_capture("dome", tmp_path / "capture", size="tiny", seed=5,
                              image_size=96, n_views=8, n_lights=3)
    assert assert_same_twice(manifest, tmp_path)["poses_from"] == "known_poses"


def test_two_sfm_runs_give_identical_packages(tmp_path: Path) -> None:
    """Poses from pycolmap SfM (approximate manifest poses only align it): ~18 s a run."""
    manifest = render_capture("dome", tmp_path / "capture", size="tiny", seed=0,
                              image_size=256, n_views=12, n_lights=2, poses="approximate")
    assert assert_same_twice(manifest, tmp_path)["poses_from"] not in ("known_poses", "rig")
