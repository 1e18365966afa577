"""Capture ingest through the real HTTP API: manifests, tus uploads, archives, commit."""

from __future__ import annotations

import copy
import io
import json
import tarfile
import zipfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from acquisition.imageio import write_exr
from storage import tokens as tokrepo
from storage.db import Database
from tests.integration.conftest import Deployment, wait_for
from tests.support.captures import (
    VALIDATE_ONLY,
    refresh_files,
    sha256,
    tiny_capture,
    tus_upload,
    upload_all,
)


def create(c: httpx.Client, manifest: dict[str, Any]) -> httpx.Response:
    return c.post("/v1/captures", json=manifest)


def problems(r: httpx.Response) -> list[tuple[str | None, str, str]]:
    return [(p["file"], p["field"], p["reason"]) for p in r.json()["problems"]]


@pytest.fixture
def tiny(tmp_path: Path) -> tuple[Path, dict[str, Any]]:
    return tmp_path, tiny_capture(tmp_path, seed=hash(tmp_path.name) % 1000)


def test_upload_file_by_file_commit_and_validate(embedded: Deployment, tiny: tuple[Path, dict]) -> None:
    root, manifest = tiny
    with embedded.client() as c:
        r = create(c, manifest)
        assert r.status_code == 201, r.text
        cap = r.json()
        assert r.headers["location"] == f"/v1/captures/{cap['id']}"
        assert cap["state"] == "uploading" and cap["files_total"] == 4
        for f in cap["files"]:
            assert f["upload_url"].startswith(f"/v1/captures/{cap['id']}/files/")
        upload_all(c, cap, root)
        got = c.get(f"/v1/captures/{cap['id']}").json()
        assert got["files_complete"] == 4 and got["received_bytes"] == got["total_bytes"]
        r = c.post(f"/v1/captures/{cap['id']}/commit", json=VALIDATE_ONLY)
        assert r.status_code == 202, r.text
        jobs = r.json()["jobs"]
        assert len(jobs) == 1
        assert c.post(f"/v1/captures/{cap['id']}/commit", json=VALIDATE_ONLY).status_code == 409
    job = embedded.wait_state(jobs[0], {"succeeded", "failed"})
    assert job["state"] == "succeeded", job["error"]
    assert job["kind"] == "validate" and job["result"]["images"] == 4
    assert [a["name"] for a in job["artifacts"]] == ["validation.json"]


