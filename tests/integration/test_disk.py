"""A full or broken data dir, and the garbage collector, on a real small file system.

The data dir (SQLite database included) is a tmpfs of its own, mounted for this module:
filling it with a file gives the real ENOSPC of every write (SQLite's too), and
``mount -o remount,ro`` a real read-only file system (root ignores permission bits, so a
chmod would prove nothing). Needs root; skipped, saying so, where mounting is refused.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from storage.blobs import FileBlobStore
from tests.integration.conftest import (
    ADMIN,
    Deployment,
    _app_factory,
    _settings_env,
    wait_for,
)
from tests.support.captures import tiny_capture, tus_upload, upload_all

pytestmark = pytest.mark.slow

MIN_FREE = 1 << 20  # MATACQ_HEALTH_MIN_FREE_BYTES of this deployment


def _mount(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["mount", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture(scope="module")
def small_fs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A 48 MiB tmpfs, unmounted afterwards."""
    mnt = tmp_path_factory.mktemp("smallfs")
    r = _mount("-t", "tmpfs", "-o", "size=48m", "tmpfs", str(mnt))
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        _mount("-o", "remount,rw", str(mnt))
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30)


@pytest.fixture(scope="module")
def dep(small_fs: Path) -> Iterator[Deployment]:
    env = _settings_env(small_fs / "data", MATACQ_DASK_WORKERS="1",
                        MATACQ_HEALTH_MIN_FREE_BYTES=str(MIN_FREE),
                        MATACQ_GC_INTERVAL_S="0", MATACQ_GC_GRACE_S="0")
    d = Deployment("small-fs", env, _app_factory(env))
    d.start()
    yield d
    d.stop()


def free_bytes(path: Path) -> int:
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def fill(path: Path) -> Path:
    """Write a file until the file system refuses another byte."""
    filler = path / "filler.bin"
    with open(filler, "wb", buffering=0) as f:
        for size in (1 << 20, 4096, 1):
            try:
                while True:
                    f.write(b"\0" * size)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
    return filler


def health(dep: Deployment) -> httpx.Response:
    with dep.client(token=None) as c:
        return c.get("/healthz")


def new_capture(dep: Deployment, root: Path, seed: int) -> dict[str, Any]:
    manifest = tiny_capture(root, n_views=2, n_lights=2, width=256, height=192, seed=seed)
    with dep.client() as c:
        r = c.post("/v1/captures", json=manifest)
        assert r.status_code == 201, r.text
        cap = r.json()
        upload_all(c, cap, root)
    return dict(cap)


