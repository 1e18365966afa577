"""Benchmark of the register job: time per stage for 12, 24 and 48 dome views.

    PYTHONPATH=. .venv/bin/python bench/register.py [--views 12 24 48] [--image-size 256]

Renders synthetic dome captures (approximate poses → the SfM path; 4 lights, tiny preset),
runs :func:`acquisition.registration.register` with one thread (BLAS and OpenMP pinned to
``--threads`` as a job worker pins them, ``service.jobs.worker.pin_threads``), and prints the
per-stage seconds, the seconds in matacq's own MVS kernel, the share of wall time spent
outside pycolmap and Open3D calls, the share that is neither (Python/numpy glue), and how
good the surface is: the median distance of the mesh's vertices to the ground-truth surface
(% of the object size; SfM poses, so it includes the Sim3 pose error), the MVS points and
the area fraction they support.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from acquisition.manifest import parse_manifest, resolve
from acquisition.registration import RegistrationOptions, register
from acquisition.synthetic import load_ground_truth, render_capture

STAGES = ("images", "extraction", "matching", "mapping", "similarity", "meshing", "atlas",
          "texels", "report")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="+", default=[12, 24, 48])
    ap.add_argument("--image-size", type=int, default=256)
    ap.add_argument("--lights", type=int, default=4)
    ap.add_argument("--atlas", type=int, default=512)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)  # libraries loaded later
    threadpool_limits(limits=args.threads)  # those loaded already
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.views:
            root = render_capture("dome", Path(tmp) / f"d{n}", size="tiny", seed=0, n_views=n,
                                  n_lights=args.lights, image_size=args.image_size,
                                  poses="approximate").parent
            m, problems = parse_manifest((root / "manifest.json").read_text())
            assert m is not None, problems
            reg = register(resolve(m), root.joinpath,
                           RegistrationOptions(atlas_resolution=args.atlas,
                                               threads=args.threads))
            t = reg.report["timings_s"]
            gt = load_ground_truth(root)
            err = float(np.median(gt.closest(reg.mesh.vertices)["distance"]))
            size = float(np.max(gt.vertices.max(axis=0) - gt.vertices.min(axis=0)))
            mvs = reg.report["geometry"].get("mvs", {})
            rows.append((n, reg.report["views"]["registered"], t, 100 * err / size,
                         mvs.get("points", 0), reg.report["supported_fraction"]["stereo"]))
    head = ("| views | registered | " + " | ".join(STAGES)
            + " | total | of which MVS kernel | outside libs | glue | mesh to truth, median |"
            " MVS points | stereo-supported |")
    print(head)
    print("|" + "---|" * (len(STAGES) + 9))
    for n, r, t, err, npts, stereo in rows:
        cells = " | ".join(f"{t.get(s, 0.0):.2f}" for s in STAGES)
        print(f"| {n} | {r} | {cells} | {t['total']:.2f} | {t.get('kernels', 0.0):.2f} | "
              f"{100 * t['outside_library_fraction']:.1f} % | "
              f"{100 * t.get('glue_fraction', 0.0):.1f} % | {err:.2f} % | {npts} | "
              f"{100 * stereo:.0f} % |")


if __name__ == "__main__":
    main()
