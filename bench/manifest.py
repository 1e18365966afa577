"""How the capture-manifest check scales with the number of declared files.

For N declared files (one dome image each, on a √N × √N grid of views and lights) it
times what ``POST /v1/captures`` does before it answers: JSON parsing with the input
limits, pydantic validation, the semantic check (``manifest_problems``), and — with
``--service`` — the whole create path on an embedded SQLite service (rows, blob look-ups).
It prints the check time per 1 000 files and the ratio to the 1k row: a linear check keeps
the ratio near 1.

    PYTHONPATH=$PWD .venv/bin/python bench/manifest.py [--sizes 1000 10000 100000] [--service]

Before the fix, the folder check compared every path with every other: 10 000 files took
84 s through the API, 20 000 took 487 s.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path
from typing import Any

DIGEST = "0" * 64


def big_manifest(n: int, *, nested: bool = True) -> dict[str, Any]:
    """A valid dome manifest declaring ``n`` image files (``n`` images, one per file)."""
    side = max(1, math.isqrt(n - 1) + 1)
    views = [{"id": f"v{i}", "sensor": "cam", "pose": "known",
              "cam_from_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1.0 + i]]}
             for i in range(side)]
    lights = [{"id": f"l{j}", "position": [0.1 * j, 0, 1], "intensity": [1, 1, 1]}
              for j in range(side)]
    files, images = [], []
    for k in range(n):
        path = f"views/v{k // side}/l{k % side}.exr" if nested else f"img{k}.exr"
        files.append({"path": path, "size": 1000, "sha256": DIGEST})
        images.append({"file": path, "view": f"v{k // side}", "light": f"l{k % side}"})
    return {"format_version": "1.0", "name": f"bench {n}", "rig": {"kind": "dome"},
            "sensors": [{"id": "cam", "model": "PINHOLE", "width": 64, "height": 48,
                         "params": [50, 50, 32, 24]}],
            "views": views, "lights": lights, "files": files, "images": images}


def check(body: bytes) -> tuple[float, int]:
    """Seconds to parse and check ``body`` the way the service does; the problem count."""
    from acquisition.manifest import manifest_problems, parse_manifest

    t = time.perf_counter()
    manifest, problems = parse_manifest(body)
    assert manifest is not None, problems[:3]
    problems = manifest_problems(manifest)
    return time.perf_counter() - t, len(problems)


def service_create(body: bytes) -> float:
    """Seconds for the whole create path (parse, check, rows) on an embedded service."""
    from service import captures
    from service.services import Services
    from service.settings import Settings

    with tempfile.TemporaryDirectory() as d:
        services = Services.open(Settings(data_dir=Path(d)), executor=False)  # type: ignore[call-arg]
        try:
            t = time.perf_counter()
            captures.create_capture(services, body)
            return time.perf_counter() - t
        finally:
            services.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--service", action="store_true", help="also time the whole create path")
    args = ap.parse_args()
    rows = []
    for n in args.sizes:
        body = json.dumps(big_manifest(n)).encode()
        secs, problems = min(check(body) for _ in range(3 if n <= 10000 else 1))
        assert problems == 0, problems
        row = {"files": n, "MiB": len(body) / 2**20, "check_s": secs}
        if args.service:
            row["create_s"] = service_create(body)
        rows.append(row)
    base = rows[0]
    print(f"{'files':>8} {'MiB':>6} {'check s':>8} {'s/1k files':>10} {'ratio':>6}"
          + (f" {'create s':>9} {'s/1k':>7} {'ratio':>6}" if args.service else ""))
    for r in rows:
        per = r["check_s"] / r["files"] * 1000
        line = (f"{r['files']:>8} {r['MiB']:>6.1f} {r['check_s']:>8.3f} {per:>10.4f} "
                f"{per / (base['check_s'] / base['files'] * 1000):>6.2f}")
        if args.service:
            cper = r["create_s"] / r["files"] * 1000
            line += (f" {r['create_s']:>9.2f} {cper:>7.3f} "
                     f"{cper / (base['create_s'] / base['files'] * 1000):>6.2f}")
        print(line)


if __name__ == "__main__":
    main()
