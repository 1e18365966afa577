"""The ``fit`` job: a material model fitted to a capture's samples, published as a package.

``params = {"model": name, "params": {...}, "early_stopping": {"patience": n}}``, ``name``
one of :mod:`fitting.registry`.
The registry says what the model consumes: the irregular samples (read chunk by chunk on
the Dask cluster for a ``chunked`` model, in memory otherwise) or the capture's dense
``X[view, light, texel, channel]`` (with its local directions when the model needs them).
Whichever it is, the job fits it once, reports SER/RMS on training data and on the
held-out images it never saw (per image too; relit on the registered mesh for a model of
the samples), checkpoints where the model can resume, and publishes the package. This
module names no model.

Held-out data never enter the fit: a model of the samples is given the training images'
samples (``holdout=False``) and sees the held-out ones only as ``eval_set``, which it
evaluates and never fits; a dense model is given the mask of the training entries. The
held-out error of each iterate steers one choice, early stopping (:class:`EarlyStopping`):
the fit stops once the held-out SER has not improved for ``patience`` evaluations, and the
published material is the iterate with the lowest one (so the held-out error it reports
is that of a selected iterate: slightly optimistic, like any validation-selected model).
"""

from __future__ import annotations

import io
import json
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any, TypedDict, TypeVar

import numpy as np
from numpy.typing import NDArray

from acquisition import rig as rigs
from acquisition.jsonable import jsonable
from acquisition.samples_store import SampleStore
from fitting import registry
from fitting.metrics import GroupErrors, Sums, per_group_errors, rms, ser
from fitting.registry import InvalidParams, ModelEntry
from fitting.samples import Samples
from service.jobs import JobContext, JobInputError, job_kind
from service.jobs.pipeline import SAMPLES
from storage.jobs import ArtifactRef
from storage.materials import PACKAGE, REPORT
from storage.package import split_model_arrays, write_package

MAX_EVAL_SAMPLES = 500_000
#: Tensor entries a dense fit's errors are evaluated on at a time (:meth:`_DenseData._entries`):
#: the model's values on the slab (``decompress_slab``: a PCA's rows, 4 B an entry; another
#: model's ``decompress_at`` on the slab's grid holds a few index arrays and a gathered
#: factor row per entry, ≈ 900 B an entry at rank 100, ≈ 60 MiB a slab, inside the job's
#: 256 MiB)
DENSE_EVAL_ENTRIES = 1 << 16
#: The most entries a slab reconstructed whole may have, whatever the model says (its
#: ``slab_entries``: a PCA's 1 << 20, ≈ 20 B an entry with the selected values, indices
#: and data: ≈ 20 MiB a slab)
DENSE_EVAL_ENTRIES_MAX = 1 << 20
#: The least fraction of a slab's entries an error pass must need for the slab to be
#: reconstructed whole rather than gathered entry by entry. A rank-107 PCA on every 8th
#: texel of the medium dome: held-out entries (1.8 % of the (view, light, texel) entries)
#: 0.6–0.8 s gathered, 2.9 s whole; training entries (17.5 %) 4.1 s gathered, 3.8 s whole.
DENSE_SLAB_DENSITY = 0.05
#: Held-out evaluations without a new best before a fit stops (a job's
#: ``early_stopping.patience`` overrides it; 0 turns early stopping off and publishes the
#: last iterate). An SSF evaluates once per sweep, a microfacet fit once per refinement
#: step and residual sweep: 3 lets a plateau of two sweeps pass.
DEFAULT_PATIENCE = 3

#: A model's hyper-parameters, as a request gives them and the registry stores them.
Params = dict[str, Any]
#: A model's ``to_arrays()``: arrays and a JSON-able ``meta``.
Arrays = Mapping[str, object]
Callback = Callable[[int, dict[str, Any]], bool]
R = TypeVar("R")


# ===================================================================== the report's shape

class Errors(TypedDict):
    """SER and RMS of a set of values (None where unknown)."""

    ser: float | None
    rms: float | None


class InterpolatedErrors(Errors, total=False):
    """A dense model's material as the viewer draws it, on the held-out images."""

    per_image: dict[str, object]


