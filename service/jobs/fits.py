"""The ``fit`` job: a material model fitted to a capture's samples, published as a package.

``params = {"model": name, "params": {...}}``. ``ssf`` fits the irregular samples
(on the Dask cluster: a map over sample chunks); every other name is a dense-tensor
model of ``fitting.tensor`` (completion or compression) fitted to the capture's
``X[view, light, texel, channel]``. Both report SER/RMS on training data and on the
held-out images they never saw, and checkpoint so a retried job resumes.
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from acquisition.jsonable import jsonable
from acquisition.samples_store import SampleStore
from fitting.metrics import per_group_errors, rms, ser
from fitting.samples import Samples
from service.jobs import JobContext, JobInputError, job_kind
from service.jobs.pipeline import SAMPLES
from storage.materials import PACKAGE, REPORT
from storage.package import split_model_arrays, write_package

MAX_EVAL_SAMPLES = 500_000
#: What a capture's ``ssf`` fit uses unless the request says otherwise. Captures see each
#: texel from few directions, so the non-local spatial term and angular smoothness matter:
#: on the tiny synthetic dome (7 samples/texel) they took the held-out SER from 0.38 to
#: 0.15, on the planar one (22 samples/texel) from 0.24 to 0.17.
SSF_JOB_DEFAULTS = {"components": 4, "lambda_spatial": 1.0, "lambda_angular": 0.1, "seed": 0}


@dataclass(frozen=True)
class StoreChunks:
    """Loads chunk ``i`` of a sample store (training images only); picklable for Dask."""

    path: str

    def __call__(self, i: int) -> Samples:
        return SampleStore.open(self.path).read_chunk(i, holdout=False)[0]


#: Models fitted to the irregular samples themselves (not to a dense tensor).
IRREGULAR_MODELS = ("ssf", "microfacet")
#: What a ``microfacet`` fit uses unless the request says otherwise (the class defaults).
MICROFACET_JOB_DEFAULTS: dict[str, Any] = {}


def model_names() -> list[str]:
    from fitting.tensor import REGISTRY

    return [*IRREGULAR_MODELS, *sorted(REGISTRY)]


def check_spec(model: str, params: dict[str, Any]) -> None:
    """Raise ValueError for an unknown model or parameters it does not take."""
    if model in IRREGULAR_MODELS:
        if model == "ssf":
            from fitting.ssf import SSF as cls
        else:
            from fitting.microfacet import Microfacet as cls  # type: ignore[assignment]
        try:
            cls(**params)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"bad parameters for model {model!r}: {exc}") from None
        return
    from fitting.tensor import make_model

    make_model({"model": model, **params})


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

            return DaskChunkMapper(client, loader), cm
        cm.__exit__(None, None, None)

    def local(fn: Any, chunks: Any) -> list[Any]:
        return [fn(loader(c)) for c in chunks]

    return local, None


def fit_ssf(ctx: JobContext, store: SampleStore, params: dict[str, Any]) -> dict[str, Any]:
    from fitting.ssf import SSF, kernels

    try:
        kernels.set_backend(ctx.cfg.ssf_backend)
    except RuntimeError:  # numba missing on this worker: the numpy reference still works
        kernels.set_backend("numpy")
    kernels.set_threads(ctx.cfg.ssf_threads or ctx.threads)  # what the worker was given

    params = {**SSF_JOB_DEFAULTS, **params}
    try:
        model = SSF(**params)
    except TypeError as exc:
        raise JobInputError(f"bad parameters for model 'ssf': {exc}") from None
    chunks = list(range(len(store.chunks())))
    if not chunks or store.n_samples == 0:
        raise JobInputError("the sample store is empty: no texel was seen lit")
    held, held_image = heldout_samples(store)
    max_iter = int(model.max_iter)
    t0 = time.perf_counter()

    def callback(it: int, info: dict[str, Any]) -> bool:
        ctx.save_checkpoint(info["checkpoint"]())
        msg = f"sweep {it}/{max_iter}: train SER {info['ser']:.4g}"
        if "eval_ser" in info:
            msg += f", held-out SER {info['eval_ser']:.4g}"
        ctx.progress(min(it / max_iter, 0.99), msg)
        return False

    mapper, cm = _mapper(ctx, StoreChunks(str(store.path)), len(chunks))
    try:
        model.fit(chunks, n_texels=store.n_texels, callback=callback, map_chunks=mapper,
                  warm_start=ctx.load_checkpoint(), eval_set=held if len(held) else None)
    finally:
        if cm is not None:
            cm.__exit__(None, None, None)
    return _publish_irregular(ctx, "ssf", model, store, held, held_image,
                              time.perf_counter() - t0)


def heldout_samples(store: SampleStore) -> tuple[Samples, np.ndarray]:
    """The held-out images' samples with weight (at most ``MAX_EVAL_SAMPLES``, seeded)."""
    held, held_image = store.read_all(holdout=True)
    keep = held.weight > 0  # masked samples (saturated, invalid) carry no truth
    held, held_image = held.take(keep), held_image[keep]
    if len(held) > MAX_EVAL_SAMPLES:
        idx = np.sort(np.random.default_rng(0).choice(len(held), MAX_EVAL_SAMPLES, replace=False))
        held, held_image = held.take(idx), held_image[idx]
    return held, held_image


