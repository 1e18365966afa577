"""Dense fits are checked against their memory and package limits before they are queued,
and every dense model's defaults (its size budget) fit a small real capture.

The capture is the synthetic planar rig (4 views × 6 lights, rendered, uploaded and run
through validate → register → extract by the real service and queue)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from acquisition.synthetic import render_capture
from fitting import registry
from fitting.tensor.budget import DEFAULT_RATIO
from tests.integration.conftest import Deployment
from tests.support.captures import upload_all

pytestmark = pytest.mark.slow

VIEWS, LIGHTS = 4, 6


def _numbers(reason: str) -> tuple[int, int]:
    """(estimate, limit) in bytes from a refusal's reason."""
    m = re.search(r"estimated (\d+) bytes .* limit of (\d+) bytes", reason)
    assert m, reason
    return int(m.group(1)), int(m.group(2))


def test_full_ranks_refused_and_every_default_fits(embedded: Deployment, tmp_path: Path) -> None:
    path = render_capture("planar", tmp_path, size="tiny", seed=4, n_views=VIEWS,
                          n_lights=LIGHTS)
    manifest = json.loads(path.read_text())
    with embedded.client() as c:
        cap = c.post("/v1/captures", json=manifest).json()
        upload_all(c, cap, path.parent)
        # commit: a 1024² atlas fixes the texels (at most 1 M); full-rank Tucker then needs
        # np.eye(texels) alone, 8 TB: refused, nothing committed
        r = c.post(f"/v1/captures/{cap['id']}/commit", json={
            "register": {"atlas_resolution": 1024},
            "fits": [{"model": "tucker", "params": {"ratio": None}}]})
        assert r.status_code == 422, r.text
        body = r.json()
        problem = body["problems"][0]
        assert problem["field"] == "fits[0].model"
        est, limit = _numbers(problem["reason"])
        assert est > 8 << 40 > limit and "ranks [4, 6, 1048576, 3]" in problem["reason"]
        assert "MATACQ_FIT_MAX_MEMORY_BYTES" in problem["reason"]
        assert c.get(f"/v1/captures/{cap['id']}").json()["state"] == "uploading"

        r = c.post(f"/v1/captures/{cap['id']}/commit", json={
            "register": {"atlas_resolution": 16}, "fits": []})
        assert r.status_code == 202, r.text
        for jid in r.json()["jobs"]:
            job = embedded.wait_state(jid, {"succeeded", "failed"}, timeout=400)
            assert job["state"] == "succeeded", job["error"]
        texels = c.get(f"/v1/captures/{cap['id']}/samples").json()["summary"]["n_texels"]
        entries = VIEWS * LIGHTS * texels * 3

        # POST, shape from the extraction: a CP of rank 10⁷ would write 10⁷ × (Σ sizes + 1)
        # floats and hold several times that: both limits, the estimates in the reasons
        r = c.post(f"/v1/captures/{cap['id']}/fits",
                   json={"model": "cp", "params": {"rank": 10_000_000}})
        assert r.status_code == 422, r.text
        reasons = [p["reason"] for p in r.json()["problems"]]
        assert [p["field"] for p in r.json()["problems"]] == ["model", "model"]
        est, limit = _numbers(reasons[0])
        assert est > limit and "MATACQ_FIT_MAX_MEMORY_BYTES" in reasons[0]
        pkg, pkg_limit = _numbers(reasons[1])
        assert pkg == 4 * 10_000_000 * (VIEWS + LIGHTS + texels + 3 + 1) + 8 * 5
        assert pkg_limit == 1 << 30 and "MATACQ_FIT_MAX_PACKAGE_BYTES" in reasons[1]
        assert f"{VIEWS}×{LIGHTS}×{texels}×3 tensor (texels of the extract job)" in reasons[1]

        # every dense model on its defaults: accepted, fits, and stays within its budget
        dense = [n for n, e in registry.MODELS.items() if e.consumes == "dense"]
        jobs = {}
        for name in dense:
            r = c.post(f"/v1/captures/{cap['id']}/fits", json={"model": name})
            assert r.status_code == 202, (name, r.text)
            jobs[name] = r.json()["id"]
    budget = DEFAULT_RATIO * entries * 4
    for name, jid in jobs.items():
        job = embedded.wait_state(jid, {"succeeded", "failed"}, timeout=900)
        assert job["state"] == "succeeded", (name, job["error"])
        nbytes = job["result"]["nbytes"]
        print(name, texels, nbytes, budget, job["result"].get("seconds"))
        if name != "halrtc":  # halrtc keeps the completed tensor: no budget to derive
            assert nbytes <= budget + 64, (name, nbytes, budget)