class HeldoutErrors(Errors, total=False):
    """The errors on the held-out images, with how much was held out."""

    #: a dense model: the errors of the material a viewer draws (interpolated between the
    #: captured directions, :mod:`fitting.tensor.directional`) at the held-out entries'
    #: own directions, per held-out image too; ``ser``/``rms`` are the model's at its
    #: (view, light) indices
    interpolated: InterpolatedErrors
    samples: int
    images: list[int]
    entries: int
    per_image: dict[str, object]
    relit: Mapping[str, object]


class CurvePoint(TypedDict):
    """One held-out evaluation during the fit."""

    iteration: int
    heldout_ser: float
    #: False for an evaluation of a state the fit cannot keep (a grid search value)
    iterate: bool


class EarlyStoppingReport(TypedDict):
    """What early stopping saw and did."""

    patience: int
    stopped_early: bool
    #: the iteration at which the fit was stopped (None: it ran to its own end)
    stopped_at: int | None
    best_iteration: int | None
    best_heldout_ser: float | None
    #: the published material is the best iterate, not the last one
    restored_best: bool
    curve: list[CurvePoint]


HistoryEntry = dict[str, int | float | bool]


class Facts(TypedDict, total=False):
    """What was fitted: the samples, or the dense tensor and the model's compression."""

    samples: int
    texels: int
    spec: Params
    em_wrapped: bool
    shape: list[int]
    raw_bytes: int
    observed_fraction: float
    ratio: float
    #: a dense model's directional material: terms, truncation error, its training errors
    directional: Params


class FitReport(Facts):
    """``report.json`` of a fit (the job's result keeps its summary, :func:`_summary`)."""

    model: str
    params: Params
    iterations: int
    seconds: float
    nbytes: int
    train: Errors
    heldout: HeldoutErrors | None
    early_stopping: EarlyStoppingReport
    warnings: list[str]
    history: list[HistoryEntry]
    package_bytes: int | None


class Summary(TypedDict):
    """The job's result and the material record's report: the report without the history
    and the per-image rows."""

    model: str
    train: Errors
    heldout: HeldoutErrors | None
    nbytes: int
    package_bytes: int | None
    seconds: float
    warnings: list[str]
    early_stopping: EarlyStoppingReport


# ======================================================================== shared helpers

@dataclass(frozen=True)
class StoreChunks:
    """Loads chunk ``i`` of a sample store (training images only); picklable for Dask."""

    path: str

    def __call__(self, i: int) -> Samples:
        return SampleStore.open(self.path).read_chunk(i, holdout=False)[0]


def check_spec(model: str, params: Params) -> None:
    """Raise :class:`~fitting.base.InvalidParams` (a ValueError; ``param`` names the
    parameter where known) for an unknown model, a parameter it does not take, or a value
    its own validation refuses: what a fit job would fail on, found before it is queued."""
    registry.check_params(model, params)


def samples_store(ctx: JobContext) -> SampleStore:
    arts = ctx.parent_artifacts(SAMPLES, "no sample store among this job's parents: fit after "
                                "an extract job")
    return SampleStore.open(ctx.tree_path(arts[SAMPLES]))


Mapper = Callable[[Callable[[Samples], R], Sequence[int]], list[R]]


def _mapper(ctx: JobContext, loader: StoreChunks, n_chunks: int
            ) -> tuple[Callable[..., list[Any]], AbstractContextManager[Any] | None]:
    """A Dask mapper when running on a worker with several chunks, else local."""
    if n_chunks > 1:
        cm = ctx.dask_client()  # secedes and never rejoins: the result is published at once
        client = cm.__enter__()
        if client is not None:
            from service.jobs.dask_map import DaskChunkMapper

            return DaskChunkMapper(client, loader, ctx.attempt_dir("dask")), cm  # kernels' state
        cm.__exit__(None, None, None)

    def local(fn: Callable[[Samples], R], chunks: Sequence[int]) -> list[R]:
        return [fn(loader(c)) for c in chunks]

    return local, None


