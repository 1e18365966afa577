"""A retried registration resumes after structure from motion and after meshing (its
checkpoints) and equals an uninterrupted run (acquisition.registration.resume, the register job's JobCheckpoint)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from acquisition.registration import Registration, RegistrationOptions, register
from acquisition.synthetic import render_capture
from tests.unit.registration.conftest import files_of, load

#: the cheapest registration that still runs SfM (8 views of 256 px: 12 s on 2 cores)
OPTS = RegistrationOptions(atlas_resolution=64, target_triangles=2000, mvs=False,
                           hull_resolution=48, poisson_depth=6)
SFM_STAGES = ("extracting features", "matching features", "mapping")


class Crash(Exception):
    pass


@pytest.fixture(scope="module")
def small_sfm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_capture("dome", tmp_path_factory.mktemp("resume_sfm"), size="tiny", seed=0,
                          n_views=8, n_lights=1, poses="approximate", image_size=256)


def _contexts(tmp_path: Path) -> Any:
    """Attempts of one real job row (SQLite), as the worker makes them."""
    from service.jobs.context import JobContext, WorkerConfig
    from storage import jobs as jobrepo
    from storage import migrate
    from storage.db import Database

    url = f"sqlite:///{tmp_path / 'matacq.db'}"
    migrate.upgrade(url)
    db = Database(url)
    with db.session() as s:
        job_id = jobrepo.create_job(s, "register", max_attempts=3).id
    cfg = WorkerConfig(database_url=url, data_dir=str(tmp_path / "data"), heartbeat_s=60,
                       progress_interval_s=0.0, retry_backoff_s=0.0)

    def attempt(n: int) -> JobContext:
        if n > 1:
            assert jobrepo.finish_failed(db, job_id, n - 1, "Crash", error_kind="retryable",
                                         retryable=True, backoff_s=0) == "queued"
        assert jobrepo.claim(db, job_id, n - 1, "w") == n
        with db.session() as s:
            return JobContext(jobrepo.get_job(s, job_id), n, cfg, db, "w", threads=1)

    return attempt


def _same(a: Registration, b: Registration) -> None:
    assert a.cameras.keys() == b.cameras.keys()
    for v, ca in a.cameras.items():
        cb = b.cameras[v]
        assert ca.registered == cb.registered, v
        if ca.registered:
            np.testing.assert_array_equal(ca.cam_from_world, cb.cam_from_world, err_msg=v)
            np.testing.assert_array_equal(ca.params, cb.params, err_msg=v)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.triangles, b.mesh.triangles)
    np.testing.assert_array_equal(a.mesh.vertex_normals, b.mesh.vertex_normals)
    np.testing.assert_array_equal(a.points, b.points)
    # Not compared: the UV atlas (and so the texel map), which Open3D's compute_uvatlas
    # with parallel partitions lays out differently on every run, resumed or not; the SfM
    # attempts' timings; the timestamps.
    skip = ("timings_s", "created", "atlas", "sfm_attempts")
    assert ({k: v for k, v in a.report.items() if k not in skip}
            == {k: v for k, v in b.report.items() if k not in skip})


def test_retried_registration_runs_no_phase_twice(small_sfm: Path, tmp_path: Path) -> None:
    from service.jobs.pipeline import JobCheckpoint

    cap, files = load(small_sfm), files_of(small_sfm.parent)
    attempt = _contexts(tmp_path)

    class CrashAfter(JobCheckpoint):
        """Dies right after saving the checkpoint of ``phase`` (the attempt's worker killed)."""

        def __init__(self, ctx: Any, phase: str) -> None:
            super().__init__(ctx, "register")
            self.phase = phase

        def save(self, fingerprint: str, arrays: dict[str, np.ndarray]) -> None:
            super().save(fingerprint, arrays)
            if ("mesh_meta" in arrays) == (self.phase == "mesh"):
                raise Crash(f"killed after the {self.phase} checkpoint")

    runs: list[list[str]] = [[], [], []]
    with pytest.raises(Crash):
        register(cap, files, OPTS, lambda _f, s: runs[0].append(s),
                 checkpoint=CrashAfter(attempt(1), "poses"))
    with pytest.raises(Crash):
        register(cap, files, OPTS, lambda _f, s: runs[1].append(s),
                 checkpoint=CrashAfter(attempt(2), "mesh"))
    resumed = register(cap, files, OPTS, lambda _f, s: runs[2].append(s),
                       checkpoint=JobCheckpoint(attempt(3), "register"))

    def ran_sfm(msgs: list[str]) -> bool:
        return any(m.startswith(SFM_STAGES) for m in msgs)

    assert ran_sfm(runs[0]) and "meshing" not in runs[0]  # SfM, then the worker died
    assert not ran_sfm(runs[1]) and "poses from the checkpoint" in runs[1]
    assert "mesh from the checkpoint" not in runs[1] and "UV atlas" not in runs[1]
    assert not ran_sfm(runs[2]) and "mesh from the checkpoint" in runs[2], runs[2]
    assert "UV atlas" in runs[2]

    _same(resumed, register(cap, files, OPTS))  # an uninterrupted run, no checkpoint


def test_checkpoint_of_other_options_is_not_used(small_sfm: Path, tmp_path: Path) -> None:
    from acquisition.registration import resume

    cap = load(small_sfm)
    other = RegistrationOptions(**{**OPTS.to_params(), "hull_resolution": 40})
    assert resume.fingerprint(cap, OPTS) != resume.fingerprint(cap, other)
    assert resume.fingerprint(cap, OPTS) == resume.fingerprint(load(small_sfm), OPTS)
