"""Benchmark of sample extraction (issue 5): candidate (image, texel) pairs per second.

    .venv/bin/python bench/extract.py                 # medium synthetic dome (576 images)
    .venv/bin/python bench/extract.py --size small    # quick run
    .venv/bin/python bench/extract.py --size small --no-tracemalloc --profile 30  # cProfile top 30

Renders the synthetic dome once into ``bench/out/extract-<size>/`` (git-ignored), builds the
texel map from the ground truth UV charts at ``--texels`` (default: about one texel per
pixel), and runs :func:`acquisition.extract.extract` with exact cameras. Reports samples/s,
candidate pairs/s and µs per pair for the extraction phase (read + geometry + shadows +
pixels, i.e. everything before the texel-sorted merge) and for the whole job including the
zarr store, plus peak memory: ``tracemalloc`` peak of numpy/Python allocations and the
process's max RSS (Open3D's and zarr's native buffers are only in the latter).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import resource
import shutil
import sys
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from acquisition.extract import ExtractOptions, extract  # noqa: E402
from acquisition.manifest import parse_manifest, resolve  # noqa: E402
from acquisition.synthetic import load_ground_truth, render_capture  # noqa: E402
from acquisition.synthetic_texels import texel_map_from_ground_truth  # noqa: E402

TEXELS = {"tiny": 256, "small": 512, "medium": 1024}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="medium", choices=["tiny", "small", "medium"])
    ap.add_argument("--texels", type=int, default=None, help="texel map is N×N (atlas)")
    ap.add_argument("--batch", type=int, default=16, help="images per batch")
    ap.add_argument("--no-tracemalloc", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="run under cProfile and print the N costliest functions (tottime)")
    args = ap.parse_args()
    out = ROOT / "bench" / "out" / f"extract-{args.size}"
    manifest = out / "manifest.json"
    if not manifest.exists():
        t0 = time.perf_counter()
        print(f"rendering the {args.size} dome into {out} (once) …", flush=True)
        render_capture("dome", out, size=args.size, seed=0, registration=False)
        print(f"  rendered in {time.perf_counter() - t0:.0f} s", flush=True)
    m, problems = parse_manifest(manifest.read_bytes())
    assert m is not None, problems
    capture = resolve(m)
    gt = load_ground_truth(manifest)
    t0 = time.perf_counter()
    texels = texel_map_from_ground_truth(gt, args.texels or TEXELS[args.size])
    t_texels = time.perf_counter() - t0
    store = out / "samples.zarr"
    if store.exists():
        shutil.rmtree(store)
    opts = ExtractOptions(batch_images=args.batch)
    if not args.no_tracemalloc:
        tracemalloc.start()
    load0 = os.getloadavg()
    prof = cProfile.Profile() if args.profile else None
    if prof is not None:
        prof.enable()
    t0 = time.perf_counter()
    rep = extract(capture, texels, gt.vertices, gt.triangles, lambda rel: out / rel, store, opts)
    wall = time.perf_counter() - t0
    if prof is not None:
        prof.disable()
    load1 = os.getloadavg()
    peak = tracemalloc.get_traced_memory()[1] if not args.no_tracemalloc else 0
    if not args.no_tracemalloc:
        tracemalloc.stop()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    tm = rep.timings_s
    phase = tm["read_s"] + tm["view_geometry_s"] + tm["shadow_s"] + tm["pixels_s"]
    pairs = rep.n_candidates
    img = capture.sensors["cam"]
    rows = [
        ("images (views × lights)", f"{rep.n_shots} ({len(capture.views)} × {len(capture.lights)})"),
        ("image size", f"{img.width}×{img.height}"),
        ("texels T (atlas)", f"{rep.n_texels:,} ({texels.resolution[0]}²)"),
        ("candidate pairs (images × T)", f"{pairs:,}"),
        ("samples (visible & lit)", f"{rep.n_samples:,}"),
        ("samples with weight > 0", f"{rep.n_weighted:,}"),
        ("extraction phase s", f"{phase:.2f}"),
        ("  read images s (waiting; decoded one shot ahead on a worker thread)",
         f"{tm['read_s']:.2f} (decode {tm.get('read_decode_s', tm['read_s']):.2f})"),
        ("  view geometry s (visibility, depth map, footprint)", f"{tm['view_geometry_s']:.2f}"),
        ("  shadows s", f"{tm['shadow_s']:.2f}"),
        ("  pixels + radiometry s", f"{tm['pixels_s']:.2f}"),
        ("store merge s (texel sort, zarr)", f"{tm['store_merge_s']:.2f}"),
        ("dense tensor s", f"{tm['dense_s']:.2f}"),
        ("total s", f"{wall:.2f}"),
        ("candidate pairs/s, extraction phase", f"{pairs / phase / 1e6:.2f} M"),
        ("µs per pair, extraction phase", f"{phase / pairs * 1e6:.3f}"),
        ("candidate pairs/s, whole job", f"{pairs / wall / 1e6:.2f} M"),
        ("samples/s, whole job", f"{rep.n_samples / wall / 1e6:.2f} M"),
        ("peak traced memory MiB (tracemalloc)", f"{peak / 2**20:.0f}" if peak else "off"),
        ("max RSS MiB (process)", f"{rss:.0f}"),
        ("store on disk MiB", f"{sum(f.stat().st_size for f in store.rglob('*') if f.is_file()) / 2**20:.0f}"),
        ("load average (1 min) before / after", f"{load0[0]:.2f} / {load1[0]:.2f} ({os.cpu_count()} cores)"),
    ]
    print(f"\nextract benchmark, {args.size} dome (texel map built in {t_texels:.1f} s)\n")
    print("| quantity | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")
    if prof is not None:
        print()
        pstats.Stats(prof).sort_stats("tottime").print_stats(args.profile)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "report": {
            k: v for k, v in rep.to_dict().items() if k != "per_image"}}, indent=1, default=str))


if __name__ == "__main__":
    main()
