"""A rig's whole path through the Python client, on the defaults, for every rig kind.

Render a tiny synthetic capture, upload it with :class:`service.client.Client` as a rig
would, commit with no options (the default stages, registration and extraction options
and the rig's default fits: ``microfacet`` and ``ssf``, and where the rig has a dense
tensor one compression model, each on its registry defaults); follow every job to its end
over SSE. Then: every job succeeded, the held-out errors are below the bounds measured
here (with margin), the compressed package is smaller than the samples it came from, and
the JSON Schemas of ``GET /v1/models`` validate each model's defaults.

Each case prints its numbers (``-s`` or the CI log's captured output): per-stage wall
time from the jobs' ``started_at``/``finished_at``, samples per texel, held-out errors
and the package sizes.
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from acquisition.extract.report import empty_samples
from acquisition.rig import RigKind, profile
from acquisition.synthetic import render_capture
from service.client import Client
from tests.integration.conftest import ADMIN, Deployment

pytestmark = pytest.mark.slow

#: The compression model a commit queues by default on rigs with a dense tensor
#: (``service.schemas.DEFAULT_DENSE_FITS``; why ``pca``: docs/pipeline.md, *Default fits*).
COMPRESSION = "pca"

#: No option set by hand (issue #14). The automatic texel size aims at 144 pixel
#: observations per texel (acquisition.registration.texel_size): on the tiny dome (a median
#: of 9 images per observed point) texels of 4 × 4 pixel footprints, 18 447 texels and
#: 95 552 samples, exactly what the option ``texel_footprint: 4`` set here before gave (at one
#: footprint, the old default: 291 647 texels, 1.51 M samples, ~3 min per ssf iteration).
REGISTER: dict[str, object] = {}

#: Bytes of one row of the sample store (texel, image, wi, wo, value, weight).
SAMPLE_BYTES = sum(a.nbytes for a in empty_samples(1).values())

#: Upper bounds on held-out SER (relative squared error on the held-out images' samples).
#: Measured on the defaults (automatic texel size). Tiny dome (seed 1, 4 × 4 footprints:
#: 18 447 texels, 95 552 samples, median 2 and mean 5.2 samples per texel, 47 % of texels
#: with none), scaled deployment: ssf 0.342 (train 0.148), microfacet 0.324 (train 0.252),
#: pca 0.403 (train 0.089); an earlier run with the same atlas gave 0.337 / 0.331 / 0.387.
#: Coaxial (6 × 6 footprints: 8 967 texels, 18 756 samples, 8 images, one held out):
#: ssf 0.252 (train 0.061), microfacet 0.279 (train 0.170); at 4 × 4 footprints (20 076
#: texels) they were 0.269 and 0.293. Planar: the demo test (test_client.py) runs it; its
#: isotropic ssf gave 0.935 before the φh axis became the default (0.06 since, measured in
#: tests/unit/fitting/ssf/test_planar_capture.py). Bounds: measured + ~30 %.
SSF_BOUND = {RigKind.DOME: 0.45, RigKind.COAXIAL: 0.35, RigKind.PLANAR: 0.45}
MICROFACET_BOUND = {RigKind.DOME: 0.45, RigKind.COAXIAL: 0.37, RigKind.PLANAR: 0.6}
COMPRESSION_BOUND = {RigKind.DOME: 0.5, RigKind.PLANAR: 0.5}
#: The compressed package is smaller than the raw samples (48 B a row) by at least this
#: factor. Measured on the dome: pca 7.7 (594 kB of 4.59 MB), ssf 5.2 (888 kB); the package
#: carries the mesh and texel atlas too, so the ratio grows with samples per texel: coaxial
#: (2.1 samples a texel, no dense tensor, so ssf is its compressed material) measured 2.1
#: (also on the defaults: 433 kB of 0.90 MB), planar ssf 31.
SIZE_FACTOR = {RigKind.DOME: 3.0, RigKind.COAXIAL: 1.5, RigKind.PLANAR: 3.0}


def _ts(value: str | None) -> float:
    assert value, "a finished job has started_at and finished_at"
    return dt.datetime.fromisoformat(value.replace("Z", "+00:00")).timestamp()


def check_model_schemas(models: list[dict[str, Any]], names: list[str]) -> None:
    """Each named model is listed, and its params schema is a valid JSON Schema that
    accepts the model's own defaults."""
    by_name = {m["name"]: m for m in models}
    for name in names:
        assert name in by_name, f"GET /v1/models lacks {name}: {sorted(by_name)}"
        schema = by_name[name]["params"]
        jsonschema.Draft202012Validator.check_schema(schema)
        defaults = {k: p["default"] for k, p in schema["properties"].items() if "default" in p}
        assert set(defaults) == set(schema["properties"]), f"{name}: a parameter has no default"
        jsonschema.validate(defaults, schema)


