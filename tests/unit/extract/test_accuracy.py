"""Issue 5 acceptance on synthetic captures: values, visibility/shadow, directions."""

from __future__ import annotations

import numpy as np
import pytest

from .conftest import Run
from .gt import evaluate

SILHOUETTE_COS = 0.2  # cos θo below this: silhouette texels, excluded from value accuracy


def _check(run: Run, name: str) -> dict[str, float]:
    ev = evaluate(run.manifest, run.store, run.texels, run.gt)
    s, _img = run.store.read_all()
    used = ev["used"]
    silhouette = used & (s.wo[:, 2] < SILHOUETTE_COS)
    keep = used & ~silhouette
    rel = ev["rel"][keep]
    out = {"median": float(np.median(rel)), "p95": float(np.percentile(rel, 95)),
           "median_all": ev["rel_err_median"], "p95_all": ev["rel_err_p95"],
           "silhouette_excluded": int(silhouette.sum()), "weighted": int(used.sum()),
           "precision": ev["precision"], "recall": ev["recall"],
           "wi_deg": ev["wi_err_max_deg"], "wo_deg": ev["wo_err_max_deg"]}
    print(name, out)
    assert out["median"] < 0.02, out
    assert out["p95"] < 0.10, out
    assert out["silhouette_excluded"] < 0.2 * out["weighted"], out
    assert out["precision"] > 0.99, out
    assert out["recall"] > 0.95, out
    assert out["wi_deg"] < 0.5 and out["wo_deg"] < 0.5, out
    return out


def test_dome_accuracy(dome: Run) -> None:
    out = _check(dome, "dome")
    assert out["p95_all"] < 0.10  # holds here even with the silhouettes in


def test_planar_ldr_brackets_accuracy(planar: Run) -> None:
    assert planar.report.hdr == "response_curve"
    _check(planar, "planar")


@pytest.mark.slow
def test_coaxial_accuracy(coaxial: Run) -> None:
    assert coaxial.report.dense is None  # no fixed discrete directions
    _check(coaxial, "coaxial")


def test_report_is_json_and_consistent(dome: Run) -> None:
    import json

    rep = dome.report.to_dict()
    json.dumps(rep)
    assert rep["n_candidates"] == rep["n_shots"] * rep["n_texels"]
    assert rep["n_lit"] == rep["n_samples"] == dome.store.n_samples
    assert rep["n_in_view"] >= rep["n_visible"] >= rep["n_lit"]
    assert rep["warnings"] == []
    st = dome.store.stats
    assert 0 < st["angular_coverage"]["fraction_of_bins"] <= 1
    assert st["samples_per_texel"]["max"] <= rep["n_shots"]
    assert sum(st["samples_per_texel"]["histogram"]["counts"]) == rep["n_texels"]


def test_distorted_lens_accuracy(tmp_path_factory: pytest.TempPathFactory) -> None:
    """An OPENCV lens with radial and tangential distortion: projection and pixel rays go
    through the lens (acquisition.camera), so the samples are as accurate as a pinhole's."""
    from acquisition.synthetic import render_capture

    from .conftest import run_extract

    m = render_capture("planar", tmp_path_factory.mktemp("xdist"), size="tiny", seed=0,
                       n_views=3, n_lights=3, texture_size=128, image_size=256,
                       registration=False, distortion=(-0.08, 0.02, 0.001, -0.001))
    run = run_extract(m, tmp_path_factory.mktemp("xdist_out") / "samples.zarr")
    assert run.capture.sensors["cam"].model == "OPENCV"
    _check(run, "distorted")
