"""The fit quality guard and every registered model, through the service on one small
real capture (a Mitsuba-rendered planar rig, extracted once for the module):

* early stopping: a fit whose held-out error rises stops, and the published material is
  the best iterate (its held-out error the lowest seen), versus the same fit run to its end;
* a report whose held-out error is above ``MATACQ_FIT_WARN_REL_RMS`` carries a warning in
  ``GET /v1/jobs/{id}`` and ``GET /v1/materials/{id}``;
* each model in ``fitting.registry.MODELS`` fits with its defaults, publishes a package,
  and the package loads (``load_model``) and predicts what the report says.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from acquisition.samples_store import SampleStore
from acquisition.synthetic import render_capture
from fitting import registry
from fitting.metrics import ser
from storage.package import read_package
from tests.integration.conftest import Deployment
from tests.integration.test_pipeline import finish, ingest

pytestmark = pytest.mark.slow


@dataclass(frozen=True)
class Extracted:
    capture: str
    extract_job: str
    store: SampleStore


@pytest.fixture(scope="module")
def extracted(embedded: Deployment, tmp_path_factory: pytest.TempPathFactory) -> Extracted:
    path = render_capture("planar", tmp_path_factory.mktemp("guard"), size="tiny", seed=4,
                          n_views=4, n_lights=6)
    cap_id, jobs = ingest(embedded, path, {"register": {"atlas_resolution": 64}, "fits": []})
    done = finish(embedded, jobs)
    extract = next(j for j in done if j["kind"] == "extract")
    art = next(a for a in embedded.job(extract["id"])["artifacts"] if a["name"] == "samples.zarr")
    store = SampleStore.open(Path(embedded.env["MATACQ_DATA_DIR"]) / art["meta"]["path"])
    assert store.holdout_images and store.dense() is not None
    return Extracted(cap_id, extract["id"], store)


def run_fit(dep: Deployment, ex: Extracted, model: str, params: dict[str, Any],
            timeout: float = 300, **job: Any) -> dict[str, Any]:
    """A fit job through ``POST /v1/jobs`` (job-level options such as ``early_stopping``)."""
    created = dep.submit("fit", params={"model": model, "params": params, **job},
                         parents=[ex.extract_job], capture_id=ex.capture)
    (done,) = finish(dep, [created["id"]], timeout=timeout)
    return done


def report_of(dep: Deployment, job_id: str) -> dict[str, Any]:
    with dep.client() as c:
        r = c.get(f"/v1/jobs/{job_id}/artifacts/report.json")
        assert r.status_code == 200, r.text
        return dict(r.json())


#: An SSF that overfits: many components, no spatial or angular regularisation, on ~4
#: training samples per texel. Its training error falls every sweep; the held-out one
#: bottoms out after a few sweeps and rises.
#: Isotropic (the registry's default adds φh since the planar fix): with φh this capture's
#: held-out error falls for all 12 sweeps (5.0 → 2.8), so nothing would rise to stop on.
OVERFIT = {"components": 8, "lambda_spatial": 0.0, "lambda_angular": 0.0, "ridge": 1e-9,
           "max_iter": 12, "tol": 0.0, "anisotropic": False}


def test_early_stopping_publishes_the_best_iterate(embedded: Deployment,
                                                   extracted: Extracted) -> None:
    full = run_fit(embedded, extracted, "ssf", OVERFIT, early_stopping={"patience": 0})
    early = run_fit(embedded, extracted, "ssf", OVERFIT, early_stopping={"patience": 2})
    full_rep, early_rep = report_of(embedded, full["id"]), report_of(embedded, early["id"])
    curve = [p["heldout_ser"] for p in full_rep["early_stopping"]["curve"]]
    print("held-out SER per sweep", json.dumps(curve))
    # the premise: the held-out error rises after its minimum when nothing stops the fit
    assert len(curve) == OVERFIT["max_iter"]
    best = int(np.argmin(curve))
    assert best < len(curve) - 2 and curve[-1] > 1.05 * curve[best], curve
    assert not full_rep["early_stopping"]["stopped_early"]
    assert full_rep["heldout"]["ser"] == pytest.approx(curve[-1], abs=1e-6)  # the last sweep

    es = early["result"]["early_stopping"]
    assert es["stopped_early"] and es["restored_best"]
    assert es["stopped_at"] == best + 1 + 2  # iterations count from 1; 2 sweeps of patience
    assert es["best_iteration"] == best + 1
    # the same sweeps as the full run up to the stop (same seed, same data)
    got = [p["heldout_ser"] for p in es["curve"]]
    assert np.allclose(got, curve[: len(got)], rtol=1e-9, atol=0)
    # the published material is the best iterate: its held-out error is the lowest seen
    assert early["result"]["heldout"]["ser"] == pytest.approx(min(got), abs=1e-6)
    assert early["result"]["heldout"]["ser"] < full["result"]["heldout"]["ser"]
    assert early_rep["iterations"] == best + 1
    with embedded.client() as c:
        mat = c.get(f"/v1/materials/{early['id']}").json()
    assert mat["report"]["heldout"]["ser"] == pytest.approx(min(got), abs=1e-6)
    assert mat["report"]["early_stopping"]["stopped_at"] == es["stopped_at"]
    # ... and the package holds that iterate (float32 arrays: 1e-4 relative)
    assert heldout_ser_of_package(embedded, early["id"], extracted) == pytest.approx(
        min(got), rel=1e-4)


def test_a_fit_above_the_threshold_carries_a_warning(embedded: Deployment,
                                                     extracted: Extracted) -> None:
    limit = 0.25  # MATACQ_FIT_WARN_REL_RMS's default, which the embedded deployment keeps
    job = run_fit(embedded, extracted, "ssf", OVERFIT, early_stopping={"patience": 0})
    med = report_of(embedded, job["id"])["heldout"]["per_image"]["rel_rms_median"]
    assert med > limit, med  # the premise: this overfit predicts the held-out images badly
    with embedded.client() as c:
        from_job = c.get(f"/v1/jobs/{job['id']}").json()["result"]["warnings"]
        from_material = c.get(f"/v1/materials/{job['id']}").json()["report"]["warnings"]
    expected = f"held-out relative RMS {med:.3g}"
    for warnings in (from_job, from_material):
        hits = [w for w in warnings if w.startswith(expected)]
        assert len(hits) == 1, warnings
        assert f"above {limit:g}, the threshold" in hits[0]


def load_package(dep: Deployment, material: str) -> tuple[str, Any]:
    """The material's package read back and rebuilt as the model it was (``load_model``)."""
    with dep.client() as c:
        r = c.get(f"/v1/materials/{material}/package")
        assert r.status_code == 200, r.text
    header, arrays = read_package(r.content)
    meta = dict(header["meta"])
    spec = meta.pop("spec", None)
    if spec is None:  # a model of the samples: its to_arrays() is the arrays and the meta
        return header["model"], registry.load_model(header["model"], {**arrays, **meta}, {})
    # a dense model (maybe EM): its to_arrays() is the arrays and the scalars among the meta
    # (``factors.n``), beside what the job added (its spec, the view and light ids)
    for key in ("views", "lights"):
        meta.pop(key, None)
    state = {**arrays, **{k: np.asarray(v) for k, v in meta.items()}}
    params = {k: v for k, v in spec.items() if k != "model"}
    return header["model"], registry.load_model(spec["model"], state, params)


