"""The job system on both deployments, through the real HTTP API and real processes."""

from __future__ import annotations

import json
import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest

from storage import jobs as jobrepo
from storage.db import Database
from storage.models import Job, utcnow
from tests.integration.conftest import Deployment, sse_events, wait_for

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module", params=["embedded", pytest.param("scaled", marks=pytest.mark.postgres)])
def dep(request: pytest.FixtureRequest) -> Deployment:
    return request.getfixturevalue(request.param)  # type: ignore[no-any-return]


def test_lifecycle_with_progress_over_sse(dep: Deployment) -> None:
    job = dep.submit("test.sleep", params={"steps": 8, "delay": 0.25, "force": True})
    with dep.client() as c:
        events = sse_events(c, f"/v1/jobs/{job['id']}/events", lambda n, d: n == "end")
    names = [n for n, _ in events]
    assert names[0] == "snapshot" and names[-1] == "end"
    states = [d["state"] for n, d in events if n in ("snapshot", "job")]
    assert "running" in states and states[-1] == "succeeded"
    progress = [d["progress"] for n, d in events if n == "job" and d["state"] == "running"]
    inner = [p for p in progress if 0 < p < 1]
    assert len(set(inner)) >= 2 and inner == sorted(inner), progress
    final = dep.job(job["id"])
    assert final["result"]["steps"] == 8 and final["attempts"] == 1


def test_global_event_stream_sees_every_change(dep: Deployment) -> None:
    ids: list[str] = []

    def submit() -> None:
        # long enough (≈ 1.2 s running) that the 0.25 s poll cannot coalesce "running" away
        ids.append(dep.submit("test.sleep", params={"steps": 4, "delay": 0.3, "force": True})["id"])

    with dep.client() as c:
        events = sse_events(
            c, "/v1/jobs/events",
            lambda n, d: n == "job" and bool(ids) and d["id"] == ids[0] and d["state"] == "succeeded",
            on_open=submit,
        )
    assert events[0][0] == "snapshot" and isinstance(events[0][1], list)
    mine = [d["state"] for n, d in events if n == "job" and d["id"] == ids[0]]
    assert mine[-1] == "succeeded" and "running" in mine


def test_cancel_queued_job_never_runs(dep: Deployment) -> None:
    blocker = dep.submit("test.sleep", params={"steps": 10, "delay": 0.2})
    child = dep.submit("test.sleep", params={"steps": 1}, parents=[blocker["id"]])
    with dep.client() as c:
        r = c.post(f"/v1/jobs/{child['id']}/cancel")
        assert r.status_code == 200 and r.json()["state"] == "cancelled"
        assert c.post(f"/v1/jobs/{child['id']}/cancel").status_code == 409
    dep.wait_state(blocker["id"], {"succeeded"})
    assert dep.job(child["id"])["attempts"] == 0


def test_cancel_running_job(dep: Deployment) -> None:
    job = dep.submit("test.sleep", params={"steps": 400, "delay": 0.05})
    dep.wait_state(job["id"], {"running"})
    with dep.client() as c:
        r = c.post(f"/v1/jobs/{job['id']}/cancel")
        assert r.status_code == 200 and r.json()["cancel_requested"]
    final = dep.wait_state(job["id"], {"cancelled", "succeeded"}, timeout=30)
    assert final["state"] == "cancelled" and final["result"] is None


def test_raising_job_fails_with_traceback_summary(dep: Deployment) -> None:
    job = dep.submit("test.fail", max_attempts=3)
    final = dep.wait_state(job["id"], {"failed", "succeeded"})
    assert final["state"] == "failed" and final["attempts"] == 1  # a bug does not fix itself
    assert final["error"].startswith("ValueError: boom in")
    assert "in inner" in final["error"] and "jobkinds.py" in final["error"]


def test_bad_input_fails_at_once(dep: Deployment) -> None:
    job = dep.submit("test.bad_input", max_attempts=5)
    final = dep.wait_state(job["id"], {"failed", "succeeded"})
    assert final["attempts"] == 1 and final["error"] == "bad input: image 3 has no exposure time"
    assert final["error_kind"] == "input"


def test_retryable_error_runs_again(dep: Deployment) -> None:
    job = dep.submit("test.flaky", params={"fail_times": 2}, max_attempts=3)
    final = dep.wait_state(job["id"], {"failed", "succeeded"})
    assert final["state"] == "succeeded" and final["attempts"] == 3 and final["result"]["attempt"] == 3


def test_retry_resumes_from_checkpoint(dep: Deployment) -> None:
    job = dep.submit("test.checkpoint", params={"n": 5}, max_attempts=2)
    final = dep.wait_state(job["id"], {"failed", "succeeded"})
    assert final["state"] == "succeeded"
    assert final["result"] == {"resumed_from": 2, "attempt": 2}