def test_resume_after_a_cut(embedded: Deployment, tmp_path: Path) -> None:
    manifest = tiny_capture(tmp_path, n_views=1, n_lights=1, width=256, height=256, seed=5)
    path = tmp_path / manifest["images"][0]["file"]
    data = path.read_bytes()
    with embedded.client() as c:
        cap = create(c, manifest).json()
        url = cap["files"][0]["upload_url"]
        cut = len(data) * 2 // 3

        def body():  # type: ignore[no-untyped-def]
            yield data[: cut // 2]
            yield data[cut // 2: cut]
            raise ConnectionResetError("link to the rig dropped")

        with pytest.raises((httpx.HTTPError, ConnectionResetError)):
            c.patch(url, content=body(), headers={
                "Tus-Resumable": "1.0.0", "Upload-Offset": "0",
                "Content-Type": "application/offset+octet-stream"})

        def offset() -> int:
            return int(c.head(url).headers["Upload-Offset"])

        got = wait_for(lambda: (o := offset()) > 0 and o, 10, what="bytes before the cut kept")
        assert 0 < got <= cut
        r = tus_upload(c, url, data, offset=got)
        assert r.status_code == 204 and int(r.headers["Upload-Offset"]) == len(data)
        head = c.head(url)
        assert head.headers["Upload-Offset"] == head.headers["Upload-Length"] == str(len(data))
        assert c.post(f"/v1/captures/{cap['id']}/commit", json=VALIDATE_ONLY).status_code == 202


def test_tus_protocol_errors(embedded: Deployment, tiny: tuple[Path, dict]) -> None:
    root, manifest = tiny
    data = (root / manifest["images"][0]["file"]).read_bytes()
    with embedded.client() as c:
        cap = create(c, manifest).json()
        url = next(f["upload_url"] for f in cap["files"] if f["path"] == manifest["images"][0]["file"])
        opts = c.options(url)
        assert opts.status_code == 204 and opts.headers["Tus-Version"] == "1.0.0"
        assert "checksum" in opts.headers["Tus-Extension"]
        hdr = {"Tus-Resumable": "1.0.0", "Content-Type": "application/offset+octet-stream"}
        r = c.patch(url, content=data[:10], headers={**hdr, "Upload-Offset": "5"})
        assert r.status_code == 409 and r.headers["Upload-Offset"] == "0"
        assert "does not match the server's offset 0" in r.json()["detail"]
        r = c.patch(url, content=data[:10], headers={**hdr, "Content-Type": "text/plain",
                                                     "Upload-Offset": "0"})
        assert r.status_code == 415
        r = c.patch(url, content=data + b"extra", headers={**hdr, "Upload-Offset": "0"})
        assert r.status_code == 413 and "more than the declared" in r.json()["detail"]
        r = c.patch(url, content=data[:10], headers={**hdr, "Upload-Offset": "0",
                                                     "Upload-Checksum": "sha256 AAAA"})
        assert r.status_code == 460 and int(c.head(url).headers["Upload-Offset"]) == 0
        r = c.patch(url, content=data[:10], headers={**hdr, "Upload-Offset": "0",
                                                     "Upload-Checksum": "crc32 AAAA"})
        assert r.status_code == 400
        assert c.patch(url, content=b"", headers=hdr).status_code == 400  # no offset
        r = c.patch(url, content=data[:10], headers={**hdr, "Upload-Offset": "0",
                                                     "Tus-Resumable": "0.2.2"})
        assert r.status_code == 412
        assert c.head(url.replace("/files/", "/files/99999") ).status_code == 404


def test_wrong_digest_is_caught_at_completion(embedded: Deployment, tiny: tuple[Path, dict]) -> None:
    root, manifest = tiny
    first = manifest["files"][0]
    data = bytearray((root / first["path"]).read_bytes())
    data[-1] ^= 0xFF
    with embedded.client() as c:
        cap = create(c, manifest).json()
        url = next(f["upload_url"] for f in cap["files"] if f["path"] == first["path"])
        r = tus_upload(c, url, bytes(data), chunk=1 << 30)
        assert r.status_code == 460
        assert problems(r) == [(first["path"], "sha256",
                                f"declared {first['sha256']}, received {sha256_bytes(bytes(data))}")]
        assert c.head(url).headers["Upload-Offset"] == "0"
        r = c.post(f"/v1/captures/{cap['id']}/commit", json=VALIDATE_ONLY)
        assert r.status_code == 422
        assert any(p[0] == first["path"] and "not uploaded" in p[2] for p in problems(r))


def sha256_bytes(b: bytes) -> str:
    import hashlib

    return hashlib.sha256(b).hexdigest()


def test_bad_images_are_reported_at_commit(embedded: Deployment, tmp_path: Path) -> None:
    manifest = tiny_capture(tmp_path, n_views=1, n_lights=3, seed=7)
    truncated, nan_img, png = (im["file"] for im in manifest["images"])
    p = tmp_path / truncated
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    img = np.ones((24, 32, 3), np.float32)
    img[3, 4] = np.nan
    write_exr(tmp_path / nan_img, img)
    import cv2

    png_name = png.replace(".exr", ".png")
    cv2.imwrite(str(tmp_path / png_name), np.zeros((20, 30, 3), np.uint8))
    manifest["images"][2]["file"] = png_name
    manifest["files"] = []
    refresh_files(tmp_path, manifest)
    with embedded.client() as c:
        cap = create(c, manifest).json()
        upload_all(c, cap, tmp_path)
        r = c.post(f"/v1/captures/{cap['id']}/commit", json=VALIDATE_ONLY)
    assert r.status_code == 422
    probs = {p[0]: p for p in problems(r)}
    assert "truncated or corrupt" in probs[truncated][2] and probs[truncated][1] == "images[0].file"
    assert probs[nan_img][2] == "1 pixel(s) with NaN and 0 with Inf (of 768)"
    assert probs[png_name][2] == "image is 30×20 pixels but sensor 'cam' is 32×24"


@pytest.mark.parametrize(
    ("mutate", "field", "reason_part"),
    [
        (lambda m: m["files"].pop(0), "images[0].file", "is not listed in files"),
        (lambda m: m["images"][0].update(view="v9"), "images[0].view", "unknown view 'v9'"),
        (lambda m: m["images"][0].update(light="nope"), "images[0].light", "unknown light 'nope'"),
        (lambda m: m["images"].append(dict(m["images"][0])), "images[4]", "duplicate"),
        (lambda m: m["lights"][0].update(intensity=[1, -2, 1]), "lights[0].intensity", "negative"),
        (lambda m: m["files"][0].update(path="../etc/passwd"), "files[0].path", ".."),
        (lambda m: m["files"][0].update(sha256="xyz"), "files[0].sha256", "64 lowercase"),
        (lambda m: m["sensors"][0].update(model="OPENCV_FISHEYE", params=[40, 40, 16, 12, 0.1, 0, 0, 0]),
         "sensors[0].model", "sensor 'cam': camera model OPENCV_FISHEYE is not supported"),
    ],
)
def test_bad_manifests(embedded: Deployment, tiny: tuple[Path, dict], mutate: Any, field: str,
                       reason_part: str) -> None:
    _, manifest = tiny
    m = copy.deepcopy(manifest)
    mutate(m)
    with embedded.client() as c:
        r = create(c, m)
    assert r.status_code == 422, r.text
    assert r.json()["detail"] == "invalid capture manifest"
    hits = [p for p in problems(r) if p[1].startswith(field) and reason_part in p[2]]
    assert hits, problems(r)


def test_malformed_json_wrong_type_and_size_limits(embedded: Deployment, tiny: tuple[Path, dict]) -> None:
    _, manifest = tiny
    with embedded.client() as c:
        r = c.post("/v1/captures", content=b'{"rig": ', headers={"content-type": "application/json"})
        assert r.status_code == 422 and "malformed JSON at line 1" in problems(r)[0][2]
        r = c.post("/v1/captures", content=json.dumps(manifest), headers={"content-type": "text/plain"})
        assert r.status_code == 415
        m = copy.deepcopy(manifest)
        m["files"][0]["size"] = embedded.services.settings.max_upload_bytes + 1
        r = create(c, m)
        assert r.status_code == 413 and "over the limit" in problems(r)[0][2]
        big = b'{"x": "' + b"a" * (embedded.services.settings.max_manifest_bytes + 10) + b'"}'
        r = c.post("/v1/captures", content=big, headers={"content-type": "application/json"})
        assert r.status_code == 413


def _tar(root: Path, names: list[str], extra: list[tarfile.TarInfo] = (), mode: str = "w:gz") -> bytes:  # type: ignore[assignment]
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tf:
        for n in names:
            tf.add(root / n, arcname=n)
        for info in extra:
            tf.addfile(info, io.BytesIO(b"x" * info.size) if info.isreg() else None)
    return buf.getvalue()


def test_archive_upload_tar_and_zip(embedded: Deployment, tiny: tuple[Path, dict]) -> None:
    root, manifest = tiny
    names = [f["path"] for f in manifest["files"]]
    with embedded.client() as c:
        cap = create(c, manifest).json()
        half = names[:2]
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=_tar(root, half),
                   headers={"content-type": "application/gzip"})
        assert r.status_code == 200, r.text
        assert sorted(r.json()["accepted"]) == sorted(half)
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for n in names:
                zf.write(root / n, n)
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=buf.getvalue(),
                   headers={"content-type": "application/zip"})
        assert r.status_code == 200, r.text
        assert sorted(r.json()["accepted"]) == sorted(names[2:])
        assert sorted(r.json()["already_present"]) == sorted(half)
        assert c.post(f"/v1/captures/{cap['id']}/commit", json=VALIDATE_ONLY).status_code == 202