def test_full_disk_reads_work_writes_answer_507_and_delete_frees_space(
        dep: Deployment, small_fs: Path, tmp_path: Path) -> None:
    cap = new_capture(dep, tmp_path / "cap", seed=1)
    blobs = dep.services.blobs
    assert all(blobs.exists(f["sha256"]) for f in cap["files"])
    pending_root = tmp_path / "pending"
    pending_manifest = tiny_capture(pending_root, n_views=1, n_lights=1, width=512, height=512,
                                    seed=7)
    with dep.client() as c:
        r = c.post("/v1/tokens", json={"scopes": ["read"], "name": "reader"})
        reader = r.json()
        pending = c.post("/v1/captures", json=pending_manifest).json()["files"][0]
    data = (pending_root / pending["path"]).read_bytes()
    r = health(dep)
    assert r.status_code == 200 and r.json()["status"] == "ok", r.json()
    filler = fill(small_fs)
    try:
        # a never-used token: its first use wants to write last_used_at, and may not fail
        with dep.client(token=reader["token"]) as c:
            r = c.get("/v1/captures")
            assert r.status_code == 200, r.text
            assert cap["id"] in [i["id"] for i in r.json()["items"]]
            assert c.get(f"/v1/captures/{cap['id']}").status_code == 200
        with dep.client() as c:
            r = c.post("/v1/captures", json=tiny_capture(tmp_path / "other", seed=2))
            assert r.status_code == 507, r.text
            body = r.json()
            assert set(body) == {"detail", "problems"}
            assert "no space left" in body["detail"], body
            r = c.post("/v1/jobs", json={"kind": "test.sleep", "params": {"steps": 1}})
            assert r.status_code == 507 and "no space left" in r.json()["detail"], r.text
            r = tus_upload(c, pending["upload_url"], data)
            assert r.status_code == 507 and "no space left" in r.json()["detail"], r.text
        r = health(dep)
        assert r.status_code == 200, r.text
        h = r.json()
        assert h["status"] == "degraded" and h["checks"]["disk"]["status"] == "degraded", h
        assert h["checks"]["disk"]["free_bytes"] < MIN_FREE
        assert "MATACQ_HEALTH_MIN_FREE_BYTES" in h["checks"]["disk"]["detail"]
        before = free_bytes(small_fs)
        with dep.client() as c:
            r = c.delete(f"/v1/captures/{cap['id']}")
            assert r.status_code == 204, r.text
            assert c.get(f"/v1/captures/{cap['id']}").status_code == 404
        # the capture's bytes came back (less the few pages the deletion's journal took)
        stored = sum(f["size"] for f in cap["files"])
        freed = free_bytes(small_fs) - before
        assert freed >= stored - (256 << 10), (freed, stored)
        assert not any(blobs.exists(f["sha256"]) for f in cap["files"])
    finally:
        filler.unlink()
    assert health(dep).json()["status"] == "ok"
    with dep.client() as c:  # and writing works again: the cut upload resumes where it stopped
        assert c.post("/v1/captures", json=tiny_capture(tmp_path / "again", seed=3)).status_code == 201
        offset = int(c.head(pending["upload_url"]).headers["Upload-Offset"])
        r = tus_upload(c, pending["upload_url"], data, offset=offset)
        assert r.status_code == 204, r.text


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def ro_dep(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[Deployment, Path]]:
    """An API (no executor) whose data dir is a tmpfs of its own that can be remounted
    read-only: nothing may hold a file there open for writing, so the database (SQLite in
    WAL mode keeps its files open read-write) lives outside it."""
    from service.app import create_app
    from service.settings import Settings

    db_url = (f"sqlite:///{tmp_path / 'matacq.db'}" if request.param == "sqlite"
              else request.getfixturevalue("pg").get("disk_ro"))

    mnt = tmp_path / "ro"
    mnt.mkdir()
    r = _mount("-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mnt))
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {r.stderr.strip()}")
    settings = Settings(data_dir=mnt / "data", database_url=db_url, admin_token=ADMIN)
    d = Deployment("read-only", {}, lambda: create_app(settings, executor=False))
    try:
        d.start()
        yield d, mnt
        d.stop()
    finally:
        _mount("-o", "remount,rw", str(mnt))
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30)


def test_read_only_data_dir_answers_503_and_reads_keep_working(
        ro_dep: tuple[Deployment, Path], tmp_path: Path) -> None:
    dep, mnt = ro_dep
    root = tmp_path / "cap"
    manifest = tiny_capture(root, n_views=1, n_lights=2, seed=4)
    with dep.client() as c:
        cap = c.post("/v1/captures", json=manifest).json()
        first, second = cap["files"][0], cap["files"][1]
        r = tus_upload(c, first["upload_url"], (root / first["path"]).read_bytes())
        assert r.status_code == 204, r.text
    r = _mount("-o", "remount,ro", str(mnt))
    assert r.returncode == 0, r.stderr
    try:
        with dep.client() as c:
            r = c.get(f"/v1/captures/{cap['id']}")
            assert r.status_code == 200 and r.json()["files_complete"] == 1, r.text
            r = tus_upload(c, second["upload_url"], (root / second["path"]).read_bytes())
            assert r.status_code == 503, r.text
            assert set(r.json()) == {"detail", "problems"}
            assert "read-only" in r.json()["detail"], r.json()
        r = health(dep)
        assert r.status_code == 503 and r.json()["checks"]["storage"]["status"] == "error", r.text
    finally:
        assert _mount("-o", "remount,rw", str(mnt)).returncode == 0
    with dep.client() as c:  # writable again: the same upload goes through
        r = tus_upload(c, second["upload_url"], (root / second["path"]).read_bytes())
        assert r.status_code == 204, r.text


# --- garbage collection ------------------------------------------------------------------


def _attempts(log: Path, job_id: str) -> dict[int, str]:
    """attempt → the blob it staged, from the job's log."""
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    return {d["attempt"]: d["blob"] for d in lines if d["job"] == job_id}


