"""Which dense compression model a commit fits by default (issue 14): each model on its
registry defaults, fitted to a real capture's dense tensor as the fit job fits it.

    .venv/bin/python -m bench.dense_defaults STORE [MODEL ...] [--timeout 200]

``STORE`` is an extract job's sample store (``samples.zarr`` under the data dir's blob
trees; it must hold a dense tensor: a dome or planar capture). Every model runs in a
process of its own with one BLAS thread (a worker's), killed after ``--timeout`` s. As in
the fit job (``service/jobs/fits.py``): the held-out images' entries are left out of the
fit, a compression model on a tensor with gaps is wrapped in EM (``make_dense``), the
held-out SER of every iterate offering a ``snapshot`` drives early stopping (patience 3)
and the best iterate is the result. Prints one JSON line per model: fit seconds, held-out
and training SER of the result, its bytes and compression ratio.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMPRESSION = ["pca", "tucker", "cp", "cta", "kcta", "std", "wcp", "wtucker", "em-tucker", "em-cp"]


def one(name: str, store_path: str) -> dict[str, object]:
    import numpy as np
    from threadpoolctl import threadpool_limits

    from acquisition.samples_store import SampleStore
    from fitting import registry
    from fitting.metrics import ser
    from service.jobs.fits import EarlyStopping

    dense = SampleStore.open(store_path).dense()
    if dense is None:
        raise SystemExit(f"{store_path}: no dense tensor")
    X, mask = dense.read()
    hold = np.broadcast_to((dense.holdout_mask[:, :, None] & mask)[..., None], X.shape)
    train = np.broadcast_to(mask[..., None], X.shape) & ~hold
    entry = registry.entry(name)
    directions = dense.directions() if "directions" in entry.needs else None
    idx = np.nonzero(hold)
    with threadpool_limits(1):
        model, wrapped = registry.make_dense(name, {}, complete=bool(train.all()),
                                             directions=directions)
        stop = EarlyStopping(3)

        def callback(it: int, info: dict[str, object]) -> bool:
            snap = info.get("snapshot")
            if not callable(snap):
                return False
            state = type(model).from_arrays(dict(snap()), model.get_params())
            return stop.update(it, ser(state.decompress_at(idx), X[idx]), snap)

        t0 = time.perf_counter()
        model.fit(X, mask=train, callback=callback)
        seconds = time.perf_counter() - t0
        if stop.keeps_best and stop.best_arrays is not None:
            model = type(model).from_arrays(dict(stop.best_arrays), model.get_params())
        Xh = model.decompress()
    return {"model": name, "shape": list(X.shape), "em_wrapped": wrapped,
            "seconds": round(seconds, 1), "evaluations": len(stop.curve),
            "stopped_at": stop.stopped_at, "best_iteration": stop.best_iteration,
            "heldout_ser": round(ser(Xh[hold], X[hold]), 4),
            "train_ser": round(ser(Xh[train], X[train]), 4), "nbytes": int(model.nbytes),
            "ratio": round(X.size * 4 / max(int(model.nbytes), 1), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("store")
    ap.add_argument("models", nargs="*", default=COMPRESSION)
    ap.add_argument("--timeout", type=float, default=200.0)
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(args.models[0], args.store)), flush=True)
        return
    for name in args.models:
        try:
            p = subprocess.run([sys.executable, "-m", "bench.dense_defaults", args.store, name, "--one"],
                               capture_output=True, text=True, timeout=args.timeout, cwd=ROOT)
            print(p.stdout.strip() or json.dumps({"model": name, "error": p.stderr[-300:]}),
                  flush=True)
        except subprocess.TimeoutExpired:
            print(json.dumps({"model": name, "seconds": f"> {args.timeout:g} (killed)"}),
                  flush=True)


if __name__ == "__main__":
    main()