def _member(name: str, kind: bytes = tarfile.REGTYPE, size: int = 0, link: str = "") -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type, info.size, info.linkname = kind, size, link
    return info


@pytest.mark.parametrize(
    ("members", "status", "reason"),
    [
        ([_member("../escape.exr", size=3)], 422, "unsafe entry path '../escape.exr'"),
        ([_member("/abs.exr", size=3)], 422, "unsafe entry path '/abs.exr'"),
        ([_member("images/link.exr", tarfile.SYMTYPE, link="/etc/passwd")], 422, "is a symlink"),
        ([_member("images/hard.exr", tarfile.LNKTYPE, link="images/v0_l0.exr")], 422, "is a hard link"),
        ([_member("dev", tarfile.CHRTYPE)], 422, "is a device"),
        ([_member("a.exr", size=1), _member("a.exr", size=1)], 422, "duplicate entry 'a.exr'"),
    ],
)
def test_archive_path_tricks_are_rejected(embedded: Deployment, tiny: tuple[Path, dict],
                                          members: list[tarfile.TarInfo], status: int, reason: str) -> None:
    root, manifest = tiny
    with embedded.client() as c:
        cap = create(c, manifest).json()
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=_tar(root, [], members, mode="w"),
                   headers={"content-type": "application/x-tar"})
    assert r.status_code == status, r.text
    assert reason in r.json()["detail"]
    assert not (Path(embedded.services.settings.data_dir) / "escape.exr").exists()