def heldout_samples(store: SampleStore) -> tuple[Samples, NDArray[np.int32]]:
    """The held-out images' samples with weight (at most ``MAX_EVAL_SAMPLES``, seeded)."""
    held, held_image = store.read_all(holdout=True)
    keep = held.weight > 0  # masked samples (saturated, invalid) carry no truth
    held, held_image = held.take(keep), held_image[keep]
    if len(held) > MAX_EVAL_SAMPLES:
        idx = np.sort(np.random.default_rng(0).choice(len(held), MAX_EVAL_SAMPLES, replace=False))
        held, held_image = held.take(idx), held_image[idx]
    return held, held_image


@dataclass(frozen=True)
class Execution:
    """The kernel backend and threads this job's fit runs with (passed to ``fit``: two
    jobs on one worker may choose differently)."""

    backend: str
    threads: int

    @classmethod
    def of(cls, ctx: JobContext) -> Execution:
        backend = ctx.cfg.ssf_backend
        if backend not in registry.available_backends():  # numba missing: numpy works
            backend = "numpy"
        return cls(backend, ctx.cfg.ssf_threads or ctx.threads)


# ========================================================================= early stopping

@dataclass
class EarlyStopping:
    """Watches the held-out error of each iterate; says stop once it has risen ``patience``
    evaluations in a row (0: never), and keeps the best iterate's arrays.

    Rising, not "no new best": an alternating fit's held-out error often climbs for a few
    sweeps after the first and then falls below it (measured on the tiny dome: SER 0.168,
    0.182, 0.186, 0.181, 0.175, 0.171, … 0.154 at sweep 12); stopping on "no new best"
    published sweep 1.

    An evaluation counts only where the model offers the iterate (a ``snapshot``): the
    state of a grid search is recorded in the curve but neither kept nor counted."""

    patience: int
    curve: list[CurvePoint] = field(default_factory=list)
    best_ser: float = math.inf
    best_iteration: int | None = None
    best_arrays: Arrays | None = None
    last_iteration: int | None = None
    last_ser: float | None = None
    rising: int = 0
    stopped_at: int | None = None

    def update(self, iteration: int, heldout_ser: float,
               snapshot: Callable[[], Arrays] | None) -> bool:
        """Record one evaluation; True when the fit should stop."""
        self.curve.append({"iteration": iteration, "heldout_ser": heldout_ser,
                           "iterate": snapshot is not None})
        if snapshot is None or self.patience <= 0:
            return False
        rose = self.last_ser is not None and heldout_ser > self.last_ser
        self.last_iteration, self.last_ser = iteration, heldout_ser
        if heldout_ser < self.best_ser:
            self.best_ser, self.best_iteration = heldout_ser, iteration
            self.best_arrays = snapshot()
        self.rising = self.rising + 1 if rose else 0
        if self.rising >= self.patience:
            self.stopped_at = iteration
            return True
        return False

    # -- across a restart: the state rides in the fit's checkpoint -----------------------
    PREFIX = "early_stopping."

    def to_checkpoint(self) -> dict[str, NDArray[Any]]:
        """This state as checkpoint arrays (beside the model's own), so that a fit resumed
        after a restart judges its iterates as an uninterrupted one would."""
        out: dict[str, NDArray[Any]] = {}
        other: dict[str, object] = {}  # what is not a numeric array rides as JSON
        for k, v in (self.best_arrays or {}).items():
            a = np.asarray(v) if isinstance(v, np.ndarray | int | float | bool) else None
            if a is not None and a.dtype.kind in "biuf":
                out[self.PREFIX + "best." + k] = a
            else:
                other[k] = jsonable(v)
        state = {"curve": self.curve, "best_ser": self.best_ser if self.best_iteration
                 is not None else None, "best_iteration": self.best_iteration,
                 "last_iteration": self.last_iteration, "last_ser": self.last_ser,
                 "rising": self.rising,
                 "best_other": other}
        out[self.PREFIX + "state"] = np.frombuffer(json.dumps(state).encode(), np.uint8)
        return out

    def restore(self, checkpoint: Mapping[str, NDArray[Any]]) -> None:
        """Take back the state :meth:`to_checkpoint` saved (none: a fresh start)."""
        raw = checkpoint.get(self.PREFIX + "state")
        if raw is None:
            return
        state = json.loads(bytes(np.asarray(raw, np.uint8)).decode())
        self.curve = list(state["curve"])
        self.best_ser = math.inf if state["best_ser"] is None else float(state["best_ser"])
        self.best_iteration = state["best_iteration"]
        self.last_iteration = state["last_iteration"]
        self.last_ser = state["last_ser"]
        self.rising = int(state["rising"])
        best: dict[str, object] = {k[len(self.PREFIX) + 5:]: v for k, v in checkpoint.items()
                                   if k.startswith(self.PREFIX + "best.")}
        best.update(state.get("best_other") or {})
        self.best_arrays = best or None

    @classmethod
    def model_part(cls, checkpoint: dict[str, NDArray[Any]] | None
                   ) -> dict[str, NDArray[Any]] | None:
        """The model's own arrays of a checkpoint (what its ``warm_start`` takes)."""
        if checkpoint is None:
            return None
        return {k: v for k, v in checkpoint.items() if not k.startswith(cls.PREFIX)}

    @property
    def keeps_best(self) -> bool:
        """The last iterate is not the best one: publish the best instead."""
        return self.best_arrays is not None and self.best_iteration != self.last_iteration

    def report(self) -> EarlyStoppingReport:
        return {"patience": self.patience, "stopped_early": self.stopped_at is not None,
                "stopped_at": self.stopped_at, "best_iteration": self.best_iteration,
                "best_heldout_ser": self.best_ser if self.best_iteration is not None else None,
                "restored_best": self.keeps_best, "curve": self.curve}