def fit_microfacet(ctx: JobContext, store: SampleStore, params: dict[str, Any]) -> dict[str, Any]:
    """A microfacet lobe per texel (optionally with an SSF on the residual), in memory."""
    from fitting.microfacet import Microfacet

    try:
        model = Microfacet(**{**MICROFACET_JOB_DEFAULTS, **params})
    except (TypeError, ValueError) as exc:
        raise JobInputError(f"bad parameters for model 'microfacet': {exc}") from None
    if store.n_samples == 0:
        raise JobInputError("the sample store is empty: no texel was seen lit")
    train, _ = store.read_all(holdout=False)
    train = train.take(train.weight > 0)
    held, held_image = heldout_samples(store)
    t0 = time.perf_counter()
    ctx.progress(0.02, f"fitting a microfacet lobe to {store.n_texels} texels "
                 f"({len(train)} samples)")

    def callback(it: int, info: dict[str, Any]) -> bool:
        stage = info.get("stage", "fit")
        msg = f"{stage} step {it}: train SER {info['ser']:.4g}"
        if "eval_ser" in info:
            msg += f", held-out SER {info['eval_ser']:.4g}"
        ctx.progress(min(0.05 + 0.9 * float(info.get("fraction", 0.0)), 0.99), msg)
        return False

    try:
        model.fit(train, n_texels=store.n_texels, callback=callback,
                  eval_set=held if len(held) else None)
    except ValueError as exc:
        raise JobInputError(f"microfacet: {exc}") from None
    return _publish_irregular(ctx, "microfacet", model, store, held, held_image,
                              time.perf_counter() - t0)


