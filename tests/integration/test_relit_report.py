"""A fit's report shows the held-out images as a viewer would: relit on the registered
mesh, with their errors and a photo | prediction | error picture per image."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from acquisition.synthetic import render_capture
from tests.integration.conftest import Deployment
from tests.integration.test_pipeline import finish, ingest

pytestmark = pytest.mark.slow

WIDTH = 96


def test_microfacet_fit_reports_relit_heldout_images(embedded: Deployment,
                                                     tmp_path: Path) -> None:
    manifest = render_capture("planar", tmp_path / "planar", size="tiny", seed=4, n_views=4,
                              n_lights=6, image_size=WIDTH, texture_size=256)
    cap_id, jobs = ingest(embedded, manifest, {
        "register": {"atlas_resolution": 48}, "extract": {"holdout_fraction": 0.2},
        "fits": [{"model": "microfacet", "params": {}}]})
    done = finish(embedded, jobs)
    fit = done[-1]
    assert fit["kind"] == "fit"
    with embedded.client() as c:
        report = c.get(f"/v1/jobs/{fit['id']}/artifacts/report.json").json()
        relit = report["heldout"]["relit"]
        print(json.dumps({k: v for k, v in relit.items() if k != "images"}))
        held = report["heldout"]["images"]
        assert 0 < len(relit["images"]) <= min(len(held), 8)
        assert {e["image"] for e in relit["images"]} <= set(held)
        for e in relit["images"]:
            assert e["pixels"] > 0.2 * WIDTH * WIDTH
            assert np.isfinite(e["rel_rms"]) and np.isfinite(e["rel_l1"])
        # what a viewer shows errs as the held-out samples do (measured: relit / samples
        # 0.97-1.10 per image on this capture, whose fit over-predicts a highlight ×2)
        by_image = {g["group"]: g for g in report["heldout"]["per_image"]["groups"]}
        for e in relit["images"]:
            ratio = e["rel_rms"] / by_image[e["image"]]["rel_rms"]
            assert 0.8 < ratio < 1.25, (e, by_image[e["image"]])
        assert relit["rel_rms_p90"] >= relit["rel_rms_median"] and relit["seconds"] > 0
        assert relit["supersample"] == 2 and all(e["reduction"] == 1 for e in relit["images"])
        assert not any("not relit" in w for w in report["warnings"]), report["warnings"]
        # the record keeps the summary too
        mat = c.get(f"/v1/materials/{fit['id']}").json()
        assert mat["report"]["heldout"]["relit"]["rel_rms_median"] == relit["rel_rms_median"]
        name = relit["images"][0]["artifact"]
        assert name.startswith("heldout/") and name.endswith(".png")
        r = c.get(f"/v1/jobs/{fit['id']}/artifacts/{name}")
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "image/png"
        pic = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        assert pic is not None and pic.shape == (WIDTH, 3 * WIDTH, 3)
        photo, pred = pic[:, :WIDTH].astype(int), pic[:, WIDTH:2 * WIDTH].astype(int)
        assert photo.max() > 100 and pred.max() > 100  # both exposed, not black
        assert c.get(f"/v1/jobs/{fit['id']}/artifacts/heldout/nope.png").status_code == 404

        # the fit's GLB export: its glTF lobe (fitted at the capture's training directions)
        # has its held-out error beside the fit's, and is relit the same way
        from tests.integration.test_exports import wait_export

        url = f"/v1/materials/{fit['id']}/export/glb"
        assert wait_export(c, url, timeout_s=300).content[:4] == b"glTF"
        exp = next(j for j in c.get("/v1/jobs", params={"kind": "export"}).json()["items"]
                   if j["params"]["material"] == fit["id"])
        meta = c.get(f"/v1/jobs/{exp['id']}/artifacts/export.json").json()
        approx, warnings = meta["approximation"], meta["warnings"]
        print(json.dumps({"export": approx, "warnings": warnings}))
        held = approx["heldout"]
        assert "training directions" in approx["directions"] and not warnings, warnings
        assert held["material"]["rel_rms_median"] == pytest.approx(
            report["heldout"]["per_image"]["rel_rms_median"], rel=1e-6)
        lobe_relit = held["relit"]
        assert {e["image"] for e in lobe_relit["images"]} == {e["image"] for e in relit["images"]}
        # a microfacet material is of the lobe's family but for F90 (pinned to 1)
        assert approx["fit_rel_rms"] < 0.1
        assert abs(lobe_relit["rel_rms_median"] - relit["rel_rms_median"]) < 0.1

        # the registration's mesh gone from the blob store: the fit still succeeds, and
        # its report says why nothing was relit
        reg = next(j for j in done if j["kind"] == "register")
        mesh = next(a for a in c.get(f"/v1/jobs/{reg['id']}").json()["artifacts"]
                    if a["name"] == "mesh.ply")
        embedded.services.blobs.path(mesh["sha256"]).unlink()
        r = c.post(f"/v1/captures/{cap_id}/fits", json={"model": "microfacet", "params": {}})
        assert r.status_code == 202, r.text
        (again,) = finish(embedded, [r.json()["id"]])
        rep = c.get(f"/v1/jobs/{again['id']}/artifacts/report.json").json()
        assert "relit" not in rep["heldout"]
        assert any(w.startswith("held-out images not relit") for w in rep["warnings"]), rep