def test_archive_bombs(embedded: Deployment, tmp_path: Path) -> None:
    manifest = tiny_capture(tmp_path, n_views=1, n_lights=1)
    name = manifest["files"][0]["path"]
    with embedded.client() as c:
        cap = create(c, manifest).json()
        buf = io.BytesIO()  # a zip entry that inflates 1000-fold
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr(name, b"\0" * (50 << 20))
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=buf.getvalue(),
                   headers={"content-type": "application/zip"})
        assert r.status_code == 413 and "archive bomb" in r.json()["detail"]
        tbuf = io.BytesIO()  # a gzip stream that inflates far beyond what the capture declares
        with tarfile.open(fileobj=tbuf, mode="w:gz") as tf:
            info = _member(name, size=200 << 20)
            tf.addfile(info, io.BytesIO(b"\0" * info.size))
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=tbuf.getvalue(),
                   headers={"content-type": "application/gzip"})
        assert r.status_code == 413, r.text  # refused from the entry's header: 200 MiB declared
        assert f"declares {200 << 20} bytes" in r.json()["detail"]
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=b"not an archive at all",
                   headers={"content-type": "application/x-tar"})
        assert r.status_code == 422 and "tar" in r.json()["detail"]
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=b"x",
                   headers={"content-type": "text/plain"})
        assert r.status_code == 415
        # the service kept serving and the capture is intact
        assert c.get(f"/v1/captures/{cap['id']}").json()["files_complete"] == 0
    with embedded.client(token=None) as c:
        assert c.get("/healthz").json()["status"] == "ok"