def _publish_irregular(ctx: JobContext, name: str, model: Any, store: SampleStore,
                       held: Samples, held_image: np.ndarray, seconds: float) -> dict[str, Any]:
    """Report (training and held-out errors, per held-out image too) and package."""
    history = [{k: v for k, v in h.items() if isinstance(v, int | float | bool)}
               for h in getattr(model, "history_", [])]
    last = history[-1] if history else {}
    report: dict[str, Any] = {
        "model": name, "params": model.get_params(), "iterations": len(history),
        "seconds": seconds, "nbytes": int(model.nbytes), "samples": store.n_samples,
        "texels": store.n_texels,
        "train": {"ser": last.get("ser"), "rms": last.get("rms")},
        "heldout": {"ser": last.get("eval_ser"), "rms": last.get("eval_rms"),
                    "samples": len(held), "images": store.holdout_images},
        "history": history,
    }
    if len(held):
        pred = model.predict(held.texel, held.wi, held.wo)
        report["heldout"]["ser"] = ser(pred, held.value, held.weight[:, None])
        report["heldout"]["rms"] = rms(pred, held.value, held.weight[:, None])
        report["heldout"]["per_image"] = per_group_errors(pred, held.value, held_image,
                                                          held.weight)
        report["heldout"]["per_image"]["negative_fraction"] = float(
            np.mean(model.predict_brdf(held.texel, held.wi, held.wo) < 0))
    report["warnings"] = quality_warnings(report, ctx.cfg.fit_warn_rel_rms)
    ctx.progress(0.99, "relighting held-out images", force=True)
    relit, relit_warnings = heldout_relit(ctx, model, store)
    if relit is not None:
        report["heldout"]["relit"] = relit
    report["warnings"] += relit_warnings
    arrays, meta = split_model_arrays(model.to_arrays())
    return _publish(ctx, name, arrays, meta, report)


# ============================================================================ held-out relit

#: At most this many held-out images are relit per fit (the first by manifest index).
MAX_RELIT_IMAGES = 8
#: Rays per pixel side when relighting in the job (2 → 4 rays per pixel).
RELIT_SUPERSAMPLE = 2
#: Photos larger than this are relit at an integer reduction (block means) below it: on
#: 2 shared cores a 1 MP image at 2×2 rays per pixel took 16 s (8 s of it ray casting).
MAX_RELIT_PIXELS = 500_000


def _ancestor_artifacts(ctx: JobContext, names: tuple[str, ...]) -> dict[str, Any] | None:
    """The artifacts of the nearest ancestor job (parents first, newest first among them)
    that produced all of ``names``; None when none did."""
    from storage import jobs as jobrepo

    with ctx.db.session() as s:
        frontier, seen = [ctx.job_id], {ctx.job_id}
        while frontier:
            parents = jobrepo.parents_of(s, frontier)
            level = [p for jid in frontier for p in parents[jid] if p not in seen]
            seen.update(level)
            level.sort(key=lambda pid: jobrepo.get_job(s, pid).created_at, reverse=True)
            for pid in level:
                arts = {a.name: {"sha256": a.sha256, "size": a.size, "meta": a.meta}
                        for a in jobrepo.artifacts_of(s, pid)}
                if all(n in arts for n in names):
                    return arts
            frontier = level
    return None