def _tree(dep: Deployment, job_id: str) -> Path:
    """The folder a job published as its ``tree`` artifact (in the blob store)."""
    sha = {a["name"]: a["sha256"] for a in dep.job(job_id)["artifacts"]}["tree"]
    return dep.services.blobs.tree_path(sha)


def test_gc_removes_dead_outputs_and_keeps_live_ones(dep: Deployment, tmp_path: Path) -> None:
    services = dep.services
    blobs: FileBlobStore = services.blobs
    jobs = services.settings.data_dir / "jobs"
    log = tmp_path / "log.jsonl"
    log.touch()
    retried = dep.submit("test.outputs", params={"log": str(log), "fail_times": 1})
    failed = dep.submit("test.outputs", params={"log": str(log), "fail_times": 9},
                        max_attempts=2)
    assert dep.wait_state(retried["id"], {"succeeded", "failed"})["state"] == "succeeded"
    assert dep.wait_state(failed["id"], {"succeeded", "failed"})["state"] == "failed"
    r_blobs, f_blobs = _attempts(log, retried["id"]), _attempts(log, failed["id"])
    assert (jobs / retried["id"] / "a1").is_dir() and (jobs / failed["id"] / "a2").is_dir()

    report = services.collect_garbage()
    assert report.removed > 0 and report.bytes_freed > 0
    # the retried job: its attempts' folders go, what it published (in the store) stays
    assert not (jobs / retried["id"]).exists()
    assert (_tree(dep, retried["id"]) / "part0.bin").is_file()
    assert not blobs.exists(r_blobs[1]) and blobs.exists(r_blobs[2])
    # the failed job: nothing of it is left
    assert not (jobs / failed["id"]).exists()
    assert not any(blobs.exists(b) for b in f_blobs.values())

    # a running job (its second attempt) keeps its folder and the blob it staged
    hold = tmp_path / "hold"
    hold.touch()
    running = dep.submit("test.outputs", params={"log": str(log), "fail_times": 1,
                                                 "hold": str(hold)})
    wait_for(lambda: (j := dep.job(running["id"]))["message"] == "holding" and j["attempts"] == 2,
             60, what="the second attempt to hold")
    services.collect_garbage()
    live = jobs / running["id"] / "a2"
    assert (live / "work" / "scratch.bin").is_file() and (live / "tree" / "part0.bin").is_file()
    assert not (jobs / running["id"] / "a1").exists()
    staged = _attempts(log, running["id"])[2]
    assert blobs.exists(staged)
    hold.unlink()
    done = dep.wait_state(running["id"], {"succeeded", "failed"})
    assert done["state"] == "succeeded", done["error"]
    services.collect_garbage()
    assert blobs.exists(staged) and (_tree(dep, running["id"]) / "part0.bin").is_file()
    assert not (live / "work").exists() and not (live / "tree").exists()
    with dep.client() as c:  # what it published is served
        r = c.get(f"/v1/jobs/{running['id']}/artifacts/out.bin")
        assert r.status_code == 200 and len(r.content) == 8192, r.text


def test_deleting_a_capture_removes_its_jobs_outputs(dep: Deployment, tmp_path: Path) -> None:
    services = dep.services
    jobs = services.settings.data_dir / "jobs"
    cap = new_capture(dep, tmp_path / "cap", seed=6)
    log = tmp_path / "log.jsonl"
    log.touch()
    job = dep.submit("test.outputs", params={"log": str(log)}, capture_id=cap["id"])
    assert dep.wait_state(job["id"], {"succeeded", "failed"})["state"] == "succeeded"
    blob = _attempts(log, job["id"])[1]
    tree = _tree(dep, job["id"])
    assert services.blobs.exists(blob) and (tree / "part0.bin").is_file()
    with dep.client() as c:
        assert c.delete(f"/v1/captures/{cap['id']}").status_code == 204
    assert not services.blobs.exists(blob)
    assert not (jobs / job["id"]).exists()
    services.collect_garbage()  # its stored tree: no row names it any more
    assert not tree.exists()
    after = dep.job(job["id"])  # the job's row stays, as history, without outputs
    assert after["state"] == "succeeded" and after["artifacts"] == []
