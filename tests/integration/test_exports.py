"""Exports as jobs over real HTTP: the first GET queues an export job and answers 202, the
output is then served from its artifact with the package's caching; the GLB of an SSF and
of a microfacet material passes the Khronos glTF validator with 0 errors; the EXR archive
round-trips; the GGX approximation's held-out error is what an independent computation
from the exported maps gives, and small against the ground truth.

The chain register → extract → fit is published as a worker publishes it (no fit runs):
the registration is a quad, the sample store holds 10 "images" of a ground-truth microfacet
material seen from random directions (images 8 and 9 held out), the fitted material is a
small SSF fitted to the truth (``tests/e2e/test_viewer.py``) or the truth itself.
"""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import time
import zipfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from acquisition.jsonable import jsonable
from acquisition.registration.atlas import texel_map
from acquisition.samples_store import SampleStoreWriter
from acquisition.texels import TexelMap
from fitting.metrics import per_group_errors
from fitting.microfacet import Microfacet
from fitting.ssf import SSF
from service.jobs.context import JobContext
from storage.materials import PACKAGE
from storage.package import split_model_arrays, write_package
from tests.e2e.test_viewer import _fit_ssf, _model, _publish, _quad, publish_material
from tests.integration.conftest import ADMIN, Deployment
from tests.support.registration import register_outputs

ROOT = Path(__file__).resolve().parents[2]
VALIDATOR = ROOT / "tools" / "gltf-validator"
IMAGES, HELDOUT = 10, (8, 9)


def _hemisphere(rng: np.random.Generator, k: int) -> np.ndarray:
    w = rng.normal(size=(k, 3))
    w[:, 2] = np.abs(w[:, 2]) + 0.2
    return w / np.linalg.norm(w, axis=1, keepdims=True)


def _chain(services: Any, mesh: Any, texels: TexelMap, truth: Microfacet,
           model: Microfacet | SSF, scratch: Path, name: str | None = None) -> str:
    """register → extract (the truth's samples) → fit (``model``'s package)."""

    register = register_outputs(mesh, texels, {})

    # the store is written before its job row exists: a row left "running" for long is
    # failed as an orphan by the service's runner (its worker "test" is no live worker)
    rng = np.random.default_rng(3)
    t = len(texels)
    w = SampleStoreWriter(scratch / "samples.zarr", t, holdout_images=HELDOUT)
    for image in range(IMAGES):  # one light and view direction per texel and image
        tex = np.arange(t)
        wi, wo = _hemisphere(rng, t), _hemisphere(rng, t)
        w.append(tex, np.full(t, image), wi, wo, truth.predict(tex, wi, wo), np.ones(t))
    w.finish()

    def extract(ctx: JobContext) -> dict[str, Any]:
        shutil.copytree(scratch / "samples.zarr", ctx.attempt_dir("s") / "samples.zarr")
        ctx.put_tree("samples.zarr", ctx.attempt_dir("s") / "samples.zarr")
        return {}

    def fit(ctx: JobContext) -> dict[str, Any]:
        arrays, meta = split_model_arrays(model.to_arrays())
        buf = io.BytesIO()
        kind = model.to_arrays()["meta"]["model"]
        write_package(buf, model=kind, arrays=arrays, meta=jsonable(meta))
        ctx.put_artifact(PACKAGE, buf.getvalue(), media_type="application/vnd.matacq.material",
                         meta={"model": kind})
        return {"model": kind}

    reg = _publish(services, "register", {}, [], register)
    ext = _publish(services, "extract", {}, [reg], extract)
    return _publish(services, "fit", {"model": name or model.to_arrays()["meta"]["model"],
                                      "params": {}}, [ext], fit)