def heldout_relit(ctx: JobContext, model: Any, store: SampleStore
                  ) -> tuple[dict[str, Any] | None, list[str]]:
    """The held-out images as a viewer would show the material: relit on the registered
    mesh (:mod:`acquisition.relight`) from the registered cameras, against the photographs.

    Per image the relative RMS and L1 over the pixels where the mesh is hit and the photo
    or the prediction is non-zero, their median and p90, and an artefact
    ``heldout/<view>_<light>.png`` (photo | prediction | error map). Never fails the fit:
    what is missing becomes a warning."""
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
    from types import SimpleNamespace

    from acquisition import relight as R
    from acquisition.extract import ExtractOptions, ImageSource, group_shots
    from acquisition.registration import RegistrationOutputs, outputs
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
    mesh, texels = reg.mesh, reg.texels
    if mesh.triangle_uvs is None:
        return None, ["held-out images not relit: the registered mesh has no atlas (UVs)"]
    if len(texels) != store.n_texels:
        return None, [f"held-out images not relit: the registration's texel map has "
                      f"{len(texels)} texels, the sample store {store.n_texels}"]
    cams = {v: {"K": c.K, "cam_from_world": c.cam_from_world, "width": c.width,
                "height": c.height, "distortion": c.distortion}
            for v, c in reg.cameras.items() if c.registered and c.cam_from_world is not None}
    surface = R.Surface(mesh.vertices, mesh.triangles, mesh.triangle_uvs, texels)
    _cap, capture, files = _resolved(ctx)
    warnings: list[str] = []
    per: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    try:
        capture = registered_capture(capture, reg)
        shots = {s.id: s for s in group_shots(capture, opts.prefer)}
        source = ImageSource(capture, files.local, opts, warnings)
        wanted = sorted(store.holdout_images)
        missing = [i for i in wanted if i not in shots or shots[i].view not in cams]
        if missing:
            warnings.append(f"held-out images {missing} not relit: not in the registered "
                            "capture")
        todo = [shots[i] for i in wanted if i not in missing][:MAX_RELIT_IMAGES]
        for n, shot in enumerate(todo):
            ctx.check()
            im = shot.images[0]
            lpos = capture.light_position(im)
            if lpos is None:
                warnings.append(f"held-out image {shot.id} not relit: its light has no position")
                continue
            cam = cams[shot.view]
            photo = source.read(shot).radiance.astype(np.float64)
            w, h = int(cam["width"]), int(cam["height"])
            if photo.shape[:2] != (h, w):
                warnings.append(f"held-out image {shot.id} not relit: it is "
                                f"{photo.shape[1]}×{photo.shape[0]}, its camera {w}×{h}")
                continue
            gain = source.vignetting(SimpleNamespace(width=w, height=h),  # type: ignore[arg-type]
                                     capture.sensor_of(shot.view).id)
            if gain is not None:
                photo = np.nan_to_num(photo / gain, nan=0.0, posinf=0.0)
            factor = max(1, math.ceil(math.sqrt(w * h / MAX_RELIT_PIXELS)))
            cam, photo = R.reduce_camera(cam, factor), R.reduce_image(photo, factor)
            intensity = np.asarray(capture.lights[shot.light].intensity, dtype=np.float64)
            pred, hit = R.relight(surface, cam, np.asarray(lpos, dtype=np.float64), intensity,
                                  model.predict, supersample=RELIT_SUPERSAMPLE)
            mask = hit & ((np.abs(photo).sum(axis=2) > 0) | (np.abs(pred).sum(axis=2) > 0))
            err = R.image_error(pred, photo, mask)
            name = f"heldout/{shot.view}_{shot.light}.png"
            png = R.encode_png(R.side_by_side(photo, pred, mask))
            ctx.put_artifact(name, png, media_type="image/png",
                             meta={"image": shot.id, "view": shot.view, "light": shot.light})
            per.append({"image": shot.id, "view": shot.view, "light": shot.light,
                        "file": im.file, "pixels": int(mask.sum()), "reduction": factor,
                        **err, "artifact": name})
            ctx.progress(0.99, f"relit held-out image {n + 1}/{len(todo)}")
    finally:
        files.cleanup()
    if not per:
        return None, warnings or ["held-out images not relit: none could be"]

    def stat(key: str, q: float) -> float | None:
        v = np.array([e[key] for e in per], dtype=np.float64)
        v = v[np.isfinite(v)]
        return float(np.percentile(v, q)) if v.size else None

    relit = {"images": per, "rel_rms_median": stat("rel_rms", 50),
             "rel_rms_p90": stat("rel_rms", 90), "rel_l1_median": stat("rel_l1", 50),
             "rel_l1_p90": stat("rel_l1", 90), "supersample": RELIT_SUPERSAMPLE,
             "max_images": MAX_RELIT_IMAGES, "seconds": time.perf_counter() - t0,
             "method": "the material relit on the registered mesh from the registered "
                       "cameras (bilinear texel taps, cast shadows, value·I/d²); errors over "
                       "the pixels where the mesh is hit and the photo or prediction is "
                       "non-zero"}
    return relit, warnings


