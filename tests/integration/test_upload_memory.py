"""A 1 GiB upload keeps the service's memory bounded (it streams to disk)."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import pytest

from tests.support.captures import tiny_capture
from tests.support.server import PeakSampler, ServeProcess, pattern, pattern_digest

pytestmark = pytest.mark.slow
GiB = 1 << 30
BOUND = 150 << 20


def big_capture(root: Path, size: int) -> dict:  # type: ignore[type-arg]
    manifest = tiny_capture(root, n_views=1, n_lights=1)
    manifest["files"].append({"path": "raw/big.bin", "size": size, "sha256": pattern_digest(size),
                              "role": "other"})
    return manifest


def test_one_gib_upload_keeps_memory_bounded(tmp_path: Path) -> None:
    manifest = big_capture(tmp_path, GiB)
    srv = ServeProcess(tmp_path / "data")
    try:
        with srv.client() as c:
            cap = c.post("/v1/captures", json=manifest)
            assert cap.status_code == 201, cap.text
            url = next(f["upload_url"] for f in cap.json()["files"] if f["path"] == "raw/big.bin")
            c.get("/v1/captures")  # warm up the code paths before taking the idle reading
            idle = srv.rss()
            with PeakSampler(srv.rss) as peak:
                r = c.patch(url, content=pattern(GiB), headers={
                    "Tus-Resumable": "1.0.0", "Upload-Offset": "0",
                    "Content-Type": "application/offset+octet-stream"})
            assert r.status_code == 204, r.text
            assert r.headers["Upload-Offset"] == str(GiB)
            state = c.get(f"/v1/captures/{cap.json()['id']}").json()
            big = next(f for f in state["files"] if f["path"] == "raw/big.bin")
            assert big["state"] == "complete"
        grew = peak.peak - idle
        print(json.dumps({"idle_mib": idle / 2**20, "peak_mib": peak.peak / 2**20,
                          "grew_mib": grew / 2**20}))
        assert grew < BOUND, f"service memory grew by {grew / 2**20:.0f} MiB during a 1 GiB upload"
    finally:
        srv.stop()


def test_checksummed_chunks_of_a_big_file(tmp_path: Path) -> None:
    """A client that sends 64 MiB chunks with checksums resumes exactly where it stopped."""
    import hashlib

    size = 192 << 20
    manifest = big_capture(tmp_path, size)
    srv = ServeProcess(tmp_path / "data")
    try:
        with srv.client() as c:
            cap = c.post("/v1/captures", json=manifest).json()
            url = next(f["upload_url"] for f in cap["files"] if f["path"] == "raw/big.bin")
            data = b"".join(pattern(size))
            step = 64 << 20
            for off in range(0, size, step):
                part = data[off: off + step]
                r = c.patch(url, content=part, headers={
                    "Tus-Resumable": "1.0.0", "Upload-Offset": str(off),
                    "Content-Type": "application/offset+octet-stream",
                    "Upload-Checksum": "sha256 " + base64.b64encode(hashlib.sha256(part).digest()).decode()})
                assert r.status_code == 204, r.text
                assert int(c.head(url).headers["Upload-Offset"]) == off + len(part)
    finally:
        srv.stop()
