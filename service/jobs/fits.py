"""The ``fit`` job: a material model fitted to a capture's samples, published as a package.

``params = {"model": name, "params": {...}}``, ``name`` one of :mod:`fitting.registry`.
The registry says what the model consumes: the irregular samples (read chunk by chunk on
the Dask cluster for a ``chunked`` model, in memory otherwise) or the capture's dense
``X[view, light, texel, channel]`` (with its local directions when the model needs them).
Whichever it is, the job fits it once, reports SER/RMS on training data and on the
held-out images it never saw (per image too; relit on the registered mesh for a model of
the samples), checkpoints where the model can resume, and publishes the package. This
module names no model.
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from acquisition import rig as rigs
from acquisition.jsonable import jsonable
from acquisition.samples_store import SampleStore
from fitting import registry
from fitting.metrics import per_group_errors, rms, ser
from fitting.registry import InvalidParams, ModelEntry
from fitting.samples import Samples
from service.jobs import JobContext, JobInputError, job_kind
from service.jobs.pipeline import SAMPLES
from storage.materials import PACKAGE, REPORT
from storage.package import split_model_arrays, write_package

MAX_EVAL_SAMPLES = 500_000


@dataclass(frozen=True)
class StoreChunks:
    """Loads chunk ``i`` of a sample store (training images only); picklable for Dask."""

    path: str

    def __call__(self, i: int) -> Samples:
        return SampleStore.open(self.path).read_chunk(i, holdout=False)[0]


def check_spec(model: str, params: dict[str, Any]) -> None:
    """Raise :class:`~fitting.base.InvalidParams` (a ValueError; ``param`` names the
    parameter where known) for an unknown model, a parameter it does not take, or a value
    its own validation refuses: what a fit job would fail on, found before it is queued."""
    registry.check_params(model, params)


def samples_store(ctx: JobContext) -> SampleStore:
    arts = ctx.parent_artifacts(SAMPLES, "no sample store among this job's parents: fit after "
                                "an extract job")
    return SampleStore.open(ctx.tree_path(arts[SAMPLES]))


def _mapper(ctx: JobContext, loader: StoreChunks, n_chunks: int) -> tuple[Any, Any]:
    """A Dask mapper when running on a worker with several chunks, else local."""
    if n_chunks > 1:
        cm = ctx.dask_client()  # secedes and never rejoins: the result is published at once
        client = cm.__enter__()
        if client is not None:
            from service.jobs.dask_map import DaskChunkMapper

            return DaskChunkMapper(client, loader, ctx.attempt_dir("dask")), cm  # kernels' state
        cm.__exit__(None, None, None)

    def local(fn: Any, chunks: Any) -> list[Any]:
        return [fn(loader(c)) for c in chunks]

    return local, None


def heldout_samples(store: SampleStore) -> tuple[Samples, np.ndarray]:
    """The held-out images' samples with weight (at most ``MAX_EVAL_SAMPLES``, seeded)."""
    held, held_image = store.read_all(holdout=True)
    keep = held.weight > 0  # masked samples (saturated, invalid) carry no truth
    held, held_image = held.take(keep), held_image[keep]
    if len(held) > MAX_EVAL_SAMPLES:
        idx = np.sort(np.random.default_rng(0).choice(len(held), MAX_EVAL_SAMPLES, replace=False))
        held, held_image = held.take(idx), held_image[idx]
    return held, held_image


def _execution(ctx: JobContext) -> dict[str, Any]:
    """The kernel backend and threads this job's fit runs with (passed to ``fit``: two
    jobs on one worker may choose differently)."""
    backend = ctx.cfg.ssf_backend
    if backend not in registry.available_backends():  # numba missing here: the numpy reference works
        backend = "numpy"
    return {"backend": backend, "threads": ctx.cfg.ssf_threads or ctx.threads}


# ================================================================== what the model consumes

