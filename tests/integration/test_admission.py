"""Admission, priorities and worker health on a real LocalCluster (two workers × two threads,
2 GiB each, so 1.6 GiB admitted per worker) driven by the real runner (no HTTP)."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from typing import Any

import dask
import pytest

from service.executor import DaskExecutor
from service.runner import JobRunner
from service.settings import Settings
from storage import jobs as jobrepo
from storage import migrate
from storage.db import Database
from tests.integration.conftest import wait_for

pytestmark = pytest.mark.slow
GiB = 1 << 30
MiB = 1 << 20


@pytest.fixture(scope="module")
def runner(tmp_path_factory: pytest.TempPathFactory) -> Iterator[JobRunner]:
    root = tmp_path_factory.mktemp("admission")
    settings = Settings(data_dir=root, job_modules="tests.support.jobkinds", dask_workers=2,
                        dask_threads_per_worker=2, dask_memory_limit="2GiB", job_heartbeat_s=0.5,
                        job_lease_timeout_s=4, runner_poll_s=0.1)  # type: ignore[call-arg]
    migrate.upgrade(settings.db_url)
    executor = DaskExecutor(n_workers=2, threads_per_worker=2, memory_limit="2GiB",
                            local_directory=str(root / "dask"))
    from service.jobs import load_kinds

    executor.client.run(load_kinds, ["tests.support.jobkinds"])  # imports once, not mid-test
    r = JobRunner(settings, Database(settings.db_url), executor)
    r.start()
    yield r
    r.stop()
    executor.close()


def submit(runner: JobRunner, kind: str, **params: Any) -> str:
    with runner.db.session() as s:
        job_id = jobrepo.create_job(s, kind, params=params).id
    runner.wake()
    return job_id


def finals(runner: JobRunner, ids: list[str], timeout: float = 90) -> list[dict[str, Any]]:
    def done() -> list[dict[str, Any]] | None:
        with runner.db.session() as s:
            jobs = [jobrepo.get_job(s, j) for j in ids]
            if all(j.state in ("succeeded", "failed") for j in jobs):
                return [{"state": j.state, "result": j.result, "error": j.error,
                         "attempts": j.attempts, "message": j.message} for j in jobs]
            return None

    return wait_for(done, timeout, interval=0.2, what=f"{len(ids)} jobs")  # type: ignore[no-any-return]


def most_at_once(results: list[dict[str, Any]], per_worker: bool = False) -> int:
    """The most jobs that ran at the same time (on one worker, with ``per_worker``)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault(r["worker"] if per_worker else "", []).append(r)
    best = 0
    for rs in groups.values():
        for r in rs:
            best = max(best, sum(1 for o in rs if o["start"] <= r["start"] < o["end"]))
    return best


def test_a_job_too_big_for_every_worker_fails_at_once_with_its_estimate(runner: JobRunner) -> None:
    t0 = time.monotonic()
    [out] = finals(runner, [submit(runner, "test.hold", memory=3 * GiB, seconds=0)], timeout=30)
    assert time.monotonic() - t0 < 10
    assert out["state"] == "failed" and out["attempts"] == 0, out  # never ran, not retried
    err = out["error"]
    assert "too big for every worker" in err and "3.00 GiB" in err, err
    assert "the job's params.memory" in err  # how it was estimated
    assert "admits 1.60 GiB (80% of its 2.00 GiB memory limit" in err, err


def test_admitted_jobs_fit_in_each_workers_memory(runner: JobRunner) -> None:
    # 1 GiB jobs: one per worker at a time (two would be 2 GiB > 1.6 GiB admitted), although
    # each worker has two threads; 600 MiB jobs: two per worker.
    big = finals(runner, [submit(runner, "test.hold", memory=GiB, seconds=1.0)
                          for _ in range(4)])
    assert all(r["state"] == "succeeded" for r in big), big
    res = [r["result"] for r in big]
    assert most_at_once(res, per_worker=True) == 1 and len({r["worker"] for r in res}) == 2, res
    # best fit puts the second beside the first (the other worker's room stays whole)
    small = finals(runner, [submit(runner, "test.hold", memory=600 * MiB, seconds=1.0)
                            for _ in range(2)])
    assert most_at_once([r["result"] for r in small], per_worker=True) == 2


