"""Material downloads over real HTTP (uvicorn + httpx): strong ETags from the content hashes,
immutable caching (private with a token, public on share links), 304, single ranges (206,
416), gzip where it helps; the npz and EXR exports (made by export jobs, served from their
artifacts) round-trip to the package's values.

Materials are published as ``tests/e2e/test_viewer.py`` does (a ``register`` job's mesh and
texel map, a ``fit`` job's package, through a real ``JobContext``), without a fit running.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from acquisition.registration.atlas import texel_map
from acquisition.texels import TexelMap
from fitting.microfacet import Microfacet
from fitting.registry import load_model
from storage.package import read_package
from tests.e2e.test_viewer import _model, _quad, publish_material
from tests.integration.conftest import Deployment
from tests.integration.test_exports import wait_export

YEAR = "max-age=31536000, immutable"


@pytest.fixture(scope="module")
def world(embedded: Deployment) -> dict[str, Any]:
    mesh = _quad()
    texels = texel_map(mesh, (24, 32))
    model = _model(texels)
    mid = publish_material(embedded.services, mesh, texels, model)
    rng = np.random.default_rng(5)
    t = len(texels)
    noisy = Microfacet.from_arrays({  # another material on the same registration
        "diffuse": rng.random((t, 3)), "specular": rng.random((t, 3)), "edge": rng.random((t, 3)),
        "roughness": rng.uniform(0.1, 1, t),
        "meta": {"format": "matacq.microfacet", "version": 1, "params": Microfacet().get_params()}})
    noisy_id = publish_material(embedded.services, mesh, texels, noisy)
    other = publish_material(embedded.services, mesh, texels, model, name="ssf")
    with embedded.client() as c:
        secret = c.post(f"/v1/materials/{mid}/shares").json()["url"]
    return {"id": mid, "noisy": noisy_id, "other": other, "share": secret, "texels": texels,
            "model": model}


def _client(dep: Deployment, **kw: Any) -> httpx.Client:
    return dep.client(**kw)


def _identity(c: httpx.Client, url: str) -> httpx.Response:
    if "/export/" in url:  # made by a job: 202 until it has succeeded
        wait_export(c, url)
    r = c.get(url, headers={"Accept-Encoding": "identity"})
    assert r.status_code == 200, r.text
    assert "content-encoding" not in r.headers
    return r


@pytest.mark.parametrize("where", ["token", "share"])
def test_package_etag_304_ranges_and_gzip(embedded: Deployment, world: dict[str, Any],
                                          where: str) -> None:
    url = (f"/v1/materials/{world['id']}/package" if where == "token"
           else f"{world['share']}/package")
    with _client(embedded, token=None if where == "share" else "test-admin-secret") as c:
        r1, r2 = _identity(c, url), _identity(c, url)
        body = r1.content
        sha = hashlib.sha256(body).hexdigest()
        assert r1.headers["etag"] == r2.headers["etag"] == f'"{sha}"'
        assert r1.headers["cache-control"] == ("private, " if where == "token" else "public, ") + YEAR
        assert r1.headers["accept-ranges"] == "bytes" and "Accept-Encoding" in r1.headers["vary"]
        assert int(r1.headers["content-length"]) == len(body)

        r = c.get(url, headers={"If-None-Match": f'"{sha}"'})
        assert r.status_code == 304 and r.content == b"" and r.headers["etag"]
        r = c.get(url, headers={"If-None-Match": f'W/"x", "{sha}"', "Accept-Encoding": "identity"})
        assert r.status_code == 304
        r = c.get(url, headers={"If-None-Match": '"something-else"', "Accept-Encoding": "identity"})
        assert r.status_code == 200 and r.content == body

        n = len(body)
        for spec, lo, hi in (("10-99", 10, 99), ("100-", 100, n - 1), ("-16", n - 16, n - 1),
                             (f"5-{n + 1000}", 5, n - 1), ("0-0", 0, 0)):
            r = c.get(url, headers={"Range": f"bytes={spec}", "Accept-Encoding": "gzip"})
            assert r.status_code == 206, spec
            assert r.headers["content-range"] == f"bytes {lo}-{hi}/{n}"
            assert "content-encoding" not in r.headers  # ranges are of the identity bytes
            assert r.content == body[lo: hi + 1]
        for spec in (f"{n}-", f"{n + 5}-{n + 9}", "-0"):
            r = c.get(url, headers={"Range": f"bytes={spec}"})
            assert r.status_code == 416, spec
            assert r.headers["content-range"] == f"bytes */{n}"
            assert "cache-control" not in r.headers and r.json()["detail"]
        for spec in ("bytes=0-1,5-9", "bytes=9-3", "items=0-5", "bytes=x-"):
            r = c.get(url, headers={"Range": spec, "Accept-Encoding": "identity"})
            assert r.status_code == 200 and r.content == body, spec  # ignored: RFC 9110 §14.2
        r = c.get(url, headers={"Range": "bytes=0-9", "If-Range": '"old"',
                                "Accept-Encoding": "identity"})
        assert r.status_code == 200 and r.content == body
        r = c.get(url, headers={"Range": "bytes=0-9", "If-Range": f'"{sha}"'})
        assert r.status_code == 206 and r.content == body[:10]

        with c.stream("GET", url, headers={"Accept-Encoding": "gzip"}) as s:
            raw = b"".join(s.iter_raw())
            assert s.headers["content-encoding"] == "gzip"
            assert s.headers["etag"] == f'"{sha}-gz"'
            assert s.headers["cache-control"] == r1.headers["cache-control"]
        assert gzip.decompress(raw) == body and len(raw) < 0.9 * n
        r = c.get(url, headers={"If-None-Match": f'"{sha}-gz"', "Accept-Encoding": "gzip"})
        assert r.status_code == 304 and r.headers["etag"] == f'"{sha}-gz"'


def test_share_link_and_token_route_serve_the_same_representation(
        embedded: Deployment, world: dict[str, Any]) -> None:
    with _client(embedded) as c, _client(embedded, token=None) as anon:
        for tail in ("package", "mesh.ply", "texels"):
            a = _identity(c, f"/v1/materials/{world['id']}/{tail}")
            b = _identity(anon, f"{world['share']}/{tail}")
            assert a.content == b.content and a.headers["etag"] == b.headers["etag"], tail
            assert b.headers["cache-control"] == "public, " + YEAR
            assert a.headers["cache-control"] == "private, " + YEAR
            r = anon.get(f"{world['share']}/{tail}", headers={"If-None-Match": a.headers["etag"]})
            assert r.status_code == 304, tail
        assert anon.get(f"/v1/materials/{world['id']}/package").status_code == 401


def test_gzip_only_where_it_helps(embedded: Deployment, world: dict[str, Any]) -> None:
    """The EXR is ZIP-compressed already: gzip would save < 10 %, so it is sent as is."""
    url = f"/v1/materials/{world['id']}/export/exr"
    with _client(embedded) as c:
        body = _identity(c, url).content
        with c.stream("GET", url, headers={"Accept-Encoding": "gzip"}) as s:
            raw = b"".join(s.iter_raw())
            assert "content-encoding" not in s.headers
            assert not s.headers["etag"].endswith('-gz"')
        assert raw == body
        r = c.get(url, headers={"Accept-Encoding": "gzip;q=0"})
        assert "content-encoding" not in r.headers


@pytest.mark.parametrize("tail", ["mesh.ply", "texels", "export/glb", "export/npz",
                                  "export/exr"])
def test_every_immutable_download_is_cached_and_ranged(embedded: Deployment,
                                                       world: dict[str, Any], tail: str) -> None:
    url = f"/v1/materials/{world['id']}/{tail}"
    with _client(embedded) as c:
        a, b = _identity(c, url), _identity(c, url)
        assert a.content == b.content and a.headers["etag"] == b.headers["etag"]
        assert a.headers["cache-control"] == "private, " + YEAR
        assert c.get(url, headers={"If-None-Match": a.headers["etag"]}).status_code == 304
        r = c.get(url, headers={"Range": "bytes=3-40"})
        assert r.status_code == 206 and r.content == a.content[3:41]
        assert c.get(url, headers={"Range": f"bytes={len(a.content)}-"}).status_code == 416
        # another material with the same registration: the same mesh, another export
        other = _identity(c, f"/v1/materials/{world['noisy']}/{tail}")
        if tail.startswith("export/"):
            assert other.headers["etag"] != a.headers["etag"]
        else:
            assert other.headers["etag"] == a.headers["etag"]


@pytest.mark.parametrize("tail", ["mesh.ply", "texels", "export/glb", "export/npz",
                                  "export/exr"])
def test_a_share_link_serves_the_same_downloads_publicly(embedded: Deployment,
                                                         world: dict[str, Any], tail: str) -> None:
    """Through the share link, with no token: the bytes and strong ETag of the token route
    (an export: the same job's output), cached publicly, 304, Range, 416."""
    with _client(embedded) as c, _client(embedded, token=None) as anon:
        a = _identity(c, f"/v1/materials/{world['id']}/{tail}")
        url = f"{world['share']}/{tail}"
        s = anon.get(url, headers={"Accept-Encoding": "identity"})
        assert s.status_code == 200 and s.content == a.content
        assert s.headers["etag"] == a.headers["etag"]
        assert s.headers["cache-control"] == "public, " + YEAR
        assert anon.get(url, headers={"If-None-Match": s.headers["etag"]}).status_code == 304
        r = anon.get(url, headers={"Range": "bytes=3-40"})
        assert r.status_code == 206 and r.content == a.content[3:41]
        assert anon.get(url, headers={"Range": f"bytes={len(a.content)}-"}).status_code == 416


def test_npz_export_round_trips_to_the_same_predictions(embedded: Deployment,
                                                        world: dict[str, Any]) -> None:
    with _client(embedded) as c:
        pkg = _identity(c, f"/v1/materials/{world['id']}/package").content
        npz = _identity(c, f"/v1/materials/{world['id']}/export/npz").content
    header, arrays = read_package(pkg)
    with np.load(io.BytesIO(npz), allow_pickle=False) as z:
        got = {k: z[k] for k in z.files}
    meta = json.loads(str(got.pop("metadata")))
    assert meta["model"] == "microfacet" and meta["colour_space"] == "linear-srgb"
    assert meta["meta"] == header["meta"] and meta["texels"]["resolution"] == [24, 32]
    texels: TexelMap = world["texels"]
    np.testing.assert_array_equal(got["texel/ij"], texels.ij)
    np.testing.assert_array_equal(got["texel/uv"], texels.uv)
    rng = np.random.default_rng(2)
    n, t = 500, len(texels)
    texel = rng.integers(0, t, n)
    wi, wo = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]), np.abs(wo[:, 2])
    from_pkg = load_model("microfacet", {**arrays, **header["meta"]}, {})
    from_npz = load_model(meta["model"], {k: v for k, v in got.items()
                                          if not k.startswith("texel/")} | meta["meta"], {})
    np.testing.assert_array_equal(from_npz.predict(texel, wi, wo), from_pkg.predict(texel, wi, wo))