def heldout_ser_of_package(dep: Deployment, material: str, ex: Extracted) -> float:
    """The held-out SER of the published package on the samples the fit job held out."""
    name, model = load_package(dep, material)
    if registry.entry(name).consumes == "samples":
        held, _ = ex.store.read_all(holdout=True)
        held = held.take(held.weight > 0)
        pred = model.predict(held.texel, held.wi, held.wo)
        return ser(pred, held.value, held.weight[:, None])
    dense = ex.store.dense()
    assert dense is not None
    X, mask = dense.read()
    hold = np.broadcast_to((dense.holdout_mask[:, :, None] & mask)[..., None], X.shape)
    return ser(model.decompress()[hold], X[hold])


#: Explicit small parameters where a model's defaults are not usable on a capture today:
#: with its defaults (full ranks) wcp and wtucker did not finish in the 15 minutes the
#: whole module had on this machine. TODO(dense size budgets, issue #14): drop these once
#: dense models default to a size budget.
SMALL: dict[str, dict[str, Any]] = {"wcp": {"rank": 8, "max_iter": 30, "n_init": 1},
                                    "wtucker": {"ranks": [4, 4, 16, 3], "max_iter": 20}}


@pytest.mark.parametrize("name", registry.model_names())
def test_every_registered_model_fits_publishes_and_loads(embedded: Deployment,
                                                         extracted: Extracted,
                                                         name: str) -> None:
    with embedded.client() as c:
        r = c.post(f"/v1/captures/{extracted.capture}/fits",
                   json={"model": name, "params": SMALL.get(name, {})})
        assert r.status_code == 202, r.text
    (job,) = finish(embedded, [r.json()["id"]], timeout=300)
    result = job["result"]
    print(name, json.dumps({k: result.get(k) for k in ("train", "heldout", "seconds",
                                                       "package_bytes")}, default=str))
    with embedded.client() as c:
        mat = c.get(f"/v1/materials/{job['id']}").json()
    assert mat["model"] == name
    reported = result["heldout"]["ser"]
    assert reported is not None and np.isfinite(reported)
    # the package predicts what the report says (its floats are float32: 1e-3 relative)
    assert heldout_ser_of_package(embedded, job["id"], extracted) == pytest.approx(
        reported, rel=1e-3, abs=1e-7)