def _patience(params: Mapping[str, object]) -> int:
    spec = params.get("early_stopping", {})
    value = spec.get("patience", DEFAULT_PATIENCE) if isinstance(spec, dict) else spec
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise JobInputError(f"early_stopping.patience must be an integer >= 0, got {value!r}")
    return value


# ================================================================== what the model consumes

class _SampleData:
    """The irregular samples: training chunks (or all of them in memory), held-out samples."""

    def __init__(self, ctx: JobContext, store: SampleStore, entry: ModelEntry) -> None:
        if store.n_samples == 0 or not store.chunks():
            raise JobInputError("the sample store is empty: no texel was seen lit")
        self.ctx, self.store, self.entry = ctx, store, entry
        self.held, self.held_image = heldout_samples(store)

    def make(self, params: Params) -> Any:
        return registry.make_model(self.entry.name, params)

    def describe(self) -> str:
        return f"{self.store.n_texels} texels ({self.store.n_samples} samples)"

    def heldout_error(self, model: Any, info: Mapping[str, object]) -> float | None:
        """The held-out SER the model reported for this iteration (its ``eval_set``)."""
        value = info.get("eval_ser")
        return float(value) if isinstance(value, int | float) else None

    def fit(self, model: Any, callback: Callback) -> None:
        store, ctx, run = self.store, self.ctx, Execution.of(self.ctx)
        eval_set = self.held if len(self.held) else None  # evaluated only, never fitted
        if not self.entry.chunked:
            train, _ = store.read_all(holdout=False, weighted=True)
            model.fit(train, n_texels=store.n_texels, callback=callback,
                      eval_set=eval_set, backend=run.backend, threads=run.threads)
            return
        chunks = list(range(len(store.chunks())))
        mapper, cm = _mapper(ctx, StoreChunks(str(store.path)), len(chunks))
        try:
            model.fit(chunks, n_texels=store.n_texels, callback=callback, eval_set=eval_set,
                      backend=run.backend, threads=run.threads, map_chunks=mapper,
                      warm_start=EarlyStopping.model_part(ctx.load_checkpoint()))
        finally:
            if cm is not None:
                cm.__exit__(None, None, None)

    def report(self, model: Any, history: list[HistoryEntry], iteration: int | None
               ) -> tuple[Errors, HeldoutErrors | None, Facts]:
        """Training and held-out errors (of the published iterate: ``iteration`` where it
        is not the last) and what was fitted."""
        store, held = self.store, self.held
        at = [h for h in history if iteration is not None and h.get("iteration") == iteration]
        last = at[-1] if at else history[-1] if history else {}
        train: Errors = {"ser": _num(last.get("ser")), "rms": _num(last.get("rms"))}
        heldout: HeldoutErrors = {"ser": _num(last.get("eval_ser")),
                                  "rms": _num(last.get("eval_rms")),
                                  "samples": len(held), "images": store.holdout_images}
        if len(held):
            pred = model.predict(held.texel, held.wi, held.wo)
            heldout["ser"] = ser(pred, held.value, held.weight[:, None])
            heldout["rms"] = rms(pred, held.value, held.weight[:, None])
            per = per_group_errors(pred, held.value, self.held_image, held.weight)
            per["negative_fraction"] = float(
                np.mean(model.predict_brdf(held.texel, held.wi, held.wo) < 0))
            heldout["per_image"] = per
        return train, heldout, {"samples": store.n_samples, "texels": store.n_texels}

    def relit(self, model: Any) -> tuple[Mapping[str, object] | None, list[str]]:
        self.ctx.progress(0.99, "relighting held-out images", force=True)
        return heldout_relit(self.ctx, model, self.store)

    def package(self, model: Any) -> tuple[Params, Params]:
        return split_model_arrays(model.to_arrays())


