"""The default dense ``pca`` fit job of a capture, profiled stage by stage (bench/README.md,
*e2e.py*, the pca job's profile).

    PYTHONPATH=. .venv/bin/python bench/pca_job.py extract --store DIR [--rig dome] [--size medium] [--seed 0]
    PYTHONPATH=. .venv/bin/python bench/pca_job.py fit --store DIR [--json F] [--profile F]

``extract``: renders the synthetic capture, starts ``matacq serve`` (its embedded default),
uploads the capture and commits it with no options, exactly as ``bench/e2e.py`` does (so
the register job caps the texel count by the *default* fits' memory), cancels the queued
fits once the extract job has started (the cap was taken when the register job ran) and
copies the extract job's sample store to ``DIR``.

``fit``: the ``fit`` job's own code path on that store, in this process
(``service.jobs.fits``: ``_DenseData`` reads the tensor and builds the masks, the registry's
model — ``pca`` on its defaults inside EM — is fitted with the job's callback: the held-out
error of every iterate and early stopping on ``DEFAULT_PATIENCE``, the best iterate
restored; then the report's errors slab by slab, the directional refit and its errors, the
package), under a real job context on a fresh SQLite database. Prints seconds per stage
(each EM iteration, each held-out evaluation) and the errors the report would hold;
``--profile`` also writes a cProfile of the whole.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


# ============================================================================ extract

def _sample_store(data: Path) -> Path:
    """The one sample store under the service's data folder (a tree with a dense group)."""
    found = [p.parent for p in data.rglob("dense") if p.is_dir() and (p / "X").exists()]
    if len(found) != 1:
        raise RuntimeError(f"expected one sample store with a dense tensor, found {found}")
    return found[0]


def extract(args: argparse.Namespace) -> None:
    from acquisition.synthetic import render_capture
    from service.client import Client
    from tests.support.server import ADMIN, ServeProcess

    work = Path(tempfile.mkdtemp(prefix="matacq-bench-pca-"))
    try:
        t0 = time.perf_counter()
        render_capture(args.rig, work / "capture", size=args.size, seed=args.seed)
        print(f"rendered in {time.perf_counter() - t0:.0f} s", flush=True)
        data = work / "data"
        data.mkdir()
        srv = ServeProcess(data)
        try:
            with Client(srv.url, ADMIN) as c:
                cap = c.upload_capture(work / "capture")
                ids = list(c.commit(cap["id"])["jobs"])
                jobs = {j: c.job(j) for j in ids}
                ex = next(j for j, r in jobs.items() if r["kind"] == "extract")
                fits = [j for j, r in jobs.items() if r["kind"] == "fit"]
                deadline = time.monotonic() + args.timeout
                while c.job(ex)["state"] in ("queued",):  # register still running
                    if time.monotonic() > deadline:
                        raise TimeoutError("extract did not start")
                    time.sleep(1.0)
                for j in fits:  # the register job took its texel cap from them already
                    c.cancel(j)
                final = c.wait([ex], timeout_s=args.timeout)[ex]
                if final["state"] != "succeeded":
                    raise RuntimeError(f"extract {final['state']}: {final.get('error')}")
                for j in ids:
                    r = c.job(j)
                    print(f"{r['kind']:10} {r['state']:10} {r.get('params', {}).get('model', '')}")
                samples = c._json("GET", f"/v1/captures/{cap['id']}/samples")
                print(json.dumps((samples.get("stats") or samples).get("samples_per_texel", {})))
            src = _sample_store(data)
            if args.store.exists():
                shutil.rmtree(args.store)
            shutil.copytree(src, args.store)
            print(f"sample store copied to {args.store}")
        finally:
            srv.stop()
    finally:
        shutil.rmtree(work, ignore_errors=True)


# ================================================================================ fit

class Timers:
    """Seconds and calls per named stage; wraps functions in place."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.events: list[tuple[str, float]] = []

    def wrap(self, owner: Any, attr: str, name: str) -> None:
        fn = getattr(owner, attr)
        timers = self

        def timed(*a: Any, **k: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                dt = time.perf_counter() - t0
                timers.seconds[name] += dt
                timers.calls[name] += 1
                timers.events.append((name, dt))

        setattr(owner, attr, staticmethod(timed) if isinstance(
            owner.__dict__.get(attr), staticmethod) else timed)


def _context(tmp: str) -> Any:
    """A running fit job's context on a fresh SQLite database (the worker's threads)."""
    from service.jobs import JobContext
    from service.jobs.context import WorkerConfig, worker_threads
    from storage import jobs as jobrepo
    from storage import migrate
    from storage.db import Database

    url = f"sqlite:///{Path(tmp) / 'matacq.db'}"
    migrate.upgrade(url)
    db = Database(url)
    with db.session() as s:
        job_id = jobrepo.create_job(s, "fit", params={"model": "pca"}).id
    att = jobrepo.claim(db, job_id, 0, "tcp://w:1")
    with db.session() as s:
        job = jobrepo.get_job(s, job_id)
    cfg = WorkerConfig(database_url=url, data_dir=tmp, heartbeat_s=5.0,
                       progress_interval_s=0.0, retry_backoff_s=0.0)
    return JobContext(job, att, cfg, db, "tcp://w:1", threads=worker_threads())


def _open_dense(path: Path) -> Any:
    """A sample store's dense tensor, or that of a :func:`subset` (a bare dense group)."""
    import zarr

    from acquisition.samples_store import DenseTensor

    g = zarr.open_group(str(path), mode="r")
    return DenseTensor(g["dense"]) if "dense" in g else DenseTensor.open(path)