def test_manual_retry_of_failed_job(dep: Deployment) -> None:
    job = dep.submit("test.flaky", params={"fail_times": 1}, max_attempts=1)
    assert dep.wait_state(job["id"], {"failed", "succeeded"})["state"] == "failed"
    with dep.client() as c:
        r = c.post(f"/v1/jobs/{job['id']}/retry")
        assert r.status_code == 200 and r.json()["state"] == "queued"
    assert dep.wait_state(job["id"], {"failed", "succeeded"})["state"] == "succeeded"


def test_hundred_concurrent_jobs_run_exactly_once(dep: Deployment, tmp_path: Path) -> None:
    log = tmp_path / "runs.log"
    log.touch()

    def post(_: int) -> str:
        return str(dep.submit("test.record", params={"log": str(log)})["id"])

    with ThreadPoolExecutor(8) as pool:
        ids = list(pool.map(post, range(100)))
    assert len(set(ids)) == 100

    def all_done() -> bool:
        with dep.client() as c:
            r = c.get("/v1/jobs", params={"kind": "test.record", "state": "succeeded", "limit": 1})
            return int(r.json()["total"]) >= len(set(ids) | done_before)

    done_before: set[str] = set()
    with Database(dep.services.settings.db_url).session() as s:
        from sqlalchemy import select

        done_before = set(s.scalars(select(Job.id).where(Job.kind == "test.record",
                                                           Job.state == "succeeded")))
    wait_for(all_done, 180, interval=0.5, what="100 jobs")
    runs = [json.loads(line) for line in log.read_text().splitlines()]
    assert sorted(r["job"] for r in runs) == sorted(ids)  # each ran exactly once
    with Database(dep.services.settings.db_url).session() as s:
        for jid in ids:
            arts = jobrepo.artifacts_of(s, jid)
            assert [a.name for a in arts] == ["out.json"]


def test_kill_minus_nine_worker_mid_job(dep: Deployment, tmp_path: Path) -> None:
    log = tmp_path / "kill.log"
    job = dep.submit("test.record", params={"log": str(log), "delay": 6.0}, max_attempts=3)
    running = dep.wait_state(job["id"], {"running"})
    wait_for(log.exists, 20, what="the job to start")
    victim = running["worker"]
    pid = dep.worker_pids()[victim]
    os.kill(pid, signal.SIGKILL)
    final = dep.wait_state(job["id"], {"succeeded", "failed"}, timeout=120)
    assert final["state"] == "succeeded", final
    assert final["attempts"] == 2
    runs = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["attempt"] for r in runs] == [1, 2] and runs[0]["pid"] == pid
    assert [(a["name"]) for a in final["artifacts"]] == ["out.json"]  # published once
    with Database(dep.services.settings.db_url).session() as s:
        assert [a.attempt for a in jobrepo.artifacts_of(s, job["id"])] == [2]
    if dep.restart_worker is not None:  # keep two workers for the tests after this one
        dep.restart_worker()
    wait_for(lambda: len(dep.worker_pids()) == 2, 60, what="two workers again")


def test_restart_with_queued_and_orphaned_jobs(dep: Deployment, tmp_path: Path) -> None:
    dep.stop()
    db = Database(dep.services.settings.db_url)
    with db.session() as s:
        queued = [jobrepo.create_job(s, "test.sleep", params={"steps": 2, "delay": 0.05}).id
                  for _ in range(3)]
        orphan = jobrepo.create_job(s, "test.sleep", params={"steps": 1}, max_attempts=3)
        orphan.state, orphan.attempts, orphan.worker = "running", 1, "tcp://127.0.0.1:9"
        orphan.heartbeat_at = utcnow()
        orphan_id = orphan.id
    dep.start()
    for jid in queued:
        assert dep.wait_state(jid, {"succeeded", "failed"})["state"] == "succeeded"
    final = dep.wait_state(orphan_id, {"succeeded", "failed"})
    assert final["state"] == "succeeded" and final["attempts"] == 2




LEASE_S = 4.0  # MATACQ_JOB_LEASE_TIMEOUT_S of both deployments


