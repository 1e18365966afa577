"""Synthetic dome, coaxial and planar captures go in file by file and as an archive."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import pytest

from acquisition.synthetic import render_capture
from tests.integration.conftest import Deployment
from tests.support.captures import VALIDATE_ONLY, tus_upload, upload_all

pytestmark = pytest.mark.slow

RIGS = {
    "dome": {},
    "coaxial": {"poses": "unknown"},
    "planar": {"brackets": (1 / 16, 1 / 4, 1.0), "n_views": 4, "n_lights": 3},
}


@pytest.fixture(scope="module", params=sorted(RIGS))
def rendered(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    rig = request.param
    # seed 7: bytes no other test of the session uploads (the embedded deployment is shared,
    # and a file whose sha256 the store already holds is complete on arrival: no PATCH)
    return render_capture(rig, tmp_path_factory.mktemp(rig), size="tiny", seed=7, **RIGS[rig])


def test_file_by_file_with_a_resumed_upload(embedded: Deployment, rendered: Path) -> None:
    root = rendered.parent
    manifest = json.loads(rendered.read_text())
    with embedded.client() as c:
        r = c.post("/v1/captures", json=manifest)
        assert r.status_code == 201, r.text
        cap = r.json()
        first = max(cap["files"], key=lambda f: f["size"])
        data = (root / first["path"]).read_bytes()
        half = len(data) // 2
        r = tus_upload(c, first["upload_url"], data[:half])
        assert r.status_code == 204, r.text
        offset = int(c.head(first["upload_url"]).headers["Upload-Offset"])
        assert offset == half
        assert tus_upload(c, first["upload_url"], data, offset=offset).status_code == 204
        cap = c.get(f"/v1/captures/{cap['id']}").json()
        upload_all(c, cap, root)
        r = c.post(f"/v1/captures/{cap['id']}/commit", json=VALIDATE_ONLY)
        assert r.status_code == 202, r.text
        job = embedded.wait_state(r.json()["jobs"][0], {"succeeded", "failed"}, timeout=120)
    assert job["state"] == "succeeded", job["error"]
    assert job["result"]["images"] == len(manifest["images"])


def test_as_one_archive(embedded: Deployment, rendered: Path, tmp_path: Path) -> None:
    rig = json.loads(rendered.read_text())["rig"]["kind"]
    path = render_capture(rig, tmp_path, size="tiny", seed=8, **RIGS[rig])  # new bytes
    root = path.parent
    manifest = json.loads(path.read_text())
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        for f in manifest["files"]:
            tf.add(root / f["path"], arcname=f["path"])
    with embedded.client() as c:
        manifest["name"] = "archive upload"
        cap = c.post("/v1/captures", json=manifest).json()
        pending = [f["path"] for f in cap["files"] if f["state"] != "complete"]
        assert len(pending) >= len(manifest["images"])
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=buf.getvalue(),
                   headers={"content-type": "application/x-tar"})
        assert r.status_code == 200, r.text
        body = r.json()
        assert sorted(body["accepted"]) == sorted(pending) and body["problems"] == []
        assert c.post(f"/v1/captures/{cap['id']}/commit", json=VALIDATE_ONLY).status_code == 202
