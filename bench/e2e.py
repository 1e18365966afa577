"""A rig's whole path on the defaults: per-stage wall time, share and peak memory.

    PYTHONPATH=. .venv/bin/python bench/e2e.py [--rig dome] [--size medium]

Renders a synthetic capture, starts ``matacq serve`` as a subprocess (its embedded
default: SQLite, local files, a local Dask cluster), uploads the capture through the
client as a rig would, commits with no options (the default stages and fits) and follows
the jobs. Per stage: wall time (the job's ``started_at`` → ``finished_at``), its share of
the whole, and the peak resident memory of the service's process tree (API process and
Dask workers) while that stage ran. Also the samples per texel the defaults gave.

Baseline, measured in the same run: decoding every image of the capture once with the
project's own reader (``acquisition.imageio.read_image``), the least any stage that looks
at the pixels must do. The ``× decode`` column is each stage's time over it.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


from acquisition.imageio import read_image
from acquisition.synthetic import render_capture
from service.client import Client
from tests.support.server import ADMIN, PeakSampler, ServeProcess


def _ts(value: str | None) -> float:
    assert value, "a finished job has started_at and finished_at"
    return dt.datetime.fromisoformat(value.replace("Z", "+00:00")).timestamp()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rig", default="dome")
    ap.add_argument("--size", default="medium")
    ap.add_argument("--timeout", type=float, default=7200.0)
    ap.add_argument("--json", type=Path, help="also write the measurements here")
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="matacq-bench-e2e-"))
    try:
        t0 = time.perf_counter()
        render_capture(args.rig, work / "capture", size=args.size, seed=0)
        manifest = json.loads((work / "capture" / "manifest.json").read_text())
        t_render = time.perf_counter() - t0
        images = [work / "capture" / f["path"] for f in manifest["files"]
                  if f.get("role", "image") == "image"]
        t0 = time.perf_counter()
        pixels = 0
        for path in images:
            pixels += read_image(path).size // 3
        t_decode = time.perf_counter() - t0

        data = work / "data"
        data.mkdir()
        srv = ServeProcess(data)
        try:
            with PeakSampler(srv.tree_rss, interval=0.1) as mem, Client(srv.url, ADMIN) as c:
                idle = srv.tree_rss()
                t_up0 = time.time()
                cap = c.upload_capture(work / "capture")
                t_up1 = time.time()
                commit = c.commit(cap["id"])
                ids = list(commit["jobs"])
                c.wait(ids, timeout_s=args.timeout)
                jobs = [c.job(j) for j in ids]
                samples = c._json("GET", f"/v1/captures/{cap['id']}/samples")
        finally:
            srv.stop()
    finally:
        shutil.rmtree(work, ignore_errors=True)

    rows: list[dict[str, Any]] = [{"stage": "upload", "wall_s": t_up1 - t_up0,
                                   "peak": mem.peak_between(t_up0, t_up1), "state": "succeeded"}]
    for j in jobs:
        name = j["kind"] if j["kind"] != "fit" else f"fit {j['params'].get('model', '')}"
        a, b = _ts(j["started_at"]), _ts(j["finished_at"])
        rows.append({"stage": name, "wall_s": b - a, "peak": mem.peak_between(a, b), "state": j["state"]})
    total = sum(r["wall_s"] for r in rows)
    spt = (samples.get("stats") or samples).get("samples_per_texel", {})

    print(f"{args.size} {args.rig}: {len(images)} images, {pixels / len(images) / 1e6:.2f} MP each; "
          f"rendered in {t_render:.0f} s (not counted)")
    print(f"baseline: decoding every image once, {t_decode:.2f} s")
    print(f"service tree RSS at idle: {idle / 2**20:.0f} MiB")
    print(f"{'stage':22} {'state':10} {'seconds':>9} {'share':>7} {'× decode':>9} {'peak MiB':>9}")
    for r in rows:
        print(f"{r['stage']:22} {r['state']:10} {r['wall_s']:9.1f} {r['wall_s'] / total:7.1%} "
              f"{r['wall_s'] / t_decode:9.1f} {r['peak'] / 2**20:9.0f}")
    print(f"{'total':22} {'':10} {total:9.1f} {1:7.1%} {total / t_decode:9.1f}")
    print(f"samples per texel: median {spt.get('median')}, mean {spt.get('mean')}, "
          f"texels without samples {spt.get('zero')}")
    for j in jobs:
        if j["kind"] == "fit" and j.get("result"):
            held = j["result"].get("heldout") or {}
            print(f"{j['params'].get('model')}: held-out SER {held.get('ser')}, "
                  f"warnings {j['result'].get('warnings', [])}")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "decode_s": t_decode,
                                         "samples_per_texel": spt}, indent=1))


if __name__ == "__main__":
    main()
