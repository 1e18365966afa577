"""A commit is one transaction: a real ``matacq serve`` process that dies between marking
the capture committed and writing its job chain leaves either no commit or the whole chain,
on SQLite and on PostgreSQL; after a restart the capture commits normally.

Two ways to die at a known point: the process exits (``os._exit``) right after the jobs were
added and before the transaction commits (``tests.support.crash_before_commit``, loaded
into the service like a job module), and, on PostgreSQL without any instrumentation, the
test holds a lock on the jobs table so that the commit's first job insert waits, and
kills the service with SIGKILL while it waits.
"""

from __future__ import annotations

import signal
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import psutil
import pytest
from sqlalchemy import create_engine, text

from acquisition.registration.options import RegistrationOptions
from tests.conftest import PgDatabases
from tests.integration.conftest import wait_for
from tests.support import crash_before_commit
from tests.support.captures import tiny_capture, upload_all
from tests.support.server import ADMIN, ServeProcess

pytestmark = pytest.mark.slow

OPTIONS = {"stages": ["validate", "register", "extract"],
           "register": {"atlas_resolution": 64, "mvs": False},
           "extract": {"holdout_fraction": 0.25, "dense": False},
           "fits": [{"model": "ssf", "params": {"components": 2, "max_iter": 2}}]}
CHAIN = ["validate", "register", "extract", "fit"]


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_env(request: pytest.FixtureRequest) -> dict[str, str]:
    """Settings for a fresh database of either dialect (SQLite lives in the data dir)."""
    if request.param == "sqlite":
        return {}
    pg: PgDatabases = request.getfixturevalue("pg")
    return {"MATACQ_DATABASE_URL": pg.get(f"commit_{uuid.uuid4().hex[:8]}")}


class Service:
    """``matacq serve`` subprocesses on one data dir and database, one at a time."""

    def __init__(self, data_dir: Path, env: dict[str, str]) -> None:
        self.data_dir, self.env = data_dir, env
        self.proc: ServeProcess | None = None

    def start(self, **extra: str) -> ServeProcess:
        env = {"MATACQ_JOB_MODULES": "tests.support.crash_before_commit",
               "MATACQ_RUNNER_POLL_S": "0.2", **self.env, **extra}
        self.proc = ServeProcess(self.data_dir, **env)
        return self.proc

    def kill(self) -> None:
        """SIGKILL the API process and then its Dask workers (nothing shuts down cleanly)."""
        assert self.proc is not None
        children = self.proc.ps.children(recursive=True)
        self.proc.proc.send_signal(signal.SIGKILL)
        self.proc.proc.wait(30)
        self.reap(children)

    def died(self, code: int) -> None:
        """The API process exited on its own with ``code``; its workers are killed."""
        assert self.proc is not None
        children = self.proc.ps.children(recursive=True)
        assert self.proc.proc.wait(60) == code
        self.reap(children)

    def reap(self, children: list[psutil.Process]) -> None:
        for ch in children:
            try:
                ch.kill()
            except psutil.NoSuchProcess:
                pass
        psutil.wait_procs(children, timeout=30)
        assert self.proc is not None
        self.proc.log.close()
        self.proc = None

    def stop(self) -> None:
        if self.proc is not None:
            children = self.proc.ps.children(recursive=True)
            self.proc.stop()
            self.reap(children)


@pytest.fixture
def service(tmp_path: Path, db_env: dict[str, str]) -> Iterator[Service]:
    svc = Service(tmp_path / "data", db_env)
    yield svc
    svc.stop()


def uploaded_capture(c: httpx.Client, root: Path) -> str:
    manifest = tiny_capture(root, seed=7)
    r = c.post("/v1/captures", json=manifest)
    assert r.status_code == 201, r.text
    upload_all(c, r.json(), root)
    return str(r.json()["id"])


def jobs_of(c: httpx.Client, cap_id: str) -> list[dict[str, Any]]:
    r = c.get("/v1/jobs", params={"capture_id": cap_id})
    assert r.status_code == 200, r.text
    return list(r.json()["items"])


def commit_in_background(url: str, cap_id: str) -> threading.Thread:
    """POST the commit from a thread: the service dies under it, so no answer comes."""
    def post() -> None:
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {ADMIN}"},
                          timeout=120) as c:
            try:
                c.post(f"/v1/captures/{cap_id}/commit", json=OPTIONS)
            except httpx.HTTPError:
                pass  # the connection drops when the process dies

    t = threading.Thread(target=post, daemon=True)
    t.start()
    return t