@pytest.fixture(scope="module")
def chain(embedded: Deployment, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    mesh = _quad()
    texels = texel_map(mesh, (12, 16))
    truth = _model(texels)
    ssf = _fit_ssf(texels, truth)
    tmp = tmp_path_factory.mktemp
    return {"mesh": mesh, "texels": texels, "truth": truth, "ssf": ssf,
            "ssf_id": _chain(embedded.services, mesh, texels, truth, ssf, tmp("s")),
            "mf_id": _chain(embedded.services, mesh, texels, truth, truth, tmp("m")),
            "dense_id": _chain(embedded.services, mesh, texels, truth, truth, tmp("d"),
                               name="tucker")}


def wait_export(c: httpx.Client, url: str, timeout_s: float = 180.0) -> httpx.Response:
    """GET until the export is served; the first answer is the 202 of its job."""
    deadline = time.monotonic() + timeout_s
    first = None
    while True:
        r = c.get(url, headers={"Accept-Encoding": "identity"})
        if r.status_code != 202:
            assert r.status_code == 200, r.text
            return r
        first = first or r
        job = r.json()
        assert job["kind"] == "export" and r.headers["location"] == f"/v1/jobs/{job['id']}"
        assert time.monotonic() < deadline, f"export still {job['state']}: {job['message']}"
        time.sleep(0.3)


def _export_meta(c: httpx.Client, material: str, fmt: str) -> dict[str, Any]:
    jobs = c.get("/v1/jobs", params={"kind": "export", "limit": 200}).json()["items"]
    job = next(j for j in jobs if j["params"]["material"] == material
               and j["params"]["format"] == fmt and j["state"] == "succeeded")
    meta: dict[str, Any] = c.get(f"/v1/jobs/{job['id']}/artifacts/export.json").json()
    return meta


def _ggx_from_archive(data: bytes, texels: TexelMap, tmp: Path) -> tuple[Microfacet, dict]:
    import OpenEXR

    with zipfile.ZipFile(io.BytesIO(data)) as z:
        sidecar = json.loads(z.read("material.json"))
        (tmp / "ggx.exr").write_bytes(z.read("ggx.exr"))
        (tmp / "index.exr").write_bytes(z.read("index.exr"))
    ch = {k: np.asarray(v.pixels) for k, v in OpenEXR.File(
        str(tmp / "ggx.exr"), separate_channels=True).channels().items()}
    rows, cols = texels.ij[:, 0], texels.ij[:, 1]
    idx = np.asarray(OpenEXR.File(str(tmp / "index.exr"), separate_channels=True)
                     .channels()["texel"].pixels)
    np.testing.assert_array_equal(idx[rows, cols], np.arange(1, len(texels) + 1))

    def rgb(name: str) -> np.ndarray:
        return np.stack([ch[f"{name}.{c}"][rows, cols] for c in "RGB"], 1).astype(float)

    lobe = Microfacet.from_arrays({
        "diffuse": rgb("diffuse"), "specular": rgb("specular"),
        "edge": np.ones((len(texels), 3)), "roughness": ch["roughness.Y"][rows, cols],
        "meta": {"format": "matacq.microfacet", "version": 1,
                 "params": Microfacet().get_params()}})
    return lobe, sidecar


def _heldout(chain: dict[str, Any]) -> tuple[np.ndarray, ...]:
    """The held-out samples as the extract stored them (same seed, same draws)."""
    rng = np.random.default_rng(3)
    t = len(chain["texels"])
    out = []
    for image in range(IMAGES):
        wi, wo = _hemisphere(rng, t), _hemisphere(rng, t)
        if image in HELDOUT:
            out.append((np.arange(t), np.full(t, image), wi, wo))
    tex, img, wi, wo = (np.concatenate(c) for c in zip(*out, strict=True))
    return tex, img, wi.astype(np.float32), wo.astype(np.float32)


@pytest.mark.parametrize("which", ["ssf", "mf"])
def test_exr_archive_round_trips_and_reports_the_ggx_heldout_error(
        embedded: Deployment, chain: dict[str, Any], which: str, tmp_path: Path) -> None:
    material = chain[f"{which}_id"]
    url = f"/v1/materials/{material}/export/exr"
    with embedded.client() as c:
        data = wait_export(c, url).content
        assert c.get(url, headers={"Accept-Encoding": "identity"}).content == data  # cached
        meta = _export_meta(c, material, "exr")
    texels: TexelMap = chain["texels"]
    lobe, sidecar = _ggx_from_archive(data, texels, tmp_path)
    source = chain["ssf"] if which == "ssf" else chain["truth"]
    with zipfile.ZipFile(io.BytesIO(data)) as z:  # the factor textures are the package's
        names = set(z.namelist())
        first = "coefficients_0.exr" if which == "ssf" else "diffuse.exr"
        assert first in names and first in sidecar["files"], names
        if which == "ssf":
            assert "factor_theta_h" in sidecar["arrays"] or any(
                k.startswith("factor_") for k in sidecar["arrays"])
    approx = meta["approximation"]
    assert "training directions" in approx["directions"]
    held = approx["heldout"]
    assert held["images"] == list(HELDOUT)
    # the reported held-out error is the exported lobe's, computed independently here
    tex, img, wi, wo = _heldout(chain)
    truth = chain["truth"].predict(tex, wi, wo)
    ours = per_group_errors(lobe.predict(tex, wi, wo), truth, img)
    theirs = per_group_errors(source.predict(tex, wi, wo), truth, img)
    assert held["approximation"]["rel_rms_median"] == pytest.approx(ours["rel_rms_median"],
                                                                    rel=1e-3, abs=1e-5)
    assert held["material"]["rel_rms_median"] == pytest.approx(theirs["rel_rms_median"],
                                                               rel=1e-3, abs=1e-5)
    # against the ground truth (noise-free): the lobe is about as good as the material it
    # approximates; for the microfacet truth (F90 in [0.8, 1], glTF's is 1) it is close
    limit = 0.05 if which == "mf" else theirs["rel_rms_median"] + 0.05
    print(f"{which}: held-out rel RMS vs truth: lobe {ours['rel_rms_median']:.4f}, material "
          f"{theirs['rel_rms_median']:.4f}; lobe vs material {approx['fit_rel_rms']:.4f}")
    assert ours["rel_rms_median"] < limit, (ours["rel_rms_median"], theirs["rel_rms_median"])


@pytest.mark.parametrize("which", ["ssf", "mf"])
def test_glb_passes_the_khronos_validator(embedded: Deployment, chain: dict[str, Any],
                                          which: str, tmp_path: Path) -> None:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the glTF validator cannot run")
    assert (VALIDATOR / "node_modules" / "gltf-validator").is_dir(), \
        "run scripts/setup.sh --test (it installs the pinned gltf-validator)"
    material = chain[f"{which}_id"]
    with embedded.client() as c:
        glb = wait_export(c, f"/v1/materials/{material}/export/glb").content
        meta = _export_meta(c, material, "glb")
    (tmp_path / "m.glb").write_bytes(glb)
    out = subprocess.run([node, str(VALIDATOR / "validate.js"), str(tmp_path / "m.glb")],
                         capture_output=True, text=True, timeout=60, check=True)
    report = json.loads(out.stdout)
    issues = report["issues"]
    assert issues["numErrors"] == 0, issues["messages"]
    assert report["info"]["version"] == "2.0" and report["info"]["materialCount"] == 1
    assert meta["approximation"]["heldout"]["approximation"]["rel_rms_median"] is not None
    # the validator does find errors: the same file with a buffer that claims a byte more
    doc_len = int.from_bytes(glb[12:16], "little")
    doc = json.loads(glb[20: 20 + doc_len])
    doc["buffers"][0]["byteLength"] += 1
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    rest = glb[20 + doc_len:]
    bad = glb[:8] + (12 + 8 + len(js) + len(rest)).to_bytes(4, "little") + \
        len(js).to_bytes(4, "little") + glb[16:20] + js + rest
    (tmp_path / "bad.glb").write_bytes(bad)
    out = subprocess.run([node, str(VALIDATOR / "validate.js"), str(tmp_path / "bad.glb")],
                         capture_output=True, text=True, timeout=60, check=True)
    assert json.loads(out.stdout)["issues"]["numErrors"] > 0


def test_export_refusals_and_jobs(embedded: Deployment, chain: dict[str, Any]) -> None:
    dense = chain["dense_id"]
    with embedded.client() as c, embedded.client(token=None) as anon:
        for fmt in ("glb", "exr"):
            r = c.get(f"/v1/materials/{dense}/export/{fmt}")
            assert r.status_code == 422 and r.json()["problems"][0]["field"] == "format"
        assert c.get(f"/v1/materials/{dense}/export/obj").status_code == 422
        assert c.get("/v1/materials/nope/export/npz").status_code == 404
        lone = publish_material(embedded.services, chain["mesh"], chain["texels"],
                                chain["truth"], with_registration=False)
        r = c.get(f"/v1/materials/{lone}/export/glb")
        assert r.status_code == 409 and "no registration" in r.json()["detail"]
        with np.load(io.BytesIO(wait_export(c, f"/v1/materials/{lone}/export/npz").content),
                     allow_pickle=False) as z:  # the arrays need no atlas
            assert "diffuse" in z.files and "texel/ij" not in z.files
        assert anon.get(f"/v1/materials/{dense}/export/npz").status_code == 401
        r = wait_export(c, f"/v1/materials/{dense}/export/npz")  # the arrays: any model
        with np.load(io.BytesIO(r.content), allow_pickle=False) as z:
            assert "metadata" in z.files
        # POST of a succeeded export is that job, not a new one
        a = c.post(f"/v1/materials/{dense}/export/npz")
        b = c.post(f"/v1/materials/{dense}/export/npz")
        assert a.status_code == b.status_code == 202
        assert a.json()["id"] == b.json()["id"] and a.json()["state"] == "succeeded"


def test_cli_export_waits_for_the_job_and_writes_the_file(embedded: Deployment,
                                                          chain: dict[str, Any],
                                                          tmp_path: Path) -> None:
    """``matacq export ID glb`` on a material with no export yet: the job is queued, its
    progress shown, the file written (the same bytes the route then serves)."""
    from typer.testing import CliRunner

    from service.cli import app

    mid = _chain(embedded.services, chain["mesh"], chain["texels"], chain["truth"],
                 chain["truth"], tmp_path / "scratch")
    out = tmp_path / "m.glb"
    res = CliRunner().invoke(app, ["export", mid, "glb", "--out", str(out), "--url",
                                   embedded.base_url, "--token", ADMIN])
    assert res.exit_code == 0, res.output
    assert "export" in res.output and "succeeded" in res.output  # the job board's lines
    with embedded.client() as c:
        served = c.get(f"/v1/materials/{mid}/export/glb",
                       headers={"Accept-Encoding": "identity"})
    assert served.status_code == 200 and out.read_bytes() == served.content
    assert out.read_bytes()[:4] == b"glTF"
    res = CliRunner().invoke(app, ["materials", "export", mid, "--format", "obj", "--url",
                                   embedded.base_url, "--token", ADMIN])
    assert res.exit_code != 0



def _wait_shared(anon: httpx.Client, url: str, done: set[int], timeout_s: float = 120.0
                 ) -> httpx.Response:
    """GET a share link's export until it answers one of ``done``; every 202 on the way is
    the export job, polled at the link (the holder cannot read /v1/jobs)."""
    deadline = time.monotonic() + timeout_s
    while True:
        r = anon.get(url, headers={"Accept-Encoding": "identity"})
        if r.status_code in done:
            return r
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["kind"] == "export" and job["worker"] is None
        assert r.headers["location"] == url
        assert time.monotonic() < deadline, f"export still {job['state']}: {job['message']}"
        time.sleep(0.3)


def _export_jobs(services: Any, material: str) -> list[Any]:
    from storage import jobs as jobrepo

    with services.db.session() as s:
        return jobrepo.children_of_kind(s, material, "export")


def test_a_share_link_exports_with_the_shared_package_caching(embedded: Deployment,
                                                              chain: dict[str, Any]) -> None:
    """``GET /v1/shared/{secret}/export/npz`` with no token: the first request queues the
    material's export job (202, polled at the link), then the same bytes and ETag as the
    token route, cached publicly, 304 and Range; POST is not the holder's; a revoked link
    is 404."""
    mid = publish_material(embedded.services, chain["mesh"], chain["texels"], chain["truth"])
    with embedded.client() as c, embedded.client(token=None) as anon:
        share = c.post(f"/v1/materials/{mid}/shares").json()
        url = f"{share['url']}/export/npz"
        first = anon.get(url)
        assert first.status_code == 202 and first.json()["params"]["material"] == mid
        r = _wait_shared(anon, url, {200})
        assert r.headers["cache-control"].startswith("public") and "immutable" in \
            r.headers["cache-control"]
        owner = c.get(f"/v1/materials/{mid}/export/npz", headers={"Accept-Encoding": "identity"})
        assert owner.status_code == 200 and owner.headers["cache-control"].startswith("private")
        assert r.content == owner.content and r.headers["etag"] == owner.headers["etag"]
        assert r.headers["etag"].startswith('"') and not r.headers["etag"].startswith('W/')
        with np.load(io.BytesIO(r.content), allow_pickle=False) as z:
            assert "metadata" in z.files and "texel/ij" in z.files
        assert anon.get(url, headers={"If-None-Match": r.headers["etag"]}).status_code == 304
        part = anon.get(url, headers={"Range": "bytes=0-9", "Accept-Encoding": "identity"})
        assert part.status_code == 206 and part.content == r.content[:10]
        assert [j.id for j in _export_jobs(embedded.services, mid)] == [first.json()["id"]]
        assert anon.post(url).status_code == 405  # queueing again is the owner's
        assert c.delete(f"/v1/materials/{mid}/shares/{share['id']}").status_code == 204
        gone = anon.get(url)
        assert gone.status_code == 404 and "no such shared material" in gone.json()["detail"]


def test_a_share_link_export_refusals(embedded: Deployment, chain: dict[str, Any],
                                      tmp_path: Path) -> None:
    """Through a link: a dense material's glb is 422, one with no registration 409; a failed
    export answers 409 naming the owner, and only the owner's POST queues it again."""
    from tests.e2e.test_viewer import _publish

    with embedded.client() as c, embedded.client(token=None) as anon:
        def link(material: str) -> str:
            return str(c.post(f"/v1/materials/{material}/shares").json()["url"])

        r = anon.get(f"{link(chain['dense_id'])}/export/glb")
        assert r.status_code == 422 and r.json()["problems"][0]["field"] == "format"
        lone = publish_material(embedded.services, chain["mesh"], chain["texels"],
                                chain["truth"], with_registration=False)
        r = anon.get(f"{link(lone)}/export/glb")
        assert r.status_code == 409 and "no registration" in r.json()["detail"]
        assert anon.get(f"{link(lone)}/export/obj").status_code == 422

        def broken(ctx: JobContext) -> dict[str, Any]:  # a package that cannot be read
            ctx.put_artifact(PACKAGE, b"not a package", meta={"model": "microfacet"})
            return {"model": "microfacet"}

        bad = _publish(embedded.services, "fit", {"model": "microfacet", "params": {}}, [],
                       broken)
        url = f"{link(bad)}/export/npz"
        r = _wait_shared(anon, url, {409})
        assert "cannot be read" in r.json()["detail"] and "owner" in r.json()["detail"]
        old = [j.id for j in _export_jobs(embedded.services, bad)]
        assert len(old) == 1 and anon.get(url).status_code == 409  # not queued again
        again = c.post(f"/v1/materials/{bad}/export/npz")
        assert again.status_code == 202 and again.json()["id"] != old[0]
        assert len(_export_jobs(embedded.services, bad)) == 2


def test_concurrent_first_gets_queue_one_export_job(embedded: Deployment,
                                                    chain: dict[str, Any]) -> None:
    """Many first GETs at once, through the token route and a share link, each on its own
    connection: one export job, the one every 202 names (the database's unique key)."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    n = 12
    mid = publish_material(embedded.services, chain["mesh"], chain["texels"], chain["truth"])
    with embedded.client() as c:
        share = c.post(f"/v1/materials/{mid}/shares").json()["url"]
    gate = threading.Barrier(n)

    def ask(i: int) -> httpx.Response:
        shared = i % 2 == 1
        with embedded.client(token=None if shared else ADMIN) as cl:
            gate.wait(30)
            return cl.get(f"{share}/export/npz" if shared
                          else f"/v1/materials/{mid}/export/npz")

    with ThreadPoolExecutor(n) as pool:
        answers = list(pool.map(ask, range(n)))
    assert all(r.status_code in (200, 202) for r in answers), [r.text for r in answers]
    jobs = _export_jobs(embedded.services, mid)
    assert len(jobs) == 1
    assert {r.json()["id"] for r in answers if r.status_code == 202} == {jobs[0].id}