@dataclass(frozen=True)
class _Slab:
    """The selected entries of texels ``lo:hi``: their mask ``sel`` (view, light, texel −
    lo) and their ``(view, light, texel)`` indices ``idx`` (``np.nonzero`` order)."""

    lo: int
    hi: int
    sel: NDArray[np.bool_]
    idx: tuple[NDArray[np.intp], ...]
    #: reconstruct the slab whole (``decompress_slab``) rather than gather its entries
    whole: bool = False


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
        self.X, mask = dense.read()
        X = self.X
        self.observed_fraction = float(mask.mean())
        # the masks per (view, light, texel), 1 B each; the tensor's are broadcast views
        self.hold3 = dense.holdout_mask[:, :, None] & mask
        mask &= ~self.hold3  # fitted: no held-out
        self.train3 = mask
        self.hold = np.broadcast_to(self.hold3[..., None], X.shape)
        self.train = np.broadcast_to(self.train3[..., None], X.shape)
        self.wrapped = False
        self.material: Any = None  # the directional material of the reported model

    def make(self, params: Params) -> Any:
        directions = self.dense.directions() if "directions" in self.entry.needs else None
        model, self.wrapped = registry.make_dense(
            self.entry.name, params, complete=bool(self.train.all()), directions=directions)
        return model

    def describe(self) -> str:
        return f"a {'×'.join(map(str, self.X.shape))} tensor"

    def heldout_error(self, model: Any, info: Mapping[str, object]) -> float | None:
        """The held-out SER of this iteration's state, where the model offers it (a
        ``snapshot``; the callback's ``error`` is the training error)."""
        snapshot = info.get("snapshot")
        if not callable(snapshot) or not self.hold.any():
            return None
        state = type(model).from_arrays(dict(snapshot()), model.get_params())
        sums = Sums()
        for slab in self._entries(self.hold3, state):
            sums.add(self._predict(state, slab), self.X[slab.idx])
        return sums.ser()

    def _entries(self, sel: NDArray[np.bool_], model: Any = None) -> Iterator[_Slab]:
        """The entries where ``sel`` is True, a slab of texels at a time: the errors are
        summed slab by slab, never over a reconstruction or a masked copy of the whole
        tensor. Slabs of about :data:`DENSE_EVAL_ENTRIES` tensor entries whose selected
        entries :meth:`_predict` gathers, or, where ``model`` has a cheap slab (its
        ``slab_entries``) and ``sel`` covers at least :data:`DENSE_SLAB_DENSITY` of the
        entries, slabs of that many that it reconstructs whole."""
        V, L, T = sel.shape
        whole = bool(model is not None and getattr(model, "slab_entries", 0) > 0
                     and sel.mean() >= DENSE_SLAB_DENSITY)
        entries = min(model.slab_entries, DENSE_EVAL_ENTRIES_MAX) if whole else DENSE_EVAL_ENTRIES
        step = max(1, entries // max(V * L * self.X.shape[3], 1))
        for t0 in range(0, T, step):
            part = sel[:, :, t0:t0 + step]
            v, li, t = np.nonzero(part)
            if v.size:
                yield _Slab(t0, t0 + part.shape[2], part, (v, li, t + t0), whole)

    @staticmethod
    def _predict(model: Any, slab: _Slab) -> NDArray[Any]:
        """The model at a slab's entries, every channel: ``(n, c)`` in the order of
        ``slab.idx``: gathered entry by entry (``decompress_at``), or for a ``whole`` slab
        taken in C order (as ``np.nonzero`` lists them) from the model's values on the
        slab's texels (:meth:`~fitting.tensor.base.TensorModel.decompress_slab`: a PCA's
        rows are one matrix product)."""
        if slab.whole:
            return np.asarray(model.decompress_slab(2, slab.lo, slab.hi))[slab.sel]
        v, li, t = (i[:, None] for i in slab.idx)
        return np.asarray(model.decompress_at((v, li, t, np.arange(model.shape_[3])[None, :])))

    def fit(self, model: Any, callback: Callback) -> None:
        run = Execution.of(self.ctx)
        with registry.execution(run.backend, run.threads):  # a model with kernels inside
            model.fit(self.X, mask=self.train, callback=callback)

    def spec(self, model: Any) -> Params:
        return {"model": model.name, **registry.stored_params(model)}

    def report(self, model: Any, history: list[HistoryEntry], iteration: int | None
               ) -> tuple[Errors, HeldoutErrors | None, Facts]:
        train, heldout = self.errors(model)
        data: Facts = {
            "spec": self.spec(model), "em_wrapped": self.wrapped, "shape": list(self.X.shape),
            "raw_bytes": int(self.X.size) * 4, "observed_fraction": self.observed_fraction,
            "ratio": float(self.X.size * 4 / max(int(model.nbytes), 1))}
        data["directional"] = self._directional(model, heldout)
        return train, heldout, data

    def errors(self, model: Any) -> tuple[Errors, HeldoutErrors | None]:
        """The model's errors on the training and the held-out entries (per image too),
        summed slab by slab (:meth:`_entries`)."""
        X = self.X
        heldout: HeldoutErrors | None = None
        if self.hold3.any():
            image = self.dense.image_ids
            sums, groups = Sums(), GroupErrors()
            for slab in self._entries(self.hold3, model):
                idx = slab.idx
                pred, want = self._predict(model, slab), X[idx]
                sums.add(pred, want)
                groups.add(pred.reshape(-1, 1), want.reshape(-1, 1),
                           np.repeat(image[idx[0], idx[1]], X.shape[3]))
            heldout = {"ser": sums.ser(), "rms": sums.rms(), "entries": sums.n,
                       "per_image": groups.result()}
        train = Sums()
        for slab in self._entries(self.train3, model):
            train.add(self._predict(model, slab), X[slab.idx])
        return {"ser": train.ser(), "rms": train.rms()}, heldout

    def _directional(self, model: Any, heldout: HeldoutErrors | None) -> Params:
        """The material a viewer draws (:func:`fitting.tensor.directional.interpolate`,
        refitted on the training entries only) and its errors; kept for the package."""
        from fitting.tensor import directional

        self.ctx.progress(0.97, "refitting the angular terms as functions of direction",
                          force=True)
        wo, wi = self.dense.directions()
        try:
            self.material = directional.interpolate(model, wo, wi, self.train3)
        except ValueError as exc:
            self.material = None
            return {"error": str(exc)}
        out: Params = {k: self.material.info[k] for k in ("source_terms", "truncation_error")}
        out["terms"] = self.material.K
        image = self.dense.image_ids
        for name, sel in (("train", self.train3), ("heldout", self.hold3)):
            if not sel.any():
                continue
            sums, groups = Sums(), GroupErrors()
            for slab in self._entries(sel):
                idx = slab.idx
                pred, want = self.material.at_entries(idx, wo, wi), self.X[idx]
                sums.add(pred, want)
                if name == "heldout":
                    groups.add(pred.reshape(-1, 1), want.reshape(-1, 1),
                               np.repeat(image[idx[0], idx[1]], self.X.shape[3]))
            errs: Errors = {"ser": sums.ser(), "rms": sums.rms()}
            out[name] = errs
            if name == "heldout" and heldout is not None:
                heldout["interpolated"] = {"ser": errs["ser"], "rms": errs["rms"],
                                           "per_image": groups.result()}
        return out

    def relit(self, model: Any) -> tuple[Mapping[str, object] | None, list[str]]:
        return None, []  # a dense model is indexed by (view, light): it cannot be relit

    def package(self, model: Any) -> tuple[Params, Params]:
        arrays, meta = split_model_arrays(model.to_arrays())
        meta["spec"] = self.spec(model)
        meta["views"], meta["lights"] = self.dense.view_ids, self.dense.light_ids
        if self.material is not None:  # what the viewer draws (docs/material-format.md)
            arrays.update(self.material.to_arrays())
            meta["directional"] = self.material.meta()
        return arrays, meta


Data = _SampleData | _DenseData


def _num(value: object) -> float | None:
    return float(value) if isinstance(value, int | float) else None


def _callback(ctx: JobContext, model: Any, data: Data, stopping: EarlyStopping) -> Callback:
    """Progress, checkpoints (where the model offers them) and early stopping after every
    iteration."""
    max_iter = int(getattr(model, "max_iter", 0) or 0)
    cap = max(max_iter, 1)

    def callback(it: int, info: dict[str, Any]) -> bool:
        fraction = float(info["fraction"]) if "fraction" in info else it / cap
        msg = f"{info.get('stage', 'iteration')} {it}" + (f" of at most {max_iter}"
                                                           if max_iter else "")
        if "ser" in info:
            msg += f": train SER {info['ser']:.4g}"
        elif "error" in info:
            msg += f": relative error {info['error']:.4g}"
        heldout = data.heldout_error(model, info)
        stop = False
        if heldout is not None:
            msg += f", held-out SER {heldout:.4g}"
            snapshot = info.get("snapshot")
            stop = stopping.update(it, heldout, snapshot if callable(snapshot) else None)
            if stop:
                msg += (f"; stopping early: the held-out SER rose {stopping.patience} "
                        f"evaluations in a row (best at iteration {stopping.best_iteration})")
        checkpoint = info.get("checkpoint")
        if callable(checkpoint):  # after the early-stopping update: it saves that state too
            ctx.save_checkpoint({**checkpoint(), **stopping.to_checkpoint()})
        ctx.progress(min(0.05 + 0.9 * fraction, 0.99), msg, force=stop)
        return stop

    return callback


def _history(model: Any) -> list[HistoryEntry]:
    return [{k: v for k, v in h.items() if isinstance(v, int | float | bool)}
            for h in getattr(model, "history_", [])]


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
    stopping = EarlyStopping(_patience(ctx.params))
    resumed = ctx.load_checkpoint()
    if resumed is not None:  # a restarted attempt: what early stopping had seen so far
        stopping.restore(resumed)
    store = samples_store(ctx)
    data: Data = (_SampleData if entry.consumes == "samples" else _DenseData)(ctx, store, entry)
    try:
        model = data.make(params)
        model.check_params()
    except (TypeError, ValueError) as exc:
        raise JobInputError(str(exc)) from None
    ctx.progress(0.02, f"fitting {entry.name} to {data.describe()}")
    t0 = time.perf_counter()
    try:
        data.fit(model, _callback(ctx, model, data, stopping))
    except ValueError as exc:
        raise JobInputError(f"{entry.name}: {exc}") from None
    history = _history(model)
    if stopping.keeps_best and stopping.best_arrays is not None:  # publish the best iterate
        model = type(model).from_arrays(dict(stopping.best_arrays), model.get_params())
    train, heldout, described = data.report(model, history, stopping.best_iteration)
    report: FitReport = {
        "model": entry.name, "params": registry.stored_params(model),
        "iterations": int(getattr(model, "n_iter_", 0)),
        "seconds": time.perf_counter() - t0, "nbytes": int(model.nbytes),
        "train": train, "heldout": heldout, "early_stopping": stopping.report(),
        "warnings": [], "history": history, "package_bytes": None, **described,
    }
    report["warnings"] = quality_warnings(report, ctx.cfg.fit_warn_rel_rms)
    relit, relit_warnings = data.relit(model)
    if relit is not None and heldout is not None:
        heldout["relit"] = relit
    report["warnings"] += relit_warnings
    arrays, meta = data.package(model)
    _publish(ctx, entry.name, arrays, meta, report)
    result: dict[str, Any] = jsonable(_summary(report))
    return result


# ============================================================================ held-out relit

def _ancestor_artifacts(ctx: JobContext, names: tuple[str, ...]
                        ) -> dict[str, ArtifactRef] | None:
    """The artifacts of the nearest ancestor job that produced all of ``names``."""
    from storage import jobs as jobrepo

    with ctx.db.session() as s:
        return jobrepo.nearest_ancestor_artifacts(s, ctx.job_id, names)


def heldout_relit(ctx: JobContext, model: Any, store: SampleStore
                  ) -> tuple[Mapping[str, object] | None, list[str]]:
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
                   ) -> tuple[Mapping[str, object] | None, list[str]]:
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

    def put_image(name: str, png: bytes, meta: Params) -> None:
        ctx.put_artifact(name, png, media_type="image/png", meta=meta)

    try:
        return relit_heldout(model.predict, reg, registered_capture(capture, reg), files.local,
                             store.holdout_images, store.n_texels, options=opts,
                             put_image=put_image, check=ctx.check,
                             progress=lambda msg: ctx.progress(0.99, msg))
    finally:
        files.cleanup()


