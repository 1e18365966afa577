"""The ``export`` job: a material as glTF binary, an EXR archive or an npz, stored as an
artifact that ``GET /v1/materials/{id}/export/{format}`` then serves with the package's
HTTP caching (docs/material-format.md, "Exports").

``params = {"material": fit job id, "format": "glb" | "exr" | "npz", "version": n}``; the
job's one parent is the fit, so the registration (mesh, texel map) and the sample store
are found among its ancestors. This module names no model: what a material can become is
read from :mod:`fitting.registry` (a model of the samples predicts at any (ωi, ωo), so it
can be relit; a dense model is indexed by the capture's (view, light) and cannot).

glb and exr carry a glTF-compatible GGX lobe per texel (:func:`fitting.ggx_approx.fit_ggx`)
fitted to the material's own predictions at the capture's training directions (a fixed
direction set where the sample store is gone). ``export.json`` (and the job's result)
gives that approximation's error: against the predictions it was fitted to, and against
the held-out images' samples the fit never saw (relative RMS per image, median / p90, next
to the material's own), plus the held-out images relit with the lobe on the registered mesh
(:func:`service.jobs.fits.heldout_relit`) where the capture can be read back.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from acquisition.jsonable import jsonable
from acquisition.samples_store import SampleStore
from fitting import registry
from fitting.metrics import per_group_errors
from service.jobs import JobContext, JobInputError, job_kind
from service.jobs.fits import MAX_EVAL_SAMPLES, _ancestor_artifacts, heldout_relit, heldout_samples
from service.jobs.pipeline import SAMPLES
from service.jobs.resources import INTERACTIVE, JobFacts, Limits, MiB, Resources, declare
from storage.materials import PACKAGE

#: Bumped when what an export holds changes: a GET then queues a new export job.
VERSION = 2


def export_key(material: str, fmt: str, version: int = VERSION) -> str:
    """The export job's ``unique_key``: one job per (material, format, version) is the
    database's guarantee (``storage.jobs.submit_unique``; migration 0005 gave the export
    jobs made before it this key)."""
    return f"export/{material}/{fmt}/v{version}"


FORMATS = {"glb": ("export.glb", "model/gltf-binary"),
           "exr": ("export.zip", "application/zip"),
           "npz": ("export.npz", "application/x-npz")}
METADATA = "export.json"
MESH, TEXELS = "mesh.ply", "texels.zarr"
#: training directions the lobe is fitted at, at most (seeded subsample)
MAX_APPROX_SAMPLES = 1_000_000
#: (light, view) pairs from the capture every texel's lobe is also fitted at
POOLED_PAIRS = 64
#: … fewer where the texels are many: about this many rows in all
MAX_POOLED_SAMPLES = 2_000_000


#: bytes per row the lobe is fitted at (directions and values as float64, the float32
#: samples, the lobe's geometry terms and basis, the model's prediction temporaries)
ROW_BYTES = 256


def _estimate(_facts: JobFacts, _limits: Limits) -> Resources:
    """A bound, not a guess from the capture: the export's parents say nothing of the
    sample count, and its rows are capped (training directions, pooled ones, held-out)."""
    rows = MAX_APPROX_SAMPLES + MAX_POOLED_SAMPLES + MAX_EVAL_SAMPLES
    return Resources(256 * MiB + ROW_BYTES * rows, 1,
                     f"256 MiB + {ROW_BYTES} B × {rows} rows at most (training, pooled and "
                     "held-out directions)")


#: someone waits for an export (a GET answered 202): it goes before the pipeline's jobs
declare("export", priority=INTERACTIVE, estimate=_estimate)


def relightable(model: str) -> bool:
    """Whether a material of ``model`` predicts at any directions (a model of the samples)."""
    try:
        return registry.entry(model).consumes == "samples"
    except registry.InvalidParams:
        return False


def _finite(x: object) -> float | None:
    return float(x) if isinstance(x, int | float) and math.isfinite(x) else None


def _summary(per: dict[str, Any]) -> dict[str, Any]:
    return {k: _finite(per.get(k)) for k in ("rel_rms", "rel_rms_median", "rel_rms_p90",
                                              "rel_rms_max")} | {"images": len(list(per["groups"]))}


def approximate(ctx: JobContext, model: Any, n_texels: int) -> tuple[Any, dict[str, Any],
                                                                     list[str]]:
    """The GGX lobe fitted to ``model`` and the report of its error."""
    from fitting.ggx_approx import fit_ggx, fixed_pairs

    warnings: list[str] = []
    arts = _ancestor_artifacts(ctx, (SAMPLES,))
    store = None
    if arts is not None:
        try:
            store = SampleStore.open(ctx.tree_path(arts[SAMPLES]))
            if store.n_texels != n_texels:
                warnings.append(f"the sample store has {store.n_texels} texels, the material "
                                f"{n_texels}: fitted at a fixed direction set instead")
                store = None
        except (OSError, ValueError, KeyError, JobInputError) as exc:
            warnings.append(f"the sample store cannot be read ({exc}): the lobe is fitted at "
                            "a fixed direction set and its held-out error is unknown")
            store = None
    if store is not None:
        train, _ = store.read_all(holdout=False, weighted=True)
        if len(train) > MAX_APPROX_SAMPLES:
            keep = np.sort(np.random.default_rng(0).choice(len(train), MAX_APPROX_SAMPLES,
                                                           replace=False))
            train = train.take(keep)
        # every texel at its own training directions and at POOLED_PAIRS (light, view)
        # pairs drawn from all texels' (a texel sees a handful of directions: a lobe fitted
        # to those alone is a spike between them)
        pooled = min(POOLED_PAIRS, len(train), max(8, MAX_POOLED_SAMPLES // max(n_texels, 1)))
        pick = np.random.default_rng(1).choice(len(train), pooled, replace=False)
        m = pick.size
        texel = np.concatenate([train.texel, np.repeat(np.arange(n_texels), m)])
        wi = np.concatenate([train.wi, np.tile(train.wi[pick], (n_texels, 1))]).astype(
            np.float64)
        wo = np.concatenate([train.wo, np.tile(train.wo[pick], (n_texels, 1))]).astype(
            np.float64)
        where = (f"the capture's training directions ({len(train)} samples, and {m} pairs "
                 "pooled from all texels for every texel)")
    else:
        texel, wi, wo = fixed_pairs(n_texels)
        where = f"a fixed set of {12 * 12} light × view directions per texel"
        if arts is None:
            warnings.append("no sample store among the material's ancestors: the lobe is "
                            "fitted at a fixed direction set and its held-out error is unknown")
    ctx.progress(0.1, f"fitting a GGX lobe per texel to the material at {where}", force=True)
    lobe, fit_err = fit_ggx(model.predict, n_texels, texel, wi, wo)
    report: dict[str, Any] = {
        "method": "glTF GGX lobe (Lambertian diffuse, GGX, Schlick F0 with F90 = 1) fitted "
                  "per texel to the material's predictions (fitting/ggx_approx.py)",
        "directions": where, "fit_rel_rms": _finite(fit_err), "heldout": None}
    if store is not None and store.holdout_images:
        ctx.progress(0.6, "held-out error of the approximation", force=True)
        held, image = heldout_samples(store)
        if len(held):
            w = held.weight
            ours = per_group_errors(lobe.predict(held.texel, held.wi, held.wo), held.value,
                                    image, w)
            theirs = per_group_errors(model.predict(held.texel, held.wi, held.wo),
                                      held.value, image, w)
            rows: list[Any] = list(ours["groups"])  # type: ignore[call-overload]
            theirs_rows: list[Any] = list(theirs["groups"])  # type: ignore[call-overload]
            report["heldout"] = {"samples": len(held), "images": store.holdout_images,
                                 "approximation": _summary(ours), "material": _summary(theirs),
                                 "per_image": [{"image": a["group"], "rel_rms": _finite(
                                     a["rel_rms"]), "material_rel_rms": _finite(b["rel_rms"])}
                                     for a, b in zip(rows, theirs_rows, strict=True)]}
            ctx.progress(0.7, "relighting the held-out images with the approximation",
                         force=True)
            relit, more = heldout_relit(ctx, lobe, store)
            warnings += more
            if relit is not None:
                report["heldout"]["relit"] = relit
    elif store is not None:
        warnings.append("the capture held out no images: the approximation's error on "
                        "unseen data is unknown")
    return lobe, report, warnings


@job_kind("export")
def export(ctx: JobContext) -> dict[str, Any]:
    from acquisition.registration.outputs import read_ply
    from acquisition.texels import TexelMap
    from service.export_exr import exr_archive
    from service.export_glb import glb_bytes
    from service.export_npz import npz_bytes
    from storage.package import read_package

    fmt = ctx.params.get("format")
    if fmt not in FORMATS:
        raise JobInputError(f"format must be one of {sorted(FORMATS)}, got {fmt!r}")
    pkg = ctx.parent_artifacts(PACKAGE, "no material package among this job's parents: "
                               "export a succeeded fit")[PACKAGE]
    try:
        header, arrays = read_package(ctx.blob_path(pkg).read_bytes())
    except (OSError, ValueError) as exc:
        raise JobInputError(f"the material's package cannot be read: {exc}") from None
    name = str(header.get("model"))
    reg = _ancestor_artifacts(ctx, (MESH, TEXELS))
    texels = None if reg is None else TexelMap.load(ctx.tree_path(reg[TEXELS]))
    meta: dict[str, Any] = {"format": fmt, "version": VERSION, "material": ctx.params.get(
        "material"), "model": name, "package_sha256": pkg["sha256"], "warnings": []}
    artifact, media = FORMATS[fmt]
    ctx.progress(0.02, f"exporting a {name} material as {fmt}", force=True)
    if fmt == "npz":
        data = npz_bytes(header, arrays, texels)
    else:
        if texels is None or reg is None:
            raise JobInputError("the material descends from no registration (mesh and texel "
                                "map): there is no atlas to bake it on")
        if not relightable(name):
            raise JobInputError(f"a {name} material is indexed by the capture's views and "
                                "lights: it cannot be evaluated at the directions a "
                                f"{fmt} material needs")
        try:
            model = registry.load_model(name, {**arrays, **header.get("meta", {})}, {})
        except (KeyError, TypeError, ValueError) as exc:
            raise JobInputError(f"the material cannot be loaded: {exc}") from None
        lobe, report, warnings = approximate(ctx, model, len(texels))
        meta["approximation"], meta["warnings"] = report, warnings
        maps = {k: v for k, v in lobe.to_arrays().items() if k in ("diffuse", "specular",
                                                                    "roughness")}
        ctx.progress(0.9, f"baking the {fmt}", force=True)
        if fmt == "glb":
            data = glb_bytes(read_ply(ctx.blob_path(reg[MESH])), texels, maps)
        else:
            notes = {"ggx": {"channels": "diffuse.R/G/B albedo, specular.R/G/B Schlick F0 "
                             "(F90 = 1), roughness.Y perceptual (alpha = roughness**2)",
                             "approximation": jsonable(report)}}
            data = exr_archive(header, texels, dict(arrays), {"ggx": maps}, notes)
    ctx.put_artifact(artifact, data, media_type=media, meta={"format": fmt})
    meta["bytes"] = len(data)
    ctx.put_artifact(METADATA, json.dumps(jsonable(meta), indent=1).encode(),
                     media_type="application/json")
    result: dict[str, Any] = jsonable({k: v for k, v in meta.items()})
    approx = result.get("approximation")
    if isinstance(approx, dict) and isinstance(approx.get("heldout"), dict):
        result["approximation"] = {**approx, "heldout": {k: v for k, v in
                                                         approx["heldout"].items()
                                                         if k not in ("per_image", "relit")}}
    return result
