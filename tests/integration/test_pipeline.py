"""A synthetic capture end to end through the API and the job queue:
commit → validate → register → extract → fits → materials → share links."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from acquisition.synthetic import render_capture
from storage.package import read_package
from tests.integration.conftest import Deployment
from tests.support.captures import upload_all

pytestmark = pytest.mark.slow


def ingest(dep: Deployment, manifest_path: Path, options: dict[str, Any]) -> tuple[str, list[str]]:
    manifest = json.loads(manifest_path.read_text())
    with dep.client() as c:
        cap = c.post("/v1/captures", json=manifest).json()
        upload_all(c, cap, manifest_path.parent)
        r = c.post(f"/v1/captures/{cap['id']}/commit", json=options)
        assert r.status_code == 202, r.text
        return cap["id"], r.json()["jobs"]


def finish(dep: Deployment, jobs: list[str], timeout: float = 400) -> list[dict[str, Any]]:
    out = []
    for jid in jobs:
        job = dep.wait_state(jid, {"succeeded", "failed", "cancelled"}, timeout=timeout)
        assert job["state"] == "succeeded", f"{job['kind']}: {job['error']}"
        out.append(job)
    return out


@pytest.fixture(scope="module")
def planar(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_capture("planar", tmp_path_factory.mktemp("planar"), size="tiny", seed=4,
                          n_views=4, n_lights=6)


@pytest.fixture(params=["embedded", pytest.param("scaled", marks=pytest.mark.postgres)])
def dep(request: pytest.FixtureRequest) -> Deployment:
    return request.getfixturevalue(request.param)  # type: ignore[no-any-return]


def test_planar_capture_to_shared_materials(dep: Deployment, planar: Path) -> None:
    embedded = dep  # the same on both deployments: SQLite + LocalCluster, PostgreSQL + dask workers
    fits = [{"model": "tucker", "params": {"ranks": [4, 6, 16, 3]}},   # compression
            {"model": "halrtc", "params": {"max_iter": 60}},              # completion
            {"model": "ssf-complete", "params": {"components": 3, "max_iter": 10}},
            {"model": "ssf", "params": {"components": 3, "max_iter": 8}}]
    cap_id, jobs = ingest(embedded, planar, {"register": {"atlas_resolution": 64},
                                             "fits": fits})
    done = finish(embedded, jobs)
    assert [j["kind"] for j in done] == ["validate", "register", "extract"] + ["fit"] * 4
    with embedded.client() as c:
        rec = c.get(f"/v1/captures/{cap_id}/reconstruction").json()
        assert rec["summary"]["views"]["registered"] == 4 and rec["report"]["rig"] == "planar"
        mesh = c.get(f"/v1/captures/{cap_id}/reconstruction/mesh.ply")
        assert mesh.status_code == 200 and mesh.content.startswith(b"ply")
        assert c.get(rec["report_url"]).json()["views"]["registered"] == 4
        assert c.get(rec["mesh_url"]).content == mesh.content
        assert c.get(f"/v1/jobs/{rec['job']}/artifacts/texels.zarr").status_code == 404
        smp = c.get(f"/v1/captures/{cap_id}/samples").json()
        assert smp["summary"]["n_samples"] > 0 and smp["dense"] is not None
        mats = c.get("/v1/materials", params={"capture_id": cap_id}).json()
        assert mats["total"] == 4
        assert {m["model"] for m in mats["items"]} == {"tucker", "halrtc", "ssf-complete", "ssf"}
        for m in mats["items"]:
            print("planar", m["model"], json.dumps({k: m["report"].get(k) for k in
                                                   ("train", "heldout", "nbytes", "seconds")}))
            assert m["report"]["heldout"] is not None, m
            pkg = c.get(m["package_url"])
            header, arrays = read_package(pkg.content)
            assert header["model"] == m["model"] and arrays
            assert all(np.isfinite(a).all() for a in arrays.values())
            # every iterative model offers its iterates: early stopping watches their
            # held-out error, and the published material is the best of them
            stopping = m["report"]["early_stopping"]
            assert stopping["curve"] and all(p["iterate"] for p in stopping["curve"]), m
            if m["model"] != "ssf":  # a dense model's report: the published iterate's error
                assert m["report"]["heldout"]["ser"] == pytest.approx(
                    stopping["best_heldout_ser"], rel=1e-4), stopping
        tucker = next(m for m in mats["items"] if m["model"] == "tucker")
        assert tucker["report"]["train"]["ser"] < 0.05
        halrtc = next(m for m in mats["items"] if m["model"] == "halrtc")
        # completion: the held-out images are missing entries it must fill in
        assert halrtc["report"]["heldout"]["ser"] < 0.5, halrtc["report"]
        share = c.post(f"/v1/materials/{tucker['id']}/shares").json()
    with embedded.client(token=None) as anon:
        got = anon.get(share["url"])
        assert got.status_code == 200 and got.json()["id"] == tucker["id"]
        assert anon.get(share["url"] + "/package").content == c_pkg(dep, tucker["id"])
        assert anon.get(f"/v1/materials/{tucker['id']}").status_code == 401
    with embedded.client() as c:
        assert c.delete(f"/v1/materials/{tucker['id']}/shares/{share['id']}").status_code == 204
        r = c.post(f"/v1/captures/{cap_id}/fits", json={"model": "nope"})
        assert r.status_code == 422 and "unknown model" in r.json()["problems"][0]["reason"]
        r = c.post(f"/v1/captures/{cap_id}/fits", json={"model": "pca", "params": {"rank": 4}})
        assert r.status_code == 202
        extra = embedded.wait_state(r.json()["id"], {"succeeded", "failed"}, timeout=200)
        assert extra["state"] == "succeeded", extra["error"]
    with embedded.client(token=None) as anon:
        assert anon.get(share["url"]).status_code == 404


def c_pkg(dep: Deployment, material: str) -> bytes:
    with dep.client() as c:
        return c.get(f"/v1/materials/{material}/package").content


def test_dome_with_known_poses_and_ssf(embedded: Deployment, tmp_path: Path) -> None:
    path = render_capture("dome", tmp_path, size="tiny", seed=5, geometry="rig")
    cap_id, jobs = ingest(embedded, path, {"register": {"atlas_resolution": 128},
                                           "fits": [{"model": "ssf"}]})  # the job's defaults
    done = finish(embedded, jobs)
    assert done[1]["result"]["poses"] == "known_poses"
    report = done[-1]["result"]
    print("dome ssf", json.dumps(report))
    # ~8 samples per texel on this tiny dome: the held-out images are the real test.
    # Measured 0.15 (train 0.08) with the job's defaults (λ_s = 1, λ_a = 0.1); with the
    # estimator's own defaults (λ_s = 0, λ_a = 1e-3) it is 0.38.
    assert report["heldout"]["ser"] < 0.25, report
    assert report["train"]["ser"] < 0.15, report
    with embedded.client() as c:
        # fixed cameras and lights: the dome also has a dense tensor (per-texel frames differ)
        r = c.post(f"/v1/captures/{cap_id}/fits", json={"model": "wtucker",
                                                       "params": {"ranks": [4, 4, 16, 3]}})
        assert r.status_code == 202
        job = embedded.wait_state(r.json()["id"], {"succeeded", "failed"}, timeout=200)
    assert job["state"] == "succeeded", job["error"]
    assert job["result"]["heldout"]["ser"] is not None
    # and of the material a viewer draws between the captured directions (directional.py)
    assert job["result"]["heldout"]["interpolated"]["ser"] is not None

    # the default lobe, and with refined normals, through the job. Lobes whose peaks no
    # training sample saw once made this capture's held-out SER 267 (one texel predicted
    # 126 where the photo held 0.26; fitting/microfacet.py, "Unseen peaks"): measured 0.32
    # since. The normals' package carries them (microfacet version 2); on this dome (≈ 8
    # samples a texel) they cost held-out error (measured 0.40), not a blow-up.
    results = {}
    with embedded.client() as c:
        for refine in (False, True):
            r = c.post(f"/v1/captures/{cap_id}/fits", json={
                "model": "microfacet", "params": {"refine_normals": refine}})
            assert r.status_code == 202, r.text
            job = embedded.wait_state(r.json()["id"], {"succeeded", "failed"}, timeout=300)
            assert job["state"] == "succeeded", job["error"]
            results[refine] = job
        header, arrays = read_package(c_pkg(embedded, results[True]["id"]))
    flat, refined = (results[k]["result"]["heldout"]["ser"] for k in (False, True))
    print("dome microfacet held-out SER flat", flat, "refined normals", refined)
    assert flat < 0.45 and refined < 0.55
    meta = header["meta"]["meta"]
    assert meta["params"]["refine_normals"] is True
    if "normal" in arrays:
        assert meta["version"] == 2
        n = np.asarray(arrays["normal"], dtype=np.float64)
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
        assert (n[:, 2] < 0.9999).any()  # some texel tilted
    else:
        assert meta["version"] == 1
