"""Real deployments on loopback: the embedded default and the scaled-out one.

* embedded: SQLite + the LocalCluster that the app starts itself;
* scaled: the real PostgreSQL server + a ``dask scheduler`` process + two
  ``dask worker`` processes (no nanny, so ``kill -9`` really removes a worker).

Each runs the real ASGI app under uvicorn on a free port.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn

from tests.conftest import PgDatabases

ADMIN = "test-admin-secret"
VENV_BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def stop_process_groups(procs: Iterable[subprocess.Popen[Any]], grace_s: float = 20.0) -> None:
    """SIGTERM every process group still running, then SIGKILL whatever outlives ``grace_s``."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)


def wait_for(pred: Callable[[], Any], timeout: float = 60.0, interval: float = 0.1,
             what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


class ServerThread:
    def __init__(self, app: Any, port: int) -> None:
        cfg = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on")
        self.server = uvicorn.Server(cfg)
        self.thread = threading.Thread(target=self.server.run, name=f"uvicorn-{port}", daemon=True)

    def start(self) -> None:
        self.thread.start()
        wait_for(lambda: self.server.started or not self.thread.is_alive(), 120, what="uvicorn")
        if not self.server.started:
            raise RuntimeError("uvicorn did not start (see the log above)")

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(60)


@dataclass
class Deployment:
    kind: str
    env: dict[str, str]
    make_app: Callable[[], Any]
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    server: ServerThread | None = None
    port: int = 0
    app: Any = None
    restart_worker: Callable[[], None] | None = None

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def services(self) -> Any:
        return self.app.state.services

    def start(self) -> None:
        self.port = free_port()
        self.app = self.make_app()
        self.server = ServerThread(self.app, self.port)
        self.server.start()

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None

    def client(self, token: str | None = ADMIN, timeout: float = 30.0) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout)

    def worker_pids(self) -> dict[str, int]:
        return dict(self.services.executor.client.run(os.getpid))

    def job(self, job_id: str) -> dict[str, Any]:
        with self.client() as c:
            r = c.get(f"/v1/jobs/{job_id}")
            r.raise_for_status()
            return dict(r.json())

    def wait_state(self, job_id: str, states: set[str], timeout: float = 60) -> dict[str, Any]:
        return dict(wait_for(lambda: (j := self.job(job_id))["state"] in states and j, timeout,
                             what=f"job {job_id} in {states}"))

    def submit(self, kind: str, **body: Any) -> dict[str, Any]:
        with self.client() as c:
            r = c.post("/v1/jobs", json={"kind": kind, **body})
            assert r.status_code == 201, r.text
            return dict(r.json())


def _settings_env(data_dir: Path, **extra: str) -> dict[str, str]:
    return {
        "MATACQ_DATA_DIR": str(data_dir),
        "MATACQ_JOB_MODULES": "tests.support.jobkinds",
        "MATACQ_ADMIN_TOKEN": ADMIN,
        "MATACQ_JOB_HEARTBEAT_S": "0.5",
        "MATACQ_JOB_LEASE_TIMEOUT_S": "4",
        "MATACQ_JOB_RETRY_BACKOFF_S": "0.2",
        "MATACQ_RUNNER_POLL_S": "0.1",
        "MATACQ_PROGRESS_INTERVAL_S": "0.05",
        "MATACQ_DASK_WORKERS": "2",
        **extra,
    }


def _app_factory(env: dict[str, str]) -> Callable[[], Any]:
    def make() -> Any:
        from service.app import create_app
        from service.settings import Settings

        fields = {k[len("MATACQ_"):].lower(): v for k, v in env.items()}
        return create_app(Settings(**fields))  # type: ignore[arg-type]

    return make


@pytest.fixture(scope="session")
def embedded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    env = _settings_env(tmp_path_factory.mktemp("embedded"))
    dep = Deployment("embedded", env, _app_factory(env))
    dep.start()
    yield dep
    dep.stop()


@pytest.fixture(scope="session")
def scaled(tmp_path_factory: pytest.TempPathFactory, pg: PgDatabases) -> Iterator[Deployment]:
    pg_url = pg.get("scaled")
    root = tmp_path_factory.mktemp("scaled")
    sched_file = root / "scheduler.json"
    dask_env = {**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "0"}
    dask = str(VENV_BIN / "dask") if (VENV_BIN / "dask").exists() else shutil.which("dask")
    assert dask, "the dask CLI is not installed"
    port = free_port()
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs = root / "logs"
    logs.mkdir()

    def spawn(name: str, *args: str) -> None:
        out = open(logs / f"{name}.log", "wb")
        procs[name] = subprocess.Popen([dask, *args], env=dask_env, stdout=out, stderr=out,
                                       start_new_session=True)

    spawn("scheduler", "scheduler", "--host", "127.0.0.1", "--port", str(port),
          "--no-dashboard", "--scheduler-file", str(sched_file))
    wait_for(sched_file.exists, 60, what="dask scheduler")
    address = json.loads(sched_file.read_text())["address"]
    n = [0]

    def add_worker() -> None:
        n[0] += 1
        spawn(f"worker{n[0]}", "worker", address, "--nthreads", "1", "--no-nanny",
              "--no-dashboard", "--name", f"w{n[0]}", "--local-directory", str(root / "dask"))

    add_worker()
    add_worker()
    env = _settings_env(root / "data", MATACQ_DATABASE_URL=pg_url, MATACQ_DASK_SCHEDULER=address)
    dep = Deployment("scaled", env, _app_factory(env), procs=procs, restart_worker=add_worker)
    dep.start()
    wait_for(lambda: len(dep.worker_pids()) == 2, 60, what="two dask workers")
    yield dep
    dep.stop()
    stop_process_groups(procs.values())


def sse_events(client: httpx.Client, url: str, stop: Callable[[str, Any], bool],
               timeout: float = 60, on_open: Callable[[], None] | None = None) -> list[tuple[str, Any]]:
    """Read server-sent events until ``stop(event, data)`` is true or the stream ends."""
    events: list[tuple[str, Any]] = []
    with client.stream("GET", url, timeout=httpx.Timeout(timeout, read=timeout)) as r:
        assert r.status_code == 200, r.read()
        assert r.headers["content-type"].startswith("text/event-stream")
        name, data = "message", []
        opened = False
        for line in r.iter_lines():
            if line.startswith(":"):
                continue
            if line.startswith("event:"):
                name = line[6:].strip()
            elif line.startswith("data:"):
                data.append(line[5:].strip())
            elif line == "" and data:
                payload = json.loads("\n".join(data))
                events.append((name, payload))
                if not opened and on_open is not None:
                    opened = True
                    on_open()
                if stop(name, payload):
                    break
                name, data = "message", []
    return events
