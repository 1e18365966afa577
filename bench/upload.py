"""Upload throughput over loopback vs ``cp`` of the same bytes on the same disk.

    PYTHONPATH=. .venv/bin/python bench/upload.py [--gib 2] [--chunk-mib 0]

Baseline, measured in the same run: ``cp`` of a file with the same bytes into the
same file system. Also the peak resident memory of the service process above idle
while the file uploads (goal: < 150 MiB; ratio goal: ≥ 0.5).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.support.captures import tiny_capture
from tests.support.server import ADMIN, PeakSampler, ServeProcess, pattern, pattern_digest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gib", type=float, default=2.0)
    ap.add_argument("--chunk-mib", type=int, default=0, help="PATCH size; 0 = one request")
    ap.add_argument("--client", choices=["httpx", "curl"], default="curl",
                    help="who sends the bytes (curl: a C client, so the service is what is measured)")
    args = ap.parse_args()
    size = int(args.gib * (1 << 30))
    work = Path(tempfile.mkdtemp(prefix="matacq-bench-upload-", dir=Path.cwd() / "bench"))
    src = work / "src.bin"
    with open(src, "wb") as f:
        for b in pattern(size):
            f.write(b)
    subprocess.run(["sync"], check=True)
    t0 = time.perf_counter()
    subprocess.run(["cp", str(src), str(work / "copy.bin")], check=True)
    subprocess.run(["sync"], check=True)
    t_cp = time.perf_counter() - t0
    (work / "copy.bin").unlink()

    manifest = tiny_capture(work / "cap", n_views=1, n_lights=1)
    manifest["files"].append({"path": "raw/big.bin", "size": size, "sha256": pattern_digest(size),
                              "role": "other"})
    srv = ServeProcess(work / "data")
    try:
        with srv.client() as c:
            cap = c.post("/v1/captures", json=manifest).json()
            url = next(f["upload_url"] for f in cap["files"] if f["path"] == "raw/big.bin")
            c.get("/v1/captures")
            idle = srv.rss()
            step = args.chunk_mib << 20 or size
            t0 = time.perf_counter()
            with PeakSampler(srv.rss) as peak:
                for off in range(0, size, step):
                    n = min(step, size - off)

                    def body(off: int = off, n: int = n):  # type: ignore[no-untyped-def]
                        with open(src, "rb") as f:
                            f.seek(off)
                            left = n
                            while left:
                                b = f.read(min(1 << 20, left))
                                left -= len(b)
                                yield b

                    if args.client == "curl":  # streams the file with -T (one PATCH)
                        assert step == size, "--client curl sends the whole file in one PATCH"
                        out = subprocess.run(
                            ["curl", "-sS", "-o", "/dev/null", "-w", "%{http_code}", "-X", "PATCH",
                             "-T", str(src), "-H", f"Authorization: Bearer {ADMIN}",
                             "-H", "Tus-Resumable: 1.0.0", "-H", "Upload-Offset: 0",
                             "-H", "Content-Type: application/offset+octet-stream", "-H", "Expect:",
                             srv.url + url], capture_output=True, text=True, check=True)
                        assert out.stdout == "204", out
                        continue
                    r = c.patch(url, content=body(), headers={
                        "Tus-Resumable": "1.0.0", "Upload-Offset": str(off),
                        "Content-Type": "application/offset+octet-stream"})
                    assert r.status_code == 204, r.text
            subprocess.run(["sync"], check=True)
            t_up = time.perf_counter() - t0
    finally:
        srv.stop()
        subprocess.run(["rm", "-rf", str(work)], check=True)
    mib = size / 2**20
    print(f"{'what':34} {'seconds':>8} {'MiB/s':>8} {'ratio':>6}")
    print(f"{'cp (baseline, same disk)':34} {t_cp:8.2f} {mib / t_cp:8.0f} {1.0:6.2f}")
    print(f"{'tus PATCH over loopback (' + args.client + ')':34} {t_up:8.2f} {mib / t_up:8.0f} {t_cp / t_up:6.2f}")
    print(f"service RSS: idle {idle / 2**20:.0f} MiB, peak {peak.peak / 2**20:.0f} MiB, "
          f"grew {(peak.peak - idle) / 2**20:.0f} MiB during a {args.gib:g} GiB upload (goal < 150)")


if __name__ == "__main__":
    main()