class _Dense:
    """What ``_DenseData`` asks of a sample store: its dense tensor."""

    def __init__(self, dense: Any) -> None:
        self._dense = dense

    def dense(self) -> Any:
        return self._dense


def subset(args: argparse.Namespace) -> None:
    """Every ``--every``-th texel of a store's dense tensor, as a dense store of its own
    (for quick experiments on the same capture; not what the job fits)."""
    import zarr

    src = _open_dense(args.store)
    keep = np.arange(0, src.shape[2], args.every)
    g = zarr.open_group(str(args.out), mode="w").create_group("dense")
    for name in ("X", "mask", "wo", "wi"):
        a = np.asarray(src.group[name][:, :, keep] if name in ("X", "mask")
                       else src.group[name][:, keep])
        g.create_array(name, data=a, chunks=(*a.shape[:2], 4096, *a.shape[3:])
                       if name in ("X", "mask") else (a.shape[0], 4096, 3))
    g.attrs.update(dict(src.group.attrs))
    print(f"{keep.size} of {src.shape[2]} texels written to {args.out}")


def run_fit(store_path: Path, params: dict[str, Any], timers: Timers) -> dict[str, Any]:
    """The fit job's dense path (``service.jobs.fits.fit`` less the publishing), timed."""
    from fitting import registry
    from fitting.tensor import pca as pca_mod
    from service.jobs import fits
    from service.jobs.fits import EarlyStopping, _callback, _DenseData, _patience

    D = _DenseData
    timers.wrap(D, "heldout_error", "held-out evaluation per iterate")
    timers.wrap(D, "errors", "report: training + held-out errors")
    timers.wrap(D, "_directional", "directional refit + its errors")
    timers.wrap(pca_mod, "factor_blocks", "pca: factor_blocks (Gram, eigh, scores)")
    with tempfile.TemporaryDirectory() as tmp:
        ctx = _context(tmp)
        store = _Dense(_open_dense(store_path))
        t0 = time.perf_counter()
        data = D(ctx, store, registry.entry("pca"))
        timers.seconds["read tensor + masks"] = time.perf_counter() - t0
        model = data.make(params.get("params", {}))
        stopping = EarlyStopping(_patience(params))
        cb = _callback(ctx, model, data, stopping)
        its: list[float] = []
        last = [time.perf_counter()]

        def callback(it: int, info: dict[str, Any]) -> bool:
            now = time.perf_counter()
            its.append(now - last[0])
            stop = cb(it, info)
            last[0] = time.perf_counter()
            return stop

        t0 = time.perf_counter()
        data.fit(model, callback)
        timers.seconds["fit (EM, incl. held-out evaluations)"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if stopping.keeps_best and stopping.best_arrays is not None:
            model = type(model).from_arrays(dict(stopping.best_arrays), model.get_params())
        timers.seconds["restore best iterate"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        train, heldout, described = data.report(model, fits._history(model),
                                                stopping.best_iteration)
        timers.seconds["report (errors + directional)"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        arrays, meta = data.package(model)
        buf = io.BytesIO()
        from acquisition.jsonable import jsonable
        from storage.package import write_package
        size = write_package(buf, model="pca", arrays=arrays, meta=jsonable(meta),
                             float_dtype="float32")
        timers.seconds["package"] = time.perf_counter() - t0
        assert heldout is not None
        interp = heldout.get("interpolated") or {}
        per = heldout.get("per_image") or {}
        iper = interp.get("per_image") or {}
        return {
            "shape": list(data.X.shape), "em_iterations": int(getattr(model, "n_iter_", 0)),
            "between_callbacks_s": its,
            "early_stopping": {k: v for k, v in stopping.report().items()},
            "train_ser": train["ser"], "heldout_ser": heldout["ser"],
            "heldout_rel_rms_median": per.get("rel_rms_median"),
            "interpolated_ser": interp.get("ser"),
            "interpolated_rel_rms_median": iper.get("rel_rms_median"),
            "directional_train_ser": (described.get("directional") or {}).get("train", {}).get("ser"),
            "package_bytes": size,
        }


def curve(args: argparse.Namespace) -> None:
    """Every EM iterate's errors as the report computes them (the model's training and
    held-out SER, the directional material's held-out SER and per-image relative RMS):
    iterate −1 is the PCA of the first fill (EM ``max_iter`` 0)."""
    from fitting import registry
    from service.jobs.fits import _DenseData

    with tempfile.TemporaryDirectory() as tmp:
        ctx = _context(tmp)
        data = _DenseData(ctx, _Dense(_open_dense(args.store)), registry.entry("pca"))
        rows = []

        def judge(it: int, model: Any) -> None:
            t0 = time.perf_counter()
            train, held = data.errors(model)
            d = data._directional(model, held)
            assert held is not None
            interp = held.get("interpolated") or {}
            rows.append({"iteration": it, "train_ser": train["ser"], "heldout_ser": held["ser"],
                         "interp_ser": interp.get("ser"),
                         "interp_rel_rms_median": (interp.get("per_image") or {}).get(
                             "rel_rms_median"),
                         "directional_train_ser": (d.get("train") or {}).get("ser")})
            print(rows[-1], f"({time.perf_counter() - t0:.0f} s)", flush=True)

        first = data.make({})
        first.max_iter = 0
        first.fit(data.X, mask=data.train)
        judge(-1, first)
        model = data.make({})
        model.max_iter = args.iterations

        def callback(it: int, info: dict[str, Any]) -> bool:
            snap = info["snapshot"]
            judge(it, type(model).from_arrays(dict(snap()), model.get_params()))
            return False

        data.fit(model, callback)
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1))


def fit(args: argparse.Namespace) -> None:
    params: dict[str, Any] = {"model": "pca", "params": json.loads(args.params)}
    if args.patience is not None:
        params["early_stopping"] = {"patience": args.patience}
    timers = Timers()
    prof = cProfile.Profile() if args.profile else None
    t0 = time.perf_counter()
    if prof is not None:
        prof.enable()
    out = run_fit(args.store, params, timers)
    if prof is not None:
        prof.disable()
        prof.dump_stats(str(args.profile))
    total = time.perf_counter() - t0
    print(f"pca job on {'×'.join(map(str, out['shape']))}: {total:.1f} s, "
          f"{out['em_iterations']} EM iterations")
    for name in sorted(timers.seconds, key=lambda n: -timers.seconds[n]):
        print(f"  {name:48} {timers.seconds[name]:8.1f} s  ({timers.calls.get(name, 1)} calls)")
    print("  between callbacks (s):", " ".join(f"{s:.1f}" for s in out["between_callbacks_s"]))
    print("  held-out evaluations (s):", " ".join(
        f"{dt:.1f}" for n, dt in timers.events if n.startswith("held-out")))
    es = out["early_stopping"]
    print("  curve:", " ".join(f"{p['iteration']}:{p['heldout_ser']:.4f}" for p in es["curve"]),
          f"best {es['best_iteration']}, stopped at {es['stopped_at']}")
    for k in ("train_ser", "heldout_ser", "heldout_rel_rms_median", "interpolated_ser",
              "interpolated_rel_rms_median", "directional_train_ser", "package_bytes"):
        print(f"  {k}: {out[k]}")
    if args.json:
        args.json.write_text(json.dumps({"total_s": total, "stages": dict(timers.seconds),
                                         **out}, indent=1, default=float))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("extract")
    e.add_argument("--store", type=Path, required=True)
    e.add_argument("--rig", default="dome")
    e.add_argument("--size", default="medium")
    e.add_argument("--seed", type=int, default=0, help="the capture's (the e2e test: 1)")
    e.add_argument("--timeout", type=float, default=7200.0)
    f = sub.add_parser("fit")
    f.add_argument("--store", type=Path, required=True)
    f.add_argument("--params", default="{}", help="the pca fit's params (JSON)")
    f.add_argument("--patience", type=int, help="early_stopping.patience (default: the job's)")
    f.add_argument("--json", type=Path)
    f.add_argument("--profile", type=Path, help="write a cProfile of the fit here")
    c = sub.add_parser("curve")
    c.add_argument("--store", type=Path, required=True)
    c.add_argument("--iterations", type=int, default=6)
    c.add_argument("--json", type=Path)
    s = sub.add_parser("subset")
    s.add_argument("--store", type=Path, required=True)
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--every", type=int, default=8)
    args = ap.parse_args()
    {"extract": extract, "fit": fit, "subset": subset, "curve": curve}[args.cmd](args)


if __name__ == "__main__":
    main()