def test_delete_removes_only_unshared_blobs(embedded: Deployment, tmp_path: Path) -> None:
    a_root, b_root = tmp_path / "a", tmp_path / "b"
    ma = tiny_capture(a_root, n_views=1, n_lights=2, seed=11)
    mb = copy.deepcopy(ma)
    own = b_root / "images" / "own.exr"
    own.parent.mkdir(parents=True)
    write_exr(own, np.full((24, 32, 3), 0.5, np.float32))
    mb["images"][1]["file"] = "images/own.exr"
    for p in ("images/v0_l0.exr",):
        (b_root / p).write_bytes((a_root / p).read_bytes())
    mb["files"] = []
    refresh_files(b_root, mb)
    blobs = embedded.services.blobs
    with embedded.client() as c:
        ca = create(c, ma).json()
        upload_all(c, ca, a_root)
        cb = create(c, mb).json()
        shared = next(f for f in cb["files"] if f["path"] == "images/v0_l0.exr")
        assert shared["state"] == "complete"  # same bytes already stored: no upload needed
        upload_all(c, cb, b_root)
        only_a = next(f["sha256"] for f in ca["files"] if f["path"] == "images/v0_l1.exr")
        assert c.delete(f"/v1/captures/{ca['id']}").status_code == 204
        assert c.get(f"/v1/captures/{ca['id']}").status_code == 404
        assert blobs.exists(shared["sha256"]) and not blobs.exists(only_a)
        assert c.delete(f"/v1/captures/{cb['id']}").status_code == 204
        assert not blobs.exists(shared["sha256"]) and not blobs.exists(sha256(own))
        assert c.delete(f"/v1/captures/{cb['id']}").status_code == 404


def test_rig_calibrations_are_versioned(embedded: Deployment, tiny: tuple[Path, dict]) -> None:
    root, manifest = tiny
    rig = {"id": "dome-1", "kind": "dome", "sensors": manifest["sensors"],
           "views": manifest["views"], "lights": manifest["lights"]}
    with embedded.client() as c:
        r1 = c.post("/v1/rigs", json=rig)
        assert r1.status_code == 201, r1.text
        v1 = r1.json()["version"]
        r2 = c.post("/v1/rigs", json=rig)
        assert r2.json()["version"] == v1 + 1
        assert c.post("/v1/rigs", json={**rig, "version": 1}).status_code == 409
        assert c.post("/v1/rigs", json={**rig, "kind": "coaxial"}).status_code in (409, 422)
        got = c.get(f"/v1/rigs/dome-1/versions/{v1}").json()
        assert got["calibration"]["lights"] == rig["lights"]
        assert c.get("/v1/rigs/dome-1").json()["versions"][-2:] == [v1, v1 + 1]
        assert c.get("/v1/rigs/dome-1/versions/999").status_code == 404
        assert any(x["id"] == "dome-1" for x in c.get("/v1/rigs").json())
        slim = {"format_version": "1.0", "rig": {"kind": "dome", "calibration":
                {"id": "dome-1", "version": v1}}, "images": manifest["images"],
                "files": manifest["files"]}
        cap = create(c, slim)
        assert cap.status_code == 201, cap.text
        assert cap.json()["rig"] == {"id": "dome-1", "version": v1}
        upload_all(c, cap.json(), root)
        assert c.post(f"/v1/captures/{cap.json()['id']}/commit", json=VALIDATE_ONLY).status_code == 202
        slim["rig"]["calibration"]["version"] = 99
        r = create(c, slim)
        assert r.status_code == 422 and "was not found" in problems(r)[0][2]
        assert c.get("/v1/schemas/rig").json()["title"] == "RigCalibration"


def test_schema_and_listing(embedded: Deployment) -> None:
    with embedded.client(token=None) as c:
        schema = c.get("/v1/schemas/capture").json()
        assert schema["$schema"].endswith("2020-12/schema") and "images" in schema["properties"]
    with embedded.client() as c:
        page = c.get("/v1/captures", params={"limit": 2}).json()
        assert page["limit"] == 2 and len(page["items"]) <= 2