# ================================================================================ report

def quality_warnings(report: FitReport, limit: float) -> list[str]:
    """Warnings a user must see when a fit does not predict the images it did not see:
    its held-out relative RMS (the median over held-out images) above ``limit``
    (``MATACQ_FIT_WARN_REL_RMS``), negative predictions, no held-out images at all."""
    out = []
    heldout = report["heldout"]
    per = heldout.get("per_image") if heldout is not None else None
    if per is None:
        out.append("no held-out images: the fit's error on unseen data is unknown")
        return out
    # a dense model: its own values at the captured (view, light) pairs, and the material
    # the viewer draws between them (fitting/tensor/directional.py), each judged
    interp = heldout.get("interpolated") if heldout is not None else None
    judged = [("the material", per)]
    if isinstance(interp, dict) and isinstance(interp.get("per_image"), dict):
        judged = [("the model at the captured directions", per),
                  ("the material the viewer draws (interpolated between the captured "
                   "directions)", interp["per_image"])]
    for what, p in judged:
        med, p90 = _num(p.get("rel_rms_median")), _num(p.get("rel_rms_p90"))
        groups = p.get("groups")
        n = len(groups) if isinstance(groups, list) else 0
        if med is not None and np.isfinite(med) and med > limit:
            out.append(f"held-out relative RMS {med:.3g} (median over {n} images, p90 "
                       f"{p90:.3g}) is above {limit:g}, the threshold "
                       f"(MATACQ_FIT_WARN_REL_RMS): {what} does not predict the images it "
                       "did not see")
    neg = _num(per.get("negative_fraction")) or 0.0
    if neg > 0.001:
        out.append(f"{neg:.1%} of the predicted held-out reflectance values are negative")
    return out


def _publish(ctx: JobContext, model: str, arrays: Params, meta: Params,
             report: FitReport) -> None:
    """Write the package and ``report.json``; the job's result is the report's summary."""
    buf = io.BytesIO()
    size = write_package(buf, model=model, arrays=arrays, meta=jsonable(meta),
                         float_dtype=str(ctx.params.get("package_dtype", "float32")))
    ctx.put_artifact(PACKAGE, buf.getvalue(), media_type="application/vnd.matacq.material",
                     meta={"model": model})
    report["package_bytes"] = size
    ctx.put_artifact(REPORT, json.dumps(jsonable(report), indent=1).encode(),
                     media_type="application/json")


def _summary(report: FitReport) -> Summary:
    """What the job's result (and the material record) keeps of the report: no history,
    no per-image rows."""
    heldout = report["heldout"]
    if heldout is not None and "per_image" in heldout:
        heldout = {**heldout, "per_image": {k: v for k, v in heldout["per_image"].items()
                                            if k != "groups"}}
    return {"model": report["model"], "train": report["train"], "heldout": heldout,
           "nbytes": report["nbytes"], "package_bytes": report["package_bytes"],
           "seconds": report["seconds"], "warnings": report["warnings"],
           "early_stopping": report["early_stopping"]}
