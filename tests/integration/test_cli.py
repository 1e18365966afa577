"""The ``matacq`` command line, run as a real process."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.support.server import ServeProcess


def matacq(data: Path, *args: str, check: bool = True, **env: str) -> subprocess.CompletedProcess[str]:
    e = {**os.environ, "MATACQ_DATA_DIR": str(data), **env}
    p = subprocess.run([sys.executable, "-m", "service.cli", *args], env=e, capture_output=True,
                       text=True, timeout=120)
    if check and p.returncode != 0:
        raise AssertionError(f"matacq {' '.join(args)} failed: {p.stdout}\n{p.stderr}")
    return p


def test_version_db_tokens_and_jobs(tmp_path: Path) -> None:
    assert re.fullmatch(r"\d+\.\d+\.\d+\n", matacq(tmp_path, "version").stdout)
    assert "database at revision" in matacq(tmp_path, "db", "upgrade").stdout
    tok = json.loads(matacq(tmp_path, "tokens", "create", "--scope", "upload", "--name", "rig").stdout)
    assert tok["scopes"] == ["upload"] and tok["token"].startswith("mtq_")
    listing = matacq(tmp_path, "tokens", "list").stdout
    assert tok["id"] in listing and tok["token"] not in listing
    bad = matacq(tmp_path, "tokens", "create", "--scope", "root", check=False)
    assert bad.returncode == 2 and "scopes must be among" in bad.stderr
    assert "revoked" in matacq(tmp_path, "tokens", "revoke", tok["id"]).stdout
    from storage import jobs as jobrepo
    from storage.db import Database, sqlite_url

    db = Database(sqlite_url(tmp_path))
    with db.session() as s:
        jid = jobrepo.create_job(s, "validate").id
    out = json.loads(matacq(tmp_path, "local", "jobs", "list", "--json").stdout)
    assert [j["id"] for j in out["items"]] == [jid]
    assert json.loads(matacq(tmp_path, "local", "jobs", "show", jid).stdout)["state"] == "queued"
    assert "cancelled" in matacq(tmp_path, "local", "jobs", "cancel", jid).stdout
    assert "queued" in matacq(tmp_path, "local", "jobs", "retry", jid).stdout
    missing = matacq(tmp_path, "local", "jobs", "show", "nope", check=False)
    assert missing.returncode == 1 and "no job nope" in missing.stderr


def test_bad_setting_names_the_variable(tmp_path: Path) -> None:
    p = matacq(tmp_path, "db", "upgrade", check=False, MATACQ_PORT="eighty")
    assert p.returncode != 0 and "MATACQ_PORT" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.slow
def test_first_start_prints_an_admin_token_once(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    srv = ServeProcess(data, MATACQ_ADMIN_TOKEN="")
    try:
        time.sleep(0.5)
        log = (tmp_path / f"serve-{srv.port}.log").read_text()
        found = re.findall(r"^\s+(mtq_\S+)$", log, flags=re.M)
        assert len(found) == 1, log
        r = httpx.get(srv.url + "/v1/jobs", headers={"Authorization": f"Bearer {found[0]}"})
        assert r.status_code == 200
    finally:
        srv.stop()
    srv2 = ServeProcess(data, MATACQ_ADMIN_TOKEN="")
    try:
        log2 = (tmp_path / f"serve-{srv2.port}.log").read_text()
        assert "mtq_" not in log2
    finally:
        srv2.stop()


@pytest.mark.slow
def test_synth_writes_a_valid_capture(tmp_path: Path) -> None:
    out = tmp_path / "cap"
    path = Path(matacq(tmp_path, "synth", "--rig", "planar", "--out", str(out), "--views", "2",
                       "--lights", "2").stdout.strip())
    from acquisition.validate import inspect_capture

    assert path == out / "manifest.json" and inspect_capture(path) == []
    bad = matacq(tmp_path, "synth", "--rig", "sphere", "--out", str(out), check=False)
    assert bad.returncode == 2 and "--rig must be dome, coaxial or planar" in bad.stderr