def assert_not_committed_then_commit_whole_chain(service: Service, cap_id: str) -> None:
    """After a restart: nothing of the crashed commit is left, and a commit writes the whole
    chain and wakes the runner (which would look for work only in 10 minutes by itself)."""
    with service.start(MATACQ_RUNNER_POLL_S="600").client() as c:
        cap = c.get(f"/v1/captures/{cap_id}").json()
        assert cap["state"] == "uploading", "the capture was committed without its jobs"
        assert jobs_of(c, cap_id) == []
        r = c.post(f"/v1/captures/{cap_id}/commit", json=OPTIONS)
        assert r.status_code == 202, r.text
        ids = r.json()["jobs"]
        assert c.get(f"/v1/captures/{cap_id}").json()["state"] == "committed"
        assert c.post(f"/v1/captures/{cap_id}/commit", json=OPTIONS).status_code == 409
        assert_whole_chain(c, cap_id, ids)
        job = wait_for(lambda: (j := c.get(f"/v1/jobs/{ids[0]}").json())["state"] in {
            "succeeded", "failed"} and j, 60, what="the validate job")
        assert job["state"] == "succeeded", job["error"]


def assert_whole_chain(c: httpx.Client, cap_id: str, ids: list[str]) -> None:
    jobs = {j["id"]: j for j in jobs_of(c, cap_id)}
    assert set(jobs) == set(ids)
    chain = [jobs[i] for i in ids]
    assert [j["kind"] for j in chain] == CHAIN
    assert [j["parents"] for j in chain] == [[], [ids[0]], [ids[1]], [ids[2]]]
    # the rows hold what the client gave (the jobs fill in the defaults) ...
    assert chain[1]["params"] == OPTIONS["register"]
    assert chain[2]["params"] == OPTIONS["extract"]
    assert chain[3]["params"] == {"model": "ssf", "params": {"components": 2, "max_iter": 2}}
    # ... and the register job builds exactly these options from its row
    assert RegistrationOptions.from_params(chain[1]["params"]) == RegistrationOptions(
        atlas_resolution=64, mvs=False)


def test_a_process_dying_inside_commit_leaves_no_commit(service: Service, tmp_path: Path) -> None:
    """The service exits after the commit's job rows were added, before the transaction
    commits: the capture is not committed, no job exists, and a second commit succeeds."""
    with service.start(**{crash_before_commit.ENV: "1"}).client() as c:
        cap_id = uploaded_capture(c, tmp_path / "capture")
        with pytest.raises(httpx.HTTPError):  # the process dies under the request
            c.post(f"/v1/captures/{cap_id}/commit", json=OPTIONS)
    service.died(crash_before_commit.EXIT_CODE)
    assert_not_committed_then_commit_whole_chain(service, cap_id)


@pytest.mark.postgres
def test_sigkill_while_the_commit_waits_to_insert_its_jobs(pg: PgDatabases, tmp_path: Path) -> None:
    """No instrumentation: the test locks the jobs table, so the commit (capture already
    updated in its transaction) waits on its first job insert; the service gets SIGKILL."""
    url = pg.get("commit_sigkill")
    service = Service(tmp_path / "data", {"MATACQ_DATABASE_URL": url})
    engine = create_engine(url, isolation_level="AUTOCOMMIT")
    try:
        with service.start().client() as c:
            cap_id = uploaded_capture(c, tmp_path / "capture")
        assert service.proc is not None
        with engine.connect() as lock, engine.connect() as probe:
            lock.execute(text("BEGIN"))
            lock.execute(text("LOCK TABLE jobs IN ACCESS EXCLUSIVE MODE"))
            commit_in_background(service.proc.url, cap_id)
            backend = wait_for(lambda: probe.scalar(text(
                "SELECT pid FROM pg_stat_activity WHERE datname = current_database() "
                "AND wait_event_type = 'Lock' AND query LIKE 'INSERT INTO jobs %'")), 60,
                what="the commit's job insert waiting on the lock")
            state = probe.scalar(text("SELECT state FROM captures WHERE id = :i"), {"i": cap_id})
            assert state == "uploading", "the capture was committed before its jobs were written"
            service.kill()
            lock.execute(text("ROLLBACK"))
            wait_for(lambda: not probe.scalar(text(
                "SELECT count(*) FROM pg_stat_activity WHERE pid = :p"), {"p": backend}), 60,
                what="the killed service's transaction to end")
        assert_not_committed_then_commit_whole_chain(service, cap_id)
    finally:
        service.stop()
        engine.dispose()