def test_tokens_endpoint_and_scopes(embedded: Deployment, tiny: tuple[Path, dict]) -> None:
    _, manifest = tiny
    with embedded.client() as c:
        r = c.post("/v1/tokens", json={"scopes": ["read"], "name": "viewer"})
        assert r.status_code == 201
        reader = r.json()
        assert reader["token"].startswith("mtq_")
        assert any(t["id"] == reader["id"] and "token" not in t for t in c.get("/v1/tokens").json())
        assert c.post("/v1/tokens", json={"scopes": ["root"]}).status_code == 422
    with embedded.client(token=reader["token"]) as c:
        assert c.get("/v1/captures").status_code == 200
        r = create(c, manifest)
        assert r.status_code == 403 and "'upload' scope" in r.json()["detail"]
        assert c.get("/v1/tokens").status_code == 403
    with embedded.client(token=None) as c:
        assert create(c, manifest).status_code == 401
        assert c.get("/v1/captures").status_code == 401
    with embedded.client() as c:
        assert c.delete(f"/v1/tokens/{reader['id']}").status_code == 204
    with embedded.client(token=reader["token"]) as c:
        assert c.get("/v1/captures").status_code == 401
    db = Database(embedded.services.settings.db_url)
    with db.session() as s:
        assert all(t.secret_sha256 != reader["token"] for t in tokrepo.list_tokens(s))


def refused(r: httpx.Response, *named: str) -> bool:
    """A 422 whose body names every one of ``named`` (the field, the reason)."""
    body = json.dumps(r.json())
    return r.status_code == 422 and all(n in body for n in named)


def test_commit_options_are_checked(embedded: Deployment, tiny: tuple[Path, dict]) -> None:
    """Every stage's options are the jobs' own typed records: a wrong one is a 422 at commit
    naming it, and nothing is committed or queued."""
    root, manifest = tiny
    with embedded.client() as c:
        cap = create(c, manifest).json()
        upload_all(c, cap, root)
        url = f"/v1/captures/{cap['id']}/commit"
        for body, named in [
            ({"stages": []}, ["stages"]),
            ({"stages": ["register"]}, ["stages", "prefix of"]),
            ({"stages": ["validate", "fit"]}, ["stages[1]", "'validate', 'register' or 'extract'"]),
            ({"stages": ["validate"], "fits": [{"model": "ssf"}]}, ["fits", "extract stage"]),
            ({"register": {"atlas_size": 512}}, ["register", "atlas_size"]),          # misspelt
            ({"extract": {"holdout": 0.2}}, ["extract", "holdout"]),
            ({"register": {"atlas_resolution": "512"}}, ["register", "atlas_resolution"]),  # type
            ({"register": {"atlas_resolution": 512.0}}, ["atlas_resolution"]),
            ({"register": {"mvs": 1}}, ["register", "mvs"]),
            ({"extract": {"batch_images": True}}, ["extract", "batch_images"]),
            ({"extract": {"dense": "no"}}, ["extract", "dense"]),
            ({"register": {"geometry": "nerf"}}, ["geometry", "poisson"]),            # enum
            ({"register": {"atlas_resolution": 4}}, ["atlas_resolution", "16"]),      # range
            ({"extract": {"holdout_fraction": 1.5}}, ["holdout_fraction"]),
            ({"extract": {"underexposure": 0.5, "saturation": 0.4}}, ["underexposure"]),
            ({"register": []}, ["register"]),
            ({"bogus": 1}, ["bogus"]),
        ]:
            r = c.post(url, json=body)
            assert refused(r, *named), (body, r.status_code, r.text)
        r = c.post(url, json={"fits": [{"model": "ssf", "params": {"rank": 3}}]})
        assert r.status_code == 422 and problems(r)[0][1] == "fits[0].params.rank"
        assert c.get(f"/v1/captures/{cap['id']}").json()["state"] == "uploading"
        assert c.get("/v1/jobs", params={"capture_id": cap["id"]}).json()["total"] == 0
        r = c.post(url, json={**VALIDATE_ONLY, "register": {"atlas_resolution": 512},
                              "extract": {"holdout_fraction": 0.2, "dense": False}})
        assert r.status_code == 202, r.text
        assert [embedded.job(j)["kind"] for j in r.json()["jobs"]] == ["validate"]


