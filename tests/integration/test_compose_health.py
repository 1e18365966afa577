"""The compose file's healthchecks, run for real: each service's check command, as written in
docker/compose.yaml, against the process that service runs (its command, on free loopback
ports). A check passes on a live process and fails once the process is gone."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from tests.integration.conftest import Deployment, free_port, stop_process_groups, wait_for

ROOT = Path(__file__).resolve().parents[2]
SERVICES = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())["services"]

pytestmark = pytest.mark.slow


def check_command(service: str, ports: dict[int, int]) -> list[str]:
    """The service's healthcheck test as argv, with this venv's python and ports moved."""
    test = SERVICES[service]["healthcheck"]["test"]
    assert test[0] == "CMD", test
    argv = [sys.executable if a == "python" else a for a in test[1:]]
    return [_move_ports(a, ports) for a in argv]


def _move_ports(arg: str, ports: dict[int, int]) -> str:
    for old, new in ports.items():
        arg = re.sub(rf"(?<=[:]){old}\b", str(new), arg)
        arg = re.sub(rf"^{old}$", str(new), arg)
    return arg


def healthy(argv: list[str]) -> bool:
    return subprocess.run(argv, capture_output=True, timeout=30).returncode == 0


@pytest.fixture
def dask_cluster(tmp_path: Path) -> Iterator[dict[str, object]]:
    """The scheduler and one worker, started with compose's commands on free ports."""
    dask = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    assert dask
    ports = {8786: free_port(), 8787: free_port(), 8789: free_port()}
    procs: dict[str, subprocess.Popen[bytes]] = {}

    def spawn(service: str, extra: list[str]) -> None:
        cmd = [_move_ports(a, ports) for a in SERVICES[service]["command"]]
        assert cmd[0] == "dask"
        cmd = [dask, *cmd[1:], *extra]
        cmd = [a.replace("tcp://scheduler:", "tcp://127.0.0.1:") for a in cmd]
        cmd = ["127.0.0.1" if a == "0.0.0.0" else a for a in cmd]
        log = open(tmp_path / f"{service}.log", "wb")
        procs[service] = subprocess.Popen(cmd, stdout=log, stderr=log, start_new_session=True,
                                          cwd=tmp_path, env={**os.environ,
                                          **(SERVICES[service].get("environment") or {})})

    spawn("scheduler", [])
    spawn("worker1", ["--host", "127.0.0.1", "--local-directory", str(tmp_path / "dask")])
    yield {"ports": ports, "procs": procs, "logs": tmp_path}
    stop_process_groups(procs.values())


def test_dask_healthchecks_follow_the_processes(dask_cluster: dict[str, object]) -> None:
    ports = dask_cluster["ports"]
    procs = dask_cluster["procs"]
    assert isinstance(ports, dict) and isinstance(procs, dict)
    for service in ("scheduler", "worker1"):
        argv = check_command(service, ports)
        assert any(str(ports[8787 if service == "scheduler" else 8789]) in a for a in argv)
        wait_for(lambda argv=argv: healthy(argv), 90, interval=0.5, what=f"{service} healthy")
    # the worker's check fails once its process is gone, and so does the scheduler's
    for service in ("worker1", "scheduler"):
        os.killpg(procs[service].pid, signal.SIGKILL)
        procs[service].wait(20)
        assert not healthy(check_command(service, ports)), service


def test_api_healthcheck_reads_healthz(embedded: Deployment) -> None:
    port = int(embedded.base_url.rsplit(":", 1)[1])
    argv = check_command("api", {8000: port})
    assert any("/healthz" in a for a in argv)
    assert healthy(argv)
    assert not healthy(check_command("api", {8000: free_port()}))  # nothing listens there