def _runs(log: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


def _kill_holder(log: Path, seconds: float = 30.0) -> int:
    """Kill the worker of the job that logged to ``log`` while it still holds the GIL. Its
    pid comes from the job's log: a worker holding the GIL cannot answer ``client.run``."""
    run = wait_for(lambda: _runs(log), 60, what="the job to hold the GIL")[0]
    time.sleep(0.5)
    os.kill(int(run["pid"]), signal.SIGKILL)
    assert time.time() - float(run["t"]) < seconds / 2  # well inside the hold
    return int(run["pid"])


def _two_workers_again(dep: Deployment) -> None:
    if dep.restart_worker is not None:
        dep.restart_worker()
    wait_for(lambda: len(dep.worker_pids()) == 2, 60, what="two workers again")


def test_job_holding_the_gil_for_three_leases_keeps_its_lease(dep: Deployment) -> None:
    # Native code that never releases the GIL starves the attempt's own heartbeat thread;
    # the runner sees the task running on a live worker and keeps the lease.
    job = dep.submit("test.hold_gil", params={"seconds": 3 * LEASE_S}, max_attempts=3)
    final = dep.wait_state(job["id"], {"succeeded", "failed"}, timeout=90)
    assert final["state"] == "succeeded", final
    assert final["attempts"] == 1 and final["error"] is None
    # it really blocked every other Python thread of the worker for 3 leases
    assert final["result"]["probe_max_gap_s"] >= 3 * LEASE_S * 0.95, final["result"]


def test_worker_dying_while_holding_the_gil_is_retried(dep: Deployment, tmp_path: Path) -> None:
    log = tmp_path / "gil-kill.log"
    job = dep.submit("test.hold_gil", params={"seconds": 30, "hold_attempts": 1, "log": str(log)},
                     max_attempts=3)
    pid = _kill_holder(log)
    final = dep.wait_state(job["id"], {"succeeded", "failed"}, timeout=60)
    assert final["state"] == "succeeded" and final["attempts"] == 2, final
    assert [(r["attempt"], r["pid"] == pid) for r in _runs(log)] == [(1, True), (2, False)]
    _two_workers_again(dep)


def test_cancel_reaches_an_inner_loop_within_seconds(dep: Deployment) -> None:
    job = dep.submit("test.spin", params={"seconds": 60})
    wait_for(lambda: dep.job(job["id"])["message"] == "spinning", 30, what="the job to spin")
    t0 = time.monotonic()
    with dep.client() as c:
        assert c.post(f"/v1/jobs/{job['id']}/cancel").status_code == 200
    final = dep.wait_state(job["id"], {"cancelled", "succeeded", "failed"}, timeout=30)
    took = time.monotonic() - t0
    assert final["state"] == "cancelled" and final["attempts"] == 1, final
    assert took < 5, took  # heartbeat 0.5 s: seen at once, not after 60 s


def test_cancelled_job_whose_worker_dies_stays_cancelled(dep: Deployment, tmp_path: Path) -> None:
    # cancelled while native code holds the GIL (it cannot see the flag), then its worker dies
    log = tmp_path / "cancel-kill.log"
    job = dep.submit("test.hold_gil", params={"seconds": 30, "log": str(log)}, max_attempts=3)
    wait_for(lambda: _runs(log), 30, what="the job to hold the GIL")
    with dep.client() as c:
        r = c.post(f"/v1/jobs/{job['id']}/cancel")
        assert r.status_code == 200 and r.json()["state"] == "running", r.text
    _kill_holder(log)
    final = dep.wait_state(job["id"], {"cancelled", "succeeded", "failed"}, timeout=60)
    assert final["state"] == "cancelled" and final["attempts"] == 1, final
    _two_workers_again(dep)
    time.sleep(2)  # several runner sweeps later it has still not been requeued
    again = dep.job(job["id"])
    assert (again["state"], again["attempts"]) == ("cancelled", 1) and len(_runs(log)) == 1


def test_worker_killed_inside_an_inner_task_is_retried(dep: Deployment) -> None:
    # The job's own worker lives; the inner task's worker dies (KilledWorker out of the
    # job's future): infrastructure, so the job runs again instead of failing as a bug.
    job = dep.submit("test.inner_worker_dies", max_attempts=3)
    final = dep.wait_state(job["id"], {"succeeded", "failed"}, timeout=90)
    assert final["state"] == "succeeded" and final["attempts"] == 2, final
    assert final["result"]["inner"] == 3
    _two_workers_again(dep)


def test_finished_job_is_published_while_another_job_runs(dep: Deployment) -> None:
    # A job that ran inner Dask tasks (the SSF fit) gave up its worker slot; two long jobs
    # take both slots. It must be published when it ends, not when a slot frees up.
    short = dep.submit("test.secede", params={"delay": 2.0})
    wait_for(lambda: dep.job(short["id"])["message"] == "seceded", 30, what="the job to secede")
    longs = [dep.submit("test.sleep", params={"steps": 120, "delay": 0.5}) for _ in range(2)]
    for j in longs:
        dep.wait_state(j["id"], {"running"}, timeout=30)
    final = dep.wait_state(short["id"], {"succeeded", "failed"}, timeout=60)
    assert final["state"] == "succeeded" and final["result"] == {"inner": 2}, final
    assert final["attempts"] == 1, final
    others = [dep.job(j["id"]) for j in longs]
    assert [j["state"] for j in others] == ["running", "running"], (
        final, [(j["started_at"], j["finished_at"], j["worker"]) for j in others])
    with dep.client() as c:
        for j in longs:
            c.post(f"/v1/jobs/{j['id']}/cancel")
    for j in longs:
        dep.wait_state(j["id"], {"cancelled", "succeeded"}, timeout=30)


def test_blas_threads_pinned_to_the_workers_threads(dep: Deployment) -> None:
    final = dep.wait_state(dep.submit("test.threads")["id"], {"succeeded", "failed"})
    res = final["result"]
    assert res["worker_threads"] == res["ctx_threads"] == 1
    blas = {k: v for k, v in res["pools"].items() if k.startswith("blas")}
    assert blas and set(blas.values()) == {1}, res["pools"]