def test_commit_runs_each_fit_models_own_validation(embedded: Deployment,
                                                    tiny: tuple[Path, dict]) -> None:
    """A fit whose model would refuse its parameters in the queue is refused at commit: the
    problem names the parameter, an unknown one lists the valid ones; nothing is queued."""
    root, manifest = tiny
    with embedded.client() as c:
        cap = create(c, manifest).json()
        upload_all(c, cap, root)
        url = f"/v1/captures/{cap['id']}/commit"
        fit = {"model": "microfacet", "params": {"roughness_range": [0.9, 0.2]}}
        r = c.post(url, json={"fits": [{"model": "ssf"}, fit]})
        assert refused(r, "fits[1].params.roughness_range", "0 < lo < hi"), r.text
        r = c.post(url, json={"fits": [{"model": "microfacet", "params": {"roughnes": 0.5}}]})
        assert refused(r, "fits[0].params.roughnes", "valid parameters",
                       "roughness_range", "max_iter"), r.text
        r = c.post(url, json={"fits": [{"model": "nope"}]})
        assert refused(r, "fits[0].model", "unknown model", "microfacet"), r.text
        assert c.get(f"/v1/captures/{cap['id']}").json()["state"] == "uploading"
        assert c.get("/v1/jobs", params={"capture_id": cap["id"]}).json()["total"] == 0


def test_commit_schema_is_the_jobs_options(embedded: Deployment) -> None:
    """The OpenAPI document shows the real options: documented fields, ranges, enums."""
    with embedded.client() as c:
        spec = c.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    commit = schemas["CommitOptions"]["properties"]
    assert commit["register"]["$ref"].endswith("/RegistrationOptions")
    assert commit["extract"]["$ref"].endswith("/ExtractOptions")
    assert commit["stages"]["minItems"] == 1
    reg, ext = schemas["RegistrationOptions"], schemas["ExtractOptions"]
    assert reg["additionalProperties"] is False and ext["additionalProperties"] is False
    assert reg["properties"]["atlas_resolution"] | {"description": ""} == {
        "type": "integer", "minimum": 0, "maximum": 16384, "default": 0,  # 0: automatic
        "title": "Atlas Resolution", "description": ""}
    assert reg["properties"]["geometry"]["enum"] == ["auto", "scan", "hull", "poisson", "plane"]
    assert ext["properties"]["saturation"]["exclusiveMinimum"] == 0
    assert all(p.get("description") for m in (reg, ext) for p in m["properties"].values())


def test_archive_skips_a_file_that_a_patch_is_uploading(embedded: Deployment,
                                                        tiny: tuple[Path, dict]) -> None:
    """The archive takes the same per-file lock as PATCH, so two uploads never interleave."""
    import fcntl

    from storage.models import CaptureFile

    root, manifest = tiny
    names = [f["path"] for f in manifest["files"]]
    with embedded.client() as c:
        cap = create(c, manifest).json()
        busy = cap["files"][0]
        part = (Path(embedded.services.settings.upload_dir) / cap["id"] /
                f"{busy['id']}{Path(busy['path']).suffix}")
        part.parent.mkdir(parents=True, exist_ok=True)
        with open(part, "w+b") as held:
            fcntl.flock(held.fileno(), fcntl.LOCK_EX)  # a PATCH of this file is under way
            r = c.post(f"/v1/captures/{cap['id']}/archive", content=_tar(root, names),
                       headers={"content-type": "application/gzip"})
        assert r.status_code == 200, r.text
        body = r.json()
        assert busy["path"] not in body["accepted"] and len(body["accepted"]) == len(names) - 1
        assert {"file": busy["path"], "field": "archive", "reason":
                "another upload of this file is in progress; entry skipped"} in body["problems"]
        with embedded.services.db.session() as s:
            assert s.get(CaptureFile, busy["id"]).state == "pending"


