"""The runner on a LocalCluster whose workers have several threads (no HTTP)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from service.executor import DaskExecutor
from service.runner import JobRunner
from service.settings import Settings
from storage import jobs as jobrepo
from storage import migrate
from storage.db import Database
from tests.integration.conftest import wait_for

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def runner(tmp_path_factory: pytest.TempPathFactory) -> Iterator[JobRunner]:
    root = tmp_path_factory.mktemp("runner")
    settings = Settings(data_dir=root, job_modules="tests.support.jobkinds", dask_workers=1,
                        dask_threads_per_worker=2, job_heartbeat_s=0.5, job_lease_timeout_s=4,
                        runner_poll_s=0.1)  # type: ignore[call-arg]
    migrate.upgrade(settings.db_url)
    executor = DaskExecutor(n_workers=1, threads_per_worker=2, local_directory=str(root / "dask"))
    r = JobRunner(settings, Database(settings.db_url), executor)
    r.start()
    yield r
    r.stop()
    executor.close()


def run(runner: JobRunner, kind: str, **params: object) -> dict[str, object]:
    with runner.db.session() as s:
        job_id = jobrepo.create_job(s, kind, params=params).id
    runner.wake()

    def final() -> dict[str, object] | None:
        with runner.db.session() as s:
            j = jobrepo.get_job(s, job_id)
            return {"state": j.state, "result": j.result} if j.state in ("succeeded", "failed") else None

    return wait_for(final, 120, what=f"{kind} job")  # type: ignore[no-any-return]


def test_blas_threads_equal_the_workers_threads(runner: JobRunner) -> None:
    # the nanny starts workers with OPENBLAS_NUM_THREADS=1 whatever their threads; the
    # job pins BLAS/OpenMP to the two threads the worker was given
    out = run(runner, "test.threads")
    assert out["state"] == "succeeded", out
    res = out["result"]
    assert isinstance(res, dict) and res["worker_threads"] == res["ctx_threads"] == 2
    blas = {k: v for k, v in res["pools"].items() if k.startswith("blas")}
    assert blas and set(blas.values()) == {2}, res["pools"]