def fit_tensor(ctx: JobContext, store: SampleStore, name: str, params: dict[str, Any]) -> dict[str, Any]:
    from fitting.tensor import REGISTRY, make_model, model_spec

    dense = store.dense()
    if dense is None:
        raise JobInputError(
            f"model {name!r} needs a dense tensor, which only rigs with fixed cameras and lights "
            "(dome, planar) give; fit 'ssf' to the irregular samples instead")
    X, mask = dense.read()
    hold = np.broadcast_to((dense.holdout_mask[:, :, None] & mask)[..., None], X.shape)
    train = np.broadcast_to(mask[..., None], X.shape) & ~hold
    spec: dict[str, Any] = {"model": name, **params}
    if name in ("halfdiff", "ssf-complete") and "wo" not in params:
        wo, wi = dense.directions()  # local directions of every (view|light, texel)
        if name == "halfdiff":  # one frame for the whole sample
            spec.update(wo=wo.mean(axis=1).tolist(), wi=wi.mean(axis=1).tolist())
        else:  # each texel's own frame
            spec.update(wo=wo, wi=wi)
    cls = REGISTRY[name]
    wrapped = not cls.handles_missing and not bool(train.all())
    if wrapped:  # a compression model on a tensor with gaps: EM fills them
        spec = {"model": "em", "inner": name, "inner_params": params}
    try:
        model = make_model(spec)
    except ValueError as exc:
        raise JobInputError(str(exc)) from None
    t0 = time.perf_counter()

    def callback(it: int, info: dict[str, Any]) -> bool:
        ctx.progress(min(0.05 + 0.9 * it / max(int(getattr(model, "max_iter", 50)), 1), 0.99),
                     f"iteration {it}")
        return False

    ctx.progress(0.02, f"fitting {name} to a {'×'.join(map(str, X.shape))} tensor")
    try:
        model.fit(X, mask=train, callback=callback)
    except ValueError as exc:
        raise JobInputError(f"{name}: {exc}") from None
    seconds = time.perf_counter() - t0
    Xh = model.decompress()
    m3, h3 = train, hold
    spec_out = {k: v for k, v in model_spec(model).items()
                if not (k in ("wo", "wi") and name == "ssf-complete")}  # stored as arrays
    report = {
        "model": name, "spec": spec_out, "em_wrapped": wrapped, "seconds": seconds,
        "nbytes": int(model.nbytes), "shape": list(X.shape),
        "raw_bytes": int(X.size) * 4,
        "observed_fraction": float(mask.mean()),
        "train": {"ser": ser(Xh[m3], X[m3]), "rms": rms(Xh[m3], X[m3])},
        "heldout": ({"ser": ser(Xh[h3], X[h3]), "rms": rms(Xh[h3], X[h3]),
                     "entries": int(hold.sum())} if hold.any() else None),
        "ratio": float(X.size * 4 / max(int(model.nbytes), 1)),
    }
    if hold.any():
        image = np.broadcast_to(dense.image_ids[:, :, None, None], X.shape)
        report["heldout"]["per_image"] = per_group_errors(Xh[h3][:, None], X[h3][:, None],
                                                          image[h3])
    report["warnings"] = quality_warnings(report, ctx.cfg.fit_warn_rel_rms)
    arrays, meta = split_model_arrays(model.to_arrays())
    meta["spec"] = spec_out
    meta["views"], meta["lights"] = dense.view_ids, dense.light_ids
    return _publish(ctx, name, arrays, meta, report)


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


@job_kind("fit")
def fit(ctx: JobContext) -> dict[str, Any]:
    name = ctx.params.get("model")
    params = ctx.params.get("params", {})
    if not isinstance(name, str) or name not in model_names():
        raise JobInputError(f"unknown model {name!r}; known: {model_names()}")
    if not isinstance(params, dict):
        raise JobInputError("params must be an object")
    store = samples_store(ctx)
    if name == "ssf":
        return fit_ssf(ctx, store, params)
    if name == "microfacet":
        return fit_microfacet(ctx, store, params)
    return fit_tensor(ctx, store, name, params)
