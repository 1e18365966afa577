"""The Python client and the CLI's server verbs against the real service on loopback.

Network faults are real ones at the client's edge: a transport that forwards each request
to the real server and then, for some of them, drops the answer (the server did the work,
the client never heard), or refuses to connect. The upload must still end with every file
verified by the server, each byte sent at most once more than needed per fault.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from service.client import ApiError, Client, Retry, parse_sse
from tests.integration.conftest import ADMIN, Deployment
from tests.support.captures import VALIDATE_ONLY, tiny_capture, write_manifest


class Flaky(httpx.BaseTransport):
    """Forwards to the real server; every ``every``-th PATCH loses its answer after the
    server handled it, and every ``every``-th HEAD fails to connect."""

    def __init__(self, every: int = 3) -> None:
        self.real = httpx.HTTPTransport()
        self.every = every
        self.count: dict[str, int] = {}
        self.faults = 0
        self.patched_bytes = 0

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        n = self.count[request.method] = self.count.get(request.method, 0) + 1
        if request.method == "HEAD" and n % self.every == 0:
            self.faults += 1
            raise httpx.ConnectError("injected: connection refused", request=request)
        response = self.real.handle_request(request)
        if request.method == "PATCH":
            self.patched_bytes += len(request.content)
            if n % self.every == 0:
                response.read()
                response.close()
                self.faults += 1
                raise httpx.ReadError("injected: connection reset after the request", request=request)
        return response

    def close(self) -> None:
        self.real.close()


FAST = Retry(attempts=8, base_s=0.01, cap_s=0.05)


def test_upload_survives_lost_answers_and_refused_connections(embedded: Deployment,
                                                               tmp_path: Path) -> None:
    manifest = tiny_capture(tmp_path, n_views=2, n_lights=2, width=48, height=40)
    write_manifest(tmp_path, manifest)
    flaky = Flaky(every=3)
    seen: list[tuple[str, int, int]] = []
    with Client(embedded.base_url, ADMIN, chunk_bytes=4096, retry=FAST, transport=flaky) as c:
        cap = c.upload_capture(tmp_path, progress=lambda *a: seen.append(a))
        assert cap["files_complete"] == cap["files_total"] == len(manifest["files"])
        assert all(f["state"] == "complete" for f in cap["files"])
        job_ids = c.commit(cap["id"], VALIDATE_ONLY)["jobs"]
        final = c.wait(job_ids, capture_id=cap["id"], timeout_s=120)
    assert [j["state"] for j in final.values()] == ["succeeded"]
    total = sum(f["size"] for f in manifest["files"])
    assert flaky.faults >= 3
    # each lost answer re-sends nothing: the HEAD after it says the chunk arrived
    assert flaky.patched_bytes == total
    assert seen[-1][1] == seen[-1][2]


def test_server_errors_carry_detail_and_problems(embedded: Deployment, tmp_path: Path) -> None:
    manifest = tiny_capture(tmp_path)
    manifest["images"][0]["view"] = "no-such-view"
    with Client(embedded.base_url, ADMIN, retry=FAST) as c:
        with pytest.raises(ApiError) as err:
            c.create_capture(manifest)
        assert err.value.status == 422
        assert any("no-such-view" in p["reason"] for p in err.value.problems), err.value.problems
        assert "images/v0_l0.exr" in str(err.value)
    with Client(embedded.base_url, "mtq_wrong", retry=FAST) as c, pytest.raises(ApiError) as err:
        c.captures()
    assert err.value.status == 401


def test_follow_reports_each_change_until_the_end(embedded: Deployment) -> None:
    job = embedded.submit("test.sleep", params={"delay": 0.3, "steps": 4, "force": True})
    with Client(embedded.base_url, ADMIN, retry=FAST) as c:
        changes = list(c.follow([job["id"]], timeout_s=60))
    states = [j["state"] for j in changes]
    assert states[-1] == "succeeded" and states.count("succeeded") == 1
    progress = [j["progress"] for j in changes if j["state"] == "running"]
    assert progress == sorted(progress)


def test_sse_parser_reads_events_comments_and_multiline_data() -> None:
    lines = [": ping", "event: snapshot", 'data: [{"id": "a",', 'data: "v": 1}]', "",
             "id: a:2", "event: job", 'data: {"id": "a"}', "", "data: plain", ""]
    assert list(parse_sse(lines)) == [("snapshot", [{"id": "a", "v": 1}]), ("job", {"id": "a"}),
                                     ("message", "plain")]


def matacq(*args: str, timeout: float = 300, **env: str) -> subprocess.CompletedProcess[str]:
    e = {**os.environ, **env}
    return subprocess.run([sys.executable, "-m", "service.cli", *args], env=e,
                          capture_output=True, text=True, timeout=timeout)


def test_cli_uploads_commits_and_follows(embedded: Deployment, tmp_path: Path) -> None:
    manifest = tiny_capture(tmp_path / "cap", n_views=2, n_lights=1)
    write_manifest(tmp_path / "cap", manifest)
    env = {"MATACQ_URL": embedded.base_url, "MATACQ_TOKEN": ADMIN}
    p = matacq("capture", "upload", str(tmp_path / "cap"), "--commit",
               "--options", json.dumps(VALIDATE_ONLY), **env)
    assert p.returncode == 0, p.stderr
    assert "committed: 1 job(s) queued" in p.stdout and "succeeded" in p.stdout
    listing = matacq("jobs", "list", "--json", "--kind", "validate", **env)
    assert listing.returncode == 0, listing.stderr
    assert json.loads(listing.stdout)["items"][0]["state"] == "succeeded"
    # a server's refusal: its message, exit 1, no traceback
    bad = matacq("fit", "0" * 32, "microfacet", "--param", "roughness_range=[2,1]", **env)
    assert bad.returncode == 1 and "Traceback" not in bad.stderr, bad.stderr
    assert "422" in bad.stderr and "params.roughness_range" in bad.stderr, bad.stderr
    nocap = matacq("fit", "0" * 32, "microfacet", **env)
    assert nocap.returncode == 1 and "404" in nocap.stderr, nocap.stderr
    gone = matacq("jobs", "list", "--url", "http://127.0.0.1:9", **env)
    assert gone.returncode == 3 and "cannot reach" in gone.stderr


@pytest.mark.slow
def test_demo_runs_a_planar_capture_to_a_material(embedded: Deployment, tmp_path: Path) -> None:
    """``matacq demo``: the whole path a rig takes, on the defaults (render, upload, commit
    with no options, follow), then the material through the client. A planar rig has a
    dense tensor: the commit's default fits are microfacet, ssf and pca."""
    env = {"MATACQ_URL": embedded.base_url, "MATACQ_TOKEN": ADMIN}
    p = matacq("demo", "--rig", "planar", "--size", "tiny", "--timeout", "900", timeout=1000, **env)
    assert p.returncode == 0, p.stdout + p.stderr
    found = re.search(r"^material ([0-9a-f]{32}): model microfacet, held-out samples", p.stdout,
                      re.MULTILINE)
    assert found, p.stdout
    models = re.findall(r"^material [0-9a-f]{32}: model ([\w-]+)", p.stdout, re.MULTILINE)
    assert sorted(models) == ["microfacet", "pca", "ssf"], p.stdout
    assert "dashboard: " + embedded.base_url in p.stdout
    with Client(embedded.base_url, ADMIN) as c:
        mat = c.material(found.group(1))
        package = c.download_package(mat["id"], tmp_path / "m.mtqm")
        assert package.read_bytes()[:4] == b"MTQM" and package.stat().st_size == mat["size"]
        per = mat["report"]["heldout"]["per_image"]
        # The project's planar scene mixes matte, plastic and anisotropic brushed metal
        # (α 0.08 × 0.35), which one isotropic lobe cannot follow: measured 0.32 (8 views ×
        # 4 lights). The fit must say so when it is above MATACQ_FIT_WARN_REL_RMS.
        assert per["rel_rms_median"] < 0.6, per
        if per["rel_rms_median"] > 0.25:
            assert any("held-out relative RMS" in w for w in mat["report"]["warnings"])
            assert "warning: held-out relative RMS" in p.stdout