class _SampleData:
    """The irregular samples: training chunks (or all of them in memory), held-out samples."""

    def __init__(self, ctx: JobContext, store: SampleStore, entry: ModelEntry) -> None:
        if store.n_samples == 0 or not store.chunks():
            raise JobInputError("the sample store is empty: no texel was seen lit")
        self.ctx, self.store, self.entry = ctx, store, entry
        self.held, self.held_image = heldout_samples(store)

    def make(self, params: dict[str, Any]) -> Any:
        return registry.make_model(self.entry.name, params)

    def describe(self) -> str:
        return f"{self.store.n_texels} texels ({self.store.n_samples} samples)"

    def fit(self, model: Any, callback: Any) -> None:
        store, ctx = self.store, self.ctx
        kw: dict[str, Any] = {"n_texels": store.n_texels, "callback": callback,
                              "eval_set": self.held if len(self.held) else None,
                              **_execution(ctx)}
        if not self.entry.chunked:
            train, _ = store.read_all(holdout=False)
            model.fit(train.take(train.weight > 0), **kw)
            return
        chunks = list(range(len(store.chunks())))
        mapper, cm = _mapper(ctx, StoreChunks(str(store.path)), len(chunks))
        try:
            model.fit(chunks, map_chunks=mapper, warm_start=ctx.load_checkpoint(), **kw)
        finally:
            if cm is not None:
                cm.__exit__(None, None, None)

    def report(self, model: Any) -> dict[str, Any]:
        store, held = self.store, self.held
        history = [{k: v for k, v in h.items() if isinstance(v, int | float | bool)}
                   for h in getattr(model, "history_", [])]
        last = history[-1] if history else {}
        out: dict[str, Any] = {
            "samples": store.n_samples, "texels": store.n_texels,
            "train": {"ser": last.get("ser"), "rms": last.get("rms")},
            "heldout": {"ser": last.get("eval_ser"), "rms": last.get("eval_rms"),
                        "samples": len(held), "images": store.holdout_images},
            "history": history,
        }
        if len(held):
            pred = model.predict(held.texel, held.wi, held.wo)
            h = out["heldout"]
            h["ser"] = ser(pred, held.value, held.weight[:, None])
            h["rms"] = rms(pred, held.value, held.weight[:, None])
            h["per_image"] = per_group_errors(pred, held.value, self.held_image, held.weight)
            h["per_image"]["negative_fraction"] = float(
                np.mean(model.predict_brdf(held.texel, held.wi, held.wo) < 0))
        return out

    def relit(self, model: Any) -> tuple[dict[str, Any] | None, list[str]]:
        self.ctx.progress(0.99, "relighting held-out images", force=True)
        return heldout_relit(self.ctx, model, self.store)

    def package(self, model: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        return split_model_arrays(model.to_arrays())


class _DenseData:
    """The dense tensor with its observation mask, split into training and held-out entries."""

    def __init__(self, ctx: JobContext, store: SampleStore, entry: ModelEntry) -> None:
        dense = store.dense()
        if dense is None:
            raise JobInputError(
                f"model {entry.name!r} needs a dense tensor, which only rigs with fixed cameras "
                f"and lights ({rigs.names(rigs.kinds_where(lambda p: p.fixed_directions))}) "
                "give; fit a model of the irregular samples instead "
                f"({', '.join(n for n, e in registry.MODELS.items() if e.consumes == 'samples')})")
        self.ctx, self.entry, self.dense = ctx, entry, dense
        self.X, self.mask = dense.read()
        X, mask = self.X, self.mask
        self.hold = np.broadcast_to((dense.holdout_mask[:, :, None] & mask)[..., None], X.shape)
        self.train = np.broadcast_to(mask[..., None], X.shape) & ~self.hold
        self.wrapped = False

    def make(self, params: dict[str, Any]) -> Any:
        directions = self.dense.directions() if "directions" in self.entry.needs else None
        model, self.wrapped = registry.make_dense(
            self.entry.name, params, complete=bool(self.train.all()), directions=directions)
        return model

    def describe(self) -> str:
        return f"a {'×'.join(map(str, self.X.shape))} tensor"

    def fit(self, model: Any, callback: Any) -> None:
        with registry.execution(**_execution(self.ctx)):  # for a model with kernels inside
            model.fit(self.X, mask=self.train, callback=callback)

    def spec(self, model: Any) -> dict[str, Any]:
        return {"model": model.name, **registry.stored_params(model)}

    def report(self, model: Any) -> dict[str, Any]:
        X, train, hold = self.X, self.train, self.hold
        Xh = model.decompress()
        out: dict[str, Any] = {
            "spec": self.spec(model), "em_wrapped": self.wrapped, "shape": list(X.shape),
            "raw_bytes": int(X.size) * 4, "observed_fraction": float(self.mask.mean()),
            "train": {"ser": ser(Xh[train], X[train]), "rms": rms(Xh[train], X[train])},
            "heldout": ({"ser": ser(Xh[hold], X[hold]), "rms": rms(Xh[hold], X[hold]),
                         "entries": int(hold.sum())} if hold.any() else None),
            "ratio": float(X.size * 4 / max(int(model.nbytes), 1)),
        }
        if hold.any():
            image = np.broadcast_to(self.dense.image_ids[:, :, None, None], X.shape)
            out["heldout"]["per_image"] = per_group_errors(Xh[hold][:, None], X[hold][:, None],
                                                           image[hold])
        return out

    def relit(self, model: Any) -> tuple[dict[str, Any] | None, list[str]]:
        return None, []  # a dense model is indexed by (view, light): it cannot be relit

    def package(self, model: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        arrays, meta = split_model_arrays(model.to_arrays())
        meta["spec"] = self.spec(model)
        meta["views"], meta["lights"] = self.dense.view_ids, self.dense.light_ids
        return arrays, meta


def _callback(ctx: JobContext, model: Any) -> Any:
    """Progress (and checkpoints, where the model offers them) after every iteration."""
    max_iter = int(getattr(model, "max_iter", 0) or 0)
    cap = max(max_iter, 1)

    def callback(it: int, info: dict[str, Any]) -> bool:
        if "checkpoint" in info:
            ctx.save_checkpoint(info["checkpoint"]())
        fraction = float(info["fraction"]) if "fraction" in info else it / cap
        msg = f"{info.get('stage', 'iteration')} {it}" + (f" of at most {max_iter}"
                                                           if max_iter else "")
        if "ser" in info:
            msg += f": train SER {info['ser']:.4g}"
        elif "error" in info:
            msg += f": relative error {info['error']:.4g}"
        if "eval_ser" in info:
            msg += f", held-out SER {info['eval_ser']:.4g}"
        ctx.progress(min(0.05 + 0.9 * fraction, 0.99), msg)
        return False

    return callback


@job_kind("fit")
def fit(ctx: JobContext) -> dict[str, Any]:
    name = ctx.params.get("model")
    params = ctx.params.get("params", {})
    if not isinstance(params, dict):
        raise JobInputError("params must be an object")
    try:
        entry = registry.entry(name)
    except InvalidParams as exc:
        raise JobInputError(str(exc)) from None
    store = samples_store(ctx)
    data: _SampleData | _DenseData = (_SampleData if entry.consumes == "samples"
                                      else _DenseData)(ctx, store, entry)
    try:
        model = data.make(params)
        model.check_params()
    except (TypeError, ValueError) as exc:
        raise JobInputError(str(exc)) from None
    ctx.progress(0.02, f"fitting {name} to {data.describe()}")
    t0 = time.perf_counter()
    try:
        data.fit(model, _callback(ctx, model))
    except ValueError as exc:
        raise JobInputError(f"{name}: {exc}") from None
    report: dict[str, Any] = {
        "model": name, "params": registry.stored_params(model),
        "iterations": int(getattr(model, "n_iter_", 0)),
        "seconds": time.perf_counter() - t0, "nbytes": int(model.nbytes),
        **data.report(model),
    }
    report["warnings"] = quality_warnings(report, ctx.cfg.fit_warn_rel_rms)
    relit, relit_warnings = data.relit(model)
    if relit is not None:
        report["heldout"]["relit"] = relit
    report["warnings"] += relit_warnings
    arrays, meta = data.package(model)
    return _publish(ctx, name, arrays, meta, report)


# ============================================================================ held-out relit

def _ancestor_artifacts(ctx: JobContext, names: tuple[str, ...]) -> dict[str, Any] | None:
    """The artifacts of the nearest ancestor job that produced all of ``names``."""
    from storage import jobs as jobrepo

    with ctx.db.session() as s:
        return jobrepo.nearest_ancestor_artifacts(s, ctx.job_id, names)


def heldout_relit(ctx: JobContext, model: Any, store: SampleStore
                  ) -> tuple[dict[str, Any] | None, list[str]]:
    """The held-out images relit on the registered mesh
    (:func:`acquisition.relight_report.relit_heldout`), the registration and the capture
    found among the fit's ancestor jobs; pictures become ``heldout/*.png`` artifacts.
    Never fails the fit: what is missing becomes a warning."""
    if not store.holdout_images:
        return None, []
    try:
        return _heldout_relit(ctx, model, store)
    except Exception as exc:  # a report section, not the fit: say why it is absent
        from service.jobs import JobCancelled

        if isinstance(exc, JobCancelled):
            raise
        return None, [f"held-out images not relit: {type(exc).__name__}: {exc}"]


def _heldout_relit(ctx: JobContext, model: Any, store: SampleStore
                   ) -> tuple[dict[str, Any] | None, list[str]]:
    from acquisition.extract import ExtractOptions
    from acquisition.registration import RegistrationOutputs, outputs
    from acquisition.relight_report import relit_heldout
    from service.jobs.pipeline import _resolved, registered_capture

    arts = _ancestor_artifacts(ctx, (outputs.MESH, outputs.TEXELS, outputs.CAMERAS))
    if arts is None:
        return None, ["held-out images not relit: no registration (mesh, texel map, cameras) "
                      "among this fit's ancestor jobs"]
    extract_arts = _ancestor_artifacts(ctx, (SAMPLES,)) or {}
    opts = ExtractOptions.from_params({})
    if REPORT in extract_arts:
        try:
            with open(ctx.blob_path(extract_arts[REPORT])) as f:
                opts = ExtractOptions.from_params(json.load(f).get("options") or {})
        except (OSError, ValueError, TypeError):
            pass
    reg = RegistrationOutputs(mesh=ctx.blob_path(arts[outputs.MESH]),
                              cameras=ctx.blob_path(arts[outputs.CAMERAS]),
                              texels=ctx.tree_path(arts[outputs.TEXELS])).read()
    _cap, capture, files = _resolved(ctx)

    def put_image(name: str, png: bytes, meta: dict[str, Any]) -> None:
        ctx.put_artifact(name, png, media_type="image/png", meta=meta)

    try:
        return relit_heldout(model.predict, reg, registered_capture(capture, reg), files.local,
                             store.holdout_images, store.n_texels, options=opts,
                             put_image=put_image, check=ctx.check,
                             progress=lambda msg: ctx.progress(0.99, msg))
    finally:
        files.cleanup()


# ================================================================================ report

def quality_warnings(report: dict[str, Any], limit: float) -> list[str]:
    """Warnings a user must see when a fit does not predict the images it did not see."""
    out = []
    per = (report.get("heldout") or {}).get("per_image")
    if per is None:
        out.append("no held-out images: the fit's error on unseen data is unknown")
        return out
    med = per.get("rel_rms_median")
    if med is not None and np.isfinite(med) and med > limit:
        out.append(f"held-out relative RMS {med:.3g} (median over {len(per['groups'])} images, "
                   f"p90 {per['rel_rms_p90']:.3g}) is above {limit:g}: the material does not "
                   "predict the images it did not see")
    neg = per.get("negative_fraction", 0.0)
    if neg > 0.001:
        out.append(f"{neg:.1%} of the predicted held-out reflectance values are negative")
    return out


def _publish(ctx: JobContext, model: str, arrays: dict[str, Any], meta: dict[str, Any],
             report: dict[str, Any]) -> dict[str, Any]:
    buf = io.BytesIO()
    size = write_package(buf, model=model, arrays=arrays, meta=jsonable(meta),
                         float_dtype=str(ctx.params.get("package_dtype", "float32")))
    ctx.put_artifact(PACKAGE, buf.getvalue(), media_type="application/vnd.matacq.material",
                     meta={"model": model})
    report["package_bytes"] = size
    ctx.put_artifact(REPORT, json.dumps(jsonable(report), indent=1).encode(),
                     media_type="application/json")
    out = {k: report[k] for k in ("model", "train", "heldout", "nbytes", "package_bytes",
                                  "seconds", "warnings") if k in report}
    if out.get("heldout") and "per_image" in out["heldout"]:  # the record keeps the summary
        out["heldout"] = {**out["heldout"], "per_image": {
            k: v for k, v in out["heldout"]["per_image"].items() if k != "groups"}}
    return jsonable(out)