def run_rig(dep: Deployment, kind: RigKind, tmp_path: Path, seed: int = 1,
            timeout_s: float = 1500) -> None:
    dense = profile(kind).fixed_directions
    fits = ["microfacet", "ssf", *([COMPRESSION] if dense else [])]  # the rig's defaults
    manifest = render_capture(kind, tmp_path / "capture", size="tiny", seed=seed)
    with Client(dep.base_url, ADMIN, timeout_s=120) as c:
        check_model_schemas(c.models(), fits)
        cap = c.upload_capture(manifest.parent)
        assert cap["files_complete"] == cap["files_total"] > 0
        # no ``fits``: the commit's default fits; no extract options
        chain = c.commit(cap["id"], {"register": REGISTER})["jobs"]
        final = c.wait(chain, capture_id=cap["id"], timeout_s=timeout_s)
        jobs = [final[i] for i in chain]
        for j in jobs:
            assert j["state"] == "succeeded", f"{kind} {j['kind']} {j['params']}: {j['error']}"
        samples = c.http.get(f"/v1/captures/{cap['id']}/samples").json()
        mats = {m["model"]: m for m in c.materials(capture_id=cap["id"])}

    kinds = [j["kind"] for j in jobs]
    assert kinds[:3] == ["validate", "register", "extract"], kinds
    t0 = min(_ts(j["started_at"]) for j in jobs)
    t1 = max(_ts(j["finished_at"]) for j in jobs)
    extract = jobs[2]["result"]
    n_samples = extract["n_samples"]
    sample_bytes = n_samples * SAMPLE_BYTES
    spt = (samples.get("stats") or {}).get("samples_per_texel")
    print(f"\n[e2e {dep.kind} {kind}] {len(jobs)} jobs, {t1 - t0:.0f} s from first start to "
          f"last finish; texels {extract['n_texels']}, samples {n_samples} "
          f"({sample_bytes / 1e6:.2f} MB), samples/texel {json.dumps(spt)}")
    for j in jobs:
        model = j["params"].get("model", "") if j["kind"] == "fit" else ""
        queue_s = _ts(j["started_at"]) - _ts(j["created_at"])
        print(f"[e2e {dep.kind} {kind}]   {j['kind']:9s} {model:11s} "
              f"{_ts(j['finished_at']) - _ts(j['started_at']):7.1f} s  (queued {queue_s:.0f} s)")

    fitted = {j["params"]["model"]: j for j in jobs if j["kind"] == "fit"}
    assert [j["params"]["model"] for j in jobs if j["kind"] == "fit"] == fits  # the defaults
    assert set(mats) == set(fitted), sorted(mats)
    bounds = {"ssf": SSF_BOUND[kind], "microfacet": MICROFACET_BOUND[kind]}
    if dense:
        bounds[COMPRESSION] = COMPRESSION_BOUND[kind]
    held = {name: mats[name]["report"]["heldout"] for name in bounds}
    for name, bound in bounds.items():  # every number first, so the log shows them all
        train = mats[name]["report"].get("train") or {}
        print(f"[e2e {dep.kind} {kind}]   {name:11s} held-out SER {held[name]['ser']:.3f} "
              f"(bound {bound}), train SER {train.get('ser')}, package {mats[name]['size']} B "
              f"= samples / {sample_bytes / mats[name]['size']:.1f}")
    for name, bound in bounds.items():
        assert held[name]["ser"] is not None and held[name]["ser"] < bound, (name, held[name])
    for name in fits[1:]:  # the compressed materials: smaller than the samples by SIZE_FACTOR
        assert mats[name]["size"] * SIZE_FACTOR[kind] < sample_bytes, (name, mats[name]["size"],
                                                                sample_bytes)


@pytest.mark.timeout(1800)
# The dome runs on the scaled deployment below (and embedded in test_service_restart.py and
# test_pipeline.py); the planar capture goes through the client on the defaults in
# test_client.py's demo test (kept out of this file for CI's time).
@pytest.mark.parametrize("kind", [RigKind.COAXIAL], ids=str)
def test_rig_to_materials_on_the_defaults(embedded: Deployment, kind: RigKind,
                                          tmp_path: Path) -> None:
    run_rig(embedded, kind, tmp_path)


@pytest.mark.postgres
@pytest.mark.timeout(1800)
def test_dome_to_materials_on_the_scaled_deployment(scaled: Deployment, tmp_path: Path) -> None:
    run_rig(scaled, RigKind.DOME, tmp_path)