def test_commit_without_fits_queues_the_default_fits(embedded: Deployment,
                                                     tiny: tuple[Path, dict]) -> None:
    """No ``fits``: the rig's default fits after extraction: ``microfacet`` and ``ssf`` on
    every rig, and the compression model ``pca`` where the rig has a dense tensor (a dome,
    not a coaxial scanner); ``"fits": []`` queues none; a validate-only commit queues no
    fit either. (The jobs are cancelled: only the queueing is tested here.)"""
    root, manifest = tiny
    coax = copy.deepcopy(manifest)
    coax["rig"]["kind"] = "coaxial"
    for light in coax["lights"]:
        light["offset"] = [0.0, -0.03, 0.0]
        del light["position"]
    fitted: dict[str, list[str]] = {}
    kinds: dict[str, list[str]] = {}
    with embedded.client() as c:
        for name, m, body in (("dome", manifest, {}), ("coaxial", coax, {}),
                              ("none", manifest, {"fits": []}),
                              ("validate", manifest, VALIDATE_ONLY)):
            cap = create(c, m).json()
            upload_all(c, cap, root)
            r = c.post(f"/v1/captures/{cap['id']}/commit", json=body)
            assert r.status_code == 202, r.text
            jobs = [embedded.job(j) for j in r.json()["jobs"]]
            for j in r.json()["jobs"]:
                c.post(f"/v1/jobs/{j}/cancel")
            kinds[name] = [j["kind"] for j in jobs]
            fitted[name] = [j["params"]["model"] for j in jobs if j["kind"] == "fit"]
            assert all(j["params"]["params"] == {} for j in jobs if j["kind"] == "fit")
    chain = ["validate", "register", "extract"]
    assert kinds == {"dome": chain + ["fit"] * 3, "coaxial": chain + ["fit"] * 2,
                     "none": chain, "validate": ["validate"]}
    assert fitted["dome"] == ["microfacet", "ssf", "pca"]
    assert fitted["coaxial"] == ["microfacet", "ssf"]


def test_a_dense_model_on_a_rig_without_fixed_directions_is_refused(
        embedded: Deployment, tiny: tuple[Path, dict]) -> None:
    """A coaxial rig's light moves with its camera, so extraction writes no dense tensor
    (``RigProfile.fixed_directions``): a dense-tensor fit is a 422 at commit (``fits[i]``)
    and by POST /fits (``model``), before anything is queued; the same request on a dome
    capture passes the check (and meets the missing extraction, 409)."""
    root, manifest = tiny
    coax = copy.deepcopy(manifest)
    coax["rig"]["kind"] = "coaxial"
    for light in coax["lights"]:
        light["offset"] = [0.0, -0.03, 0.0]
        del light["position"]
    with embedded.client() as c:
        cap = create(c, coax).json()
        dome = create(c, manifest).json()
        upload_all(c, cap, root)
        r = c.post(f"/v1/captures/{cap['id']}/commit",
                   json={"fits": [{"model": "ssf"}, {"model": "tucker"}]})
        assert r.status_code == 422, r.text
        [(file, field, reason)] = problems(r)
        assert field == "fits[1]" and "dense tensor" in reason and "coaxial" in reason
        assert c.get(f"/v1/captures/{cap['id']}").json()["state"] == "uploading"
        assert c.get("/v1/jobs", params={"capture_id": cap["id"]}).json()["total"] == 0
        r = c.post(f"/v1/captures/{cap['id']}/fits", json={"model": "pca"})
        assert r.status_code == 422 and problems(r)[0][1] == "model", r.text
        assert c.post(f"/v1/captures/{cap['id']}/fits", json={"model": "ssf"}).status_code == 409
        assert c.post(f"/v1/captures/{dome['id']}/fits", json={"model": "pca"}).status_code == 409
        assert c.post("/v1/captures/nope/fits", json={"model": "pca"}).status_code == 404
