"""The whole service killed in the middle of a fit, then started again on the same data.

``matacq serve`` runs as a real subprocess with its own local Dask cluster. It is killed
with SIGKILL (the API process and every worker it started, as a power cut would) while an
SSF fit is between sweeps with a checkpoint written. A new ``matacq serve`` on the same
data folder and database must requeue the fit (its worker is gone), resume it from the
checkpoint, and publish a material as good as an uninterrupted fit of the same capture
with the same parameters.
"""

from __future__ import annotations

import re
import signal
import time
from pathlib import Path
from typing import Any

import psutil
import pytest

from acquisition.synthetic import render_capture
from service.client import Client
from tests.support.server import ADMIN, ServeProcess

#: small enough to finish in a few minutes here, long enough to be killed between sweeps
SSF = {"model": "ssf", "params": {"components": 4, "max_iter": 12, "tol": 0.0}}
ENV = {"MATACQ_JOB_LEASE_TIMEOUT_S": "6", "MATACQ_JOB_HEARTBEAT_S": "1",
       "MATACQ_JOB_RETRY_BACKOFF_S": "0", "MATACQ_LOG_LEVEL": "info"}


def _kill_everything(srv: ServeProcess) -> int:
    """SIGKILL the API process and all its descendants at once; the number killed."""
    procs = [srv.ps, *srv.ps.children(recursive=True)]
    for p in procs:
        try:
            p.send_signal(signal.SIGKILL)
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(procs, timeout=30)
    srv.log.close()
    return len(procs)


def _iteration(job: dict[str, Any]) -> int:
    found = re.search(r"(\d+) of at most", job.get("message") or "")
    return int(found.group(1)) if found else 0


def _wait(c: Client, job_id: str, until: Any, timeout: float, what: str) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = c.job(job_id)
        if until(job):
            return job
        if job["state"] in ("failed", "cancelled"):
            raise AssertionError(f"{what}: job {job_id} ended {job['state']}: {job['error']}")
        time.sleep(0.5)
    raise AssertionError(f"{what}: not within {timeout:.0f} s; last {job}; "
                         f"all: {[(j['kind'], j['state'], j['message']) for j in c.jobs()]}")


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_service_killed_mid_fit_ends_with_the_uninterrupted_material(tmp_path: Path) -> None:
    capture = tmp_path / "capture"
    render_capture("dome", capture, size="tiny", seed=5, geometry="rig")
    data = tmp_path / "data"
    data.mkdir()

    srv = ServeProcess(data, **ENV)
    try:
        with Client(srv.url, ADMIN) as c:
            cap = c.upload_capture(capture)
            commit = c.commit(cap["id"], {"register": {"atlas_resolution": 128}, "fits": [SSF]})
            fit_id = commit["jobs"][-1]
            assert c.job(fit_id)["kind"] == "fit"
            running = _wait(c, fit_id, lambda j: j["state"] == "running" and _iteration(j) >= 2,
                            900, "the fit to pass its second iteration")
    except BaseException:
        srv.stop()
        raise
    killed = _kill_everything(srv)
    assert killed >= 2, "the API process and at least one Dask worker"
    assert running["attempts"] == 1

    srv = ServeProcess(data, **ENV)
    try:
        with Client(srv.url, ADMIN) as c:
            resumed = _wait(c, fit_id, lambda j: j["state"] == "succeeded", 900,
                            "the interrupted fit to finish after the restart")
            assert resumed["attempts"] == 2, resumed
            # The same fit again, uninterrupted, on the same extracted samples.
            again = c.queue_fit(cap["id"], SSF["model"], SSF["params"])
            plain = _wait(c, again["id"], lambda j: j["state"] == "succeeded", 900,
                          "the uninterrupted fit")
            materials = {m["id"] for m in c.materials(capture_id=cap["id"])}
    finally:
        srv.stop()

    a, b = resumed["result"], plain["result"]
    print("resumed", a["heldout"], "uninterrupted", b["heldout"])
    print("early stopping of the uninterrupted fit", b.get("early_stopping"))
    # The checkpoint holds the whole state after a sweep and the sweeps are deterministic
    # (threads pinned), so the resumed fit matches the uninterrupted one: measured equal to
    # the last digit (held-out SER 0.15379147461 both); the tolerance is 1e-6 relative.
    assert a["heldout"]["ser"] == pytest.approx(b["heldout"]["ser"], rel=1e-6), (a, b)
    assert a["train"]["ser"] == pytest.approx(b["train"]["ser"], rel=1e-6), (a, b)
    assert a["heldout"]["ser"] < 0.3, a
    assert {fit_id, again["id"]} <= materials, materials