def test_exr_export_holds_the_maps_at_texel_centres(embedded: Deployment, world: dict[str, Any],
                                                    tmp_path: Path) -> None:
    """One OpenEXR per factor texture (the package's per-texel arrays, exactly), the GGX
    lobe's maps, the texel index, and a sidecar naming every file's channels."""
    import zipfile

    import OpenEXR  # the bindings acquisition.imageio reads EXR with

    with _client(embedded) as c:
        pkg = _identity(c, f"/v1/materials/{world['id']}/package").content
        data = _identity(c, f"/v1/materials/{world['id']}/export/exr").content
    _header, arrays = read_package(pkg)
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        sidecar = json.loads(z.read("material.json"))
        assert set(z.namelist()) == {"material.json", *sidecar["files"]}
        for name in z.namelist():
            (tmp_path / name).write_bytes(z.read(name))
    assert sidecar["model"] == "microfacet" and sidecar["colour_space"] == "linear-srgb"
    texels: TexelMap = world["texels"]
    rows, cols = texels.ij[:, 0], texels.ij[:, 1]
    for name, comps in (("diffuse", "RGB"), ("specular", "RGB"), ("edge", "RGB"),
                        ("roughness", "Y")):
        f = OpenEXR.File(str(tmp_path / f"{name}.exr"), separate_channels=True)
        ch = {k: np.asarray(v.pixels) for k, v in f.channels().items()}
        assert set(ch) == set(sidecar["files"][f"{name}.exr"]["channels"]) == set(comps)
        assert json.loads(f.header()["matacq"])["array"] == name
        want = arrays[name].reshape(len(texels), -1)
        for k, comp in enumerate(comps):
            img = ch[comp]
            assert img.shape == (24, 32) and img.dtype == np.float32
            np.testing.assert_array_equal(img[rows, cols], want[:, k])
        if comps == "RGB":  # as the ingest opens one: layers grouped, RGB order
            layers = {k: np.asarray(v.pixels) for k, v in OpenEXR.File(
                str(tmp_path / f"{name}.exr")).channels().items()}
            np.testing.assert_array_equal(layers["RGB"][rows, cols], want)
    ggx = OpenEXR.File(str(tmp_path / "ggx.exr"), separate_channels=True).channels()
    assert set(ggx) == set(sidecar["files"]["ggx.exr"]["channels"]) >= {"roughness.Y",
                                                                          "diffuse.R"}
    index = np.asarray(OpenEXR.File(str(tmp_path / "index.exr"), separate_channels=True)
                       .channels()["texel"].pixels)
    np.testing.assert_array_equal(index[rows, cols], np.arange(1, len(texels) + 1))
    assert (index == 0).sum() == 24 * 32 - len(texels)


def test_every_cached_download_documents_206_304_416() -> None:
    from service.app import openapi_schema

    paths = openapi_schema()["paths"]
    ops = [p for p in paths if p.startswith(("/v1/materials/{job_id}/", "/v1/shared/{secret}/"))
           and p.rsplit("/", 1)[-1] in ("package", "mesh.ply", "texels", "{format}")]
    assert len(ops) == 8, ops  # the shared export too
    for p in ops:
        assert {"200", "206", "304", "404", "416"} <= set(paths[p]["get"]["responses"]), p