def test_seceding_jobs_keep_their_threads(runner: JobRunner) -> None:
    # The SSF fit secedes from the worker's pool (its inner tasks use the slot): Dask would
    # start every queued job on the freed threads; admission still counts the job's threads.
    ids = [submit(runner, "test.hold", memory=64 * MiB, threads=None, secede=True, seconds=1.0)
           for _ in range(4)]
    res = [r["result"] for r in finals(runner, ids)]
    assert most_at_once(res, per_worker=True) == 1 and len({r["worker"] for r in res}) == 2, res


def test_a_quick_job_committed_after_long_ones_starts_before_them(runner: JobRunner) -> None:
    blockers = [submit(runner, "test.hold", memory=64 * MiB, threads=None, seconds=1.0)
                for _ in range(2)]
    wait_for(lambda: runner.inflight >= 2, 30, what="both workers busy")
    longs = [submit(runner, "test.hold_long", memory=64 * MiB, threads=None, seconds=0.2)
             for _ in range(3)]
    quick = submit(runner, "test.hold_quick", memory=64 * MiB, threads=None, seconds=0.1)
    out = finals(runner, [*blockers, *longs, quick])
    starts = [r["result"]["start"] for r in out]
    # both blockers end together, so two slots free at once: the quick job is placed in
    # that first pass (beside one long job, which may start a few ms earlier); first in,
    # first out would start it fourth, after all three long ones
    assert starts[-1] < sorted(starts[2:5])[1], out


def test_a_queued_job_says_what_it_waits_for(runner: JobRunner) -> None:
    hogs = [submit(runner, "test.hold", memory=GiB, seconds=1.5) for _ in range(2)]
    wait_for(lambda: runner.inflight >= 2, 30, what="both workers busy")
    waiting = submit(runner, "test.hold", memory=GiB, seconds=0)

    def message() -> str | None:
        with runner.db.session() as s:
            j = jobrepo.get_job(s, waiting)
            return j.message if j.state == "queued" and "waiting" in j.message else None

    msg = wait_for(message, 10, what="the waiting message")
    assert msg == "queued: waiting for a worker with 1.00 GiB and 1 thread(s) free"
    assert all(r["state"] == "succeeded" for r in finals(runner, [*hogs, waiting]))


def _pids(runner: JobRunner) -> dict[str, int]:
    """Worker pids; {} while the scheduler still lists a worker that was just killed."""
    try:
        return dict(runner.executor.client.run(os.getpid))
    except OSError:
        return {}


def test_a_killed_worker_is_restarted(runner: JobRunner) -> None:
    ex = runner.executor
    assert ex.health()["status"] == "ok"
    before = _pids(runner)
    victim = sorted(before)[0]
    os.kill(before[victim], signal.SIGKILL)
    wait_for(lambda: len(p := _pids(runner)) == 2 and before[victim] not in p.values(), 60,
             what="the nanny to restart the worker")
    h = wait_for(lambda: (h := ex.health())["status"] == "ok" and h, 30, what="healthz ok")
    assert h["detail"].startswith("2 worker(s) of 2 expected at "), h
    assert "(2 thread(s) and 2.0 GiB)" in h["detail"], h


def test_a_worker_the_local_cluster_gave_up_on_is_replaced(runner: JobRunner) -> None:
    # A restart slower than distributed.deploy.lost-worker-timeout (15 s: a loaded machine,
    # memory pressure after an OOM kill) makes the LocalCluster close the nanny for good and
    # never start another; a timeout of 0 s reproduces that with one kill -9.
    ex = runner.executor
    assert ex.cluster is not None
    before = _pids(runner)
    with dask.config.set({"distributed.deploy.lost-worker-timeout": "0s"}):
        os.kill(before[sorted(before)[0]], signal.SIGKILL)
        h = wait_for(lambda: (h := ex.health())["status"] == "error" and h, 30, interval=0.05,
                     what="healthz to see the missing worker")
    assert h["detail"].startswith("degraded: 1 worker(s) of 2 expected"), h
    cluster = ex.cluster
    wait_for(lambda: ex.health()["status"] == "ok" and len(cluster.workers) == 2
             and len(_pids(runner)) == 2, 60, what="the worker to be replaced")
