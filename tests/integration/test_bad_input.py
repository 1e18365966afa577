"""Bad input, as a client or an attacker sends it, is a precise 4xx with the documented body
``{detail: str, problems: [{file, field, reason}]}``, on SQLite and on PostgreSQL (issue 12).

The table below is one row per case: method, path, request, the exact status and a
substring of the message (the ``detail`` or a problem's ``reason``). Paths name
``{cap}`` (a capture still uploading), ``{done}`` (a committed one), ``{file}`` (a file id of
``{cap}``), ``{job}`` (a queued job), ``{rig}`` (a stored rig).
"""

from __future__ import annotations

import copy
import json
import threading
import time
import unicodedata
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.conftest import PgDatabases
from tests.integration.conftest import Deployment, _settings_env
from tests.support.captures import VALIDATE_ONLY, sha256, tiny_capture, upload_all

JSON = {"content-type": "application/json"}
TUS = {"Tus-Resumable": "1.0.0", "Content-Type": "application/offset+octet-stream"}
BIG = 100000000000000000000  # 1e20: beyond every integer column
DIGEST = "0" * 64


def _api(env: dict[str, str]) -> Any:
    def make() -> Any:
        from service.app import create_app
        from service.settings import Settings

        fields = {k[len("MATACQ_"):].lower(): v for k, v in env.items()}
        return create_app(Settings(**fields), executor=False)  # type: ignore[arg-type]

    return make


@pytest.fixture(scope="module", params=["sqlite", "postgres"])
def world(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
          ) -> Iterator[dict[str, Any]]:
    """A live API (uvicorn, no executor) on either database with a few records to aim at."""
    root = tmp_path_factory.mktemp(f"bad-{request.param}")
    extra = {}
    if request.param == "postgres":
        pg: PgDatabases = request.getfixturevalue("pg")
        extra["MATACQ_DATABASE_URL"] = pg.get("badinput")
    env = _settings_env(root / "data", **extra)
    dep = Deployment(request.param, env, _api(env))
    dep.start()
    manifest = tiny_capture(root / "cap")
    with dep.client() as c:
        cap = c.post("/v1/captures", json=manifest).json()
        done = c.post("/v1/captures", json={**manifest, "name": "done"}).json()
        upload_all(c, done, root / "cap")
        assert c.post(f"/v1/captures/{done['id']}/commit", json=VALIDATE_ONLY).status_code == 202
        job = c.post("/v1/jobs", json={"kind": "validate"}).json()
        rig = {"id": "dome-bad", "kind": "dome", "sensors": manifest["sensors"],
               "views": manifest["views"], "lights": manifest["lights"]}
        assert c.post("/v1/rigs", json=rig).status_code == 201
        read = c.post("/v1/tokens", json={"scopes": ["read"]}).json()["token"]
    yield {"dep": dep, "manifest": manifest, "root": root / "cap", "read": read,
           "ids": {"cap": cap["id"], "done": done["id"], "file": cap["files"][0]["id"],
                   "job": job["id"], "rig": "dome-bad"}}
    dep.stop()


def manifest_with(change: Any) -> Any:
    """A request body: the tiny manifest after ``change(m)`` (m is a deep copy)."""
    def body(m: dict[str, Any]) -> dict[str, Any]:
        m = copy.deepcopy(m)
        change(m)
        return {"json": m}
    return body


def raw(text: str | bytes) -> dict[str, Any]:
    return {"content": text.encode() if isinstance(text, str) else text, "headers": JSON}


def nested(depth: int) -> str:
    return '{"rig": {"kind": "dome"}, "metadata": {"x": ' + "[" * depth + "]" * depth + "}}"


def _set(path: str, value: Any) -> Any:
    def change(m: dict[str, Any]) -> None:
        node: Any = m
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[int(k)] if k.isdigit() else node[k]
        last = keys[-1]
        node[int(last) if last.isdigit() else last] = value
    return change


def _nfd_duplicate(m: dict[str, Any]) -> None:
    f = dict(m["files"][0])
    m["files"][0]["path"] = unicodedata.normalize("NFC", "images/café.exr")
    f["path"] = unicodedata.normalize("NFD", "images/café.exr")
    m["files"].append(f)


def _folder_clash(m: dict[str, Any]) -> None:
    m["files"].append({"path": m["files"][0]["path"] + "/inner.exr", "size": 1, "sha256": DIGEST})


def _huge_rig_ref(m: dict[str, Any]) -> None:
    m["rig"]["calibration"] = {"id": "dome-bad", "version": 2**31}


# (id, method, path, request (dict or a function of the manifest), status, message part)
CASES: list[tuple[str, str, str, Any, int, str]] = [
    # --- jobs
    ("jobs-offset-2^63", "GET", "/v1/jobs?offset=9223372036854775808", {}, 422,
     "less than or equal to 2147483647"),
    ("jobs-offset-2^31", "GET", "/v1/jobs?offset=2147483648", {}, 422, "less than or equal"),
    ("jobs-offset-negative", "GET", "/v1/jobs?offset=-1", {}, 422, "greater than or equal to 0"),
    ("jobs-offset-text", "GET", "/v1/jobs?offset=ten", {}, 422, "valid integer"),
    ("jobs-limit-0", "GET", "/v1/jobs?limit=0", {}, 422, "greater than or equal to 1"),
    ("jobs-limit-501", "GET", "/v1/jobs?limit=501", {}, 422, "less than or equal to 500"),
    ("jobs-state-bogus", "GET", "/v1/jobs?state=bogus", {}, 422, "query.state"),
    ("jobs-kind-nul", "GET", "/v1/jobs?kind=%00", {}, 422, "NUL"),
    ("jobs-capture-nul", "GET", "/v1/jobs?capture_id=a%00b", {}, 422, "NUL"),
    ("job-id-nul", "GET", "/v1/jobs/%00", {}, 422, "NUL"),
    ("job-unknown", "GET", "/v1/jobs/nope", {}, 404, "no job nope"),
    ("job-events-unknown", "GET", "/v1/jobs/nope/events", {}, 404, "no job nope"),
    ("job-cancel-unknown", "POST", "/v1/jobs/nope/cancel", {}, 404, "no job nope"),
    ("job-retry-queued", "POST", "/v1/jobs/{job}/retry", {}, 409, "only failed or cancelled"),
    ("job-unknown-capture", "POST", "/v1/jobs",
     {"json": {"kind": "validate", "capture_id": "no-such-capture"}}, 422,
     "unknown capture no-such-capture"),
    ("job-unknown-capture-long", "POST", "/v1/jobs",
     {"json": {"kind": "validate", "capture_id": "c" * 300}}, 422, "unknown capture"),
    ("job-unknown-parent", "POST", "/v1/jobs", {"json": {"kind": "validate", "parents": ["p"]}},
     422, "unknown parent job p"),
    ("job-unknown-kind", "POST", "/v1/jobs", {"json": {"kind": "no.such"}}, 422,
     "unknown job kind 'no.such'"),
    ("job-kind-missing", "POST", "/v1/jobs", {"json": {}}, 422, "body.kind"),
    ("job-kind-empty", "POST", "/v1/jobs", {"json": {"kind": ""}}, 422, "at least 1 character"),
    ("job-extra-field", "POST", "/v1/jobs", {"json": {"kind": "validate", "x": 1}}, 422,
     "Extra inputs are not permitted"),
    ("job-params-nan", "POST", "/v1/jobs", raw('{"kind": "validate", "params": {"a": NaN}}'),
     422, "NaN is not a number"),
    ("job-params-infinity", "POST", "/v1/jobs",
     raw('{"kind": "validate", "params": {"a": -Infinity}}'), 422, "-Infinity is not a number"),
    ("job-params-1e400", "POST", "/v1/jobs", raw('{"kind": "validate", "params": {"a": 1e400}}'),
     422, "overflows a double"),
    ("job-params-int-2^63", "POST", "/v1/jobs",
     raw('{"kind": "validate", "params": {"a": 9223372036854775808}}'), 422, "64-bit range"),
    ("job-params-nul-key", "POST", "/v1/jobs", raw('{"kind": "validate", "params": {"\\u0000": 1}}'),
     422, "a key contains a NUL"),
    ("job-kind-surrogate", "POST", "/v1/jobs", raw('{"kind": "\\ud800"}'), 422,
     "lone UTF-16 surrogate"),
    ("job-max-attempts-0", "POST", "/v1/jobs", {"json": {"kind": "validate", "max_attempts": 0}},
     422, "body.max_attempts"),
    ("job-max-attempts-huge", "POST", "/v1/jobs",
     {"json": {"kind": "validate", "max_attempts": BIG}}, 422, "64-bit range"),
    ("job-malformed", "POST", "/v1/jobs", raw("{not json"), 422, "malformed JSON"),
    ("job-not-utf8", "POST", "/v1/jobs", raw(b'{"kind": "\xff"}'), 422, "malformed JSON"),
    ("job-deep", "POST", "/v1/jobs", raw('{"kind": "validate", "params": {"a": '
                                         + "[" * 5000 + "]" * 5000 + "}}"), 422, "nests 5002"),
    ("job-method", "DELETE", "/v1/jobs", {}, 405, "Method Not Allowed"),
    ("no-route", "GET", "/v1/nothing-here", {}, 404, "Not Found"),
    # --- captures and manifests
    ("capture-unknown", "GET", "/v1/captures/nope", {}, 404, "no capture nope"),
    ("capture-nul", "GET", "/v1/captures/a%00", {}, 422, "NUL"),
    ("capture-delete-unknown", "DELETE", "/v1/captures/nope", {}, 404, "no capture nope"),
    ("capture-manifest-unknown", "GET", "/v1/captures/nope/manifest", {}, 404, "no capture"),
    ("captures-offset-huge", "GET", "/v1/captures?offset=100000000000000000000", {}, 422,
     "less than or equal"),
    ("captures-state-nul", "GET", "/v1/captures?state=%00", {}, 422, "NUL"),
    ("manifest-deep", "POST", "/v1/captures", raw(nested(100000)), 422,
     "nests 100002 levels deep; the limit is 64"),
    ("manifest-65-deep", "POST", "/v1/captures", raw(nested(63)), 422, "the limit is 64"),
    ("manifest-nan", "POST", "/v1/captures", raw('{"rig": {"kind": "dome"}, "x": NaN}'), 422,
     "NaN is not a number"),
    ("manifest-infinity", "POST", "/v1/captures",
     raw('{"rig": {"kind": "dome"}, "x": Infinity}'), 422, "Infinity is not a number"),
    ("manifest-size-2^63", "POST", "/v1/captures",
     raw('{"files": [{"path": "a.exr", "size": 9223372036854775808, "sha256": "x"}]}'), 422,
     "64-bit range"),
    ("manifest-digits", "POST", "/v1/captures", raw('{"x": ' + "9" * 5000 + "}"), 422,
     "64-bit range"),
    ("manifest-path-nul", "POST", "/v1/captures",
     manifest_with(_set("files.0.path", "images/a\u0000.exr")), 422, "NUL"),
    ("manifest-name-surrogate", "POST", "/v1/captures",
     raw('{"name": "\\udfff", "rig": {"kind": "dome"}}'), 422, "lone UTF-16 surrogate"),
    ("manifest-metadata-nul", "POST", "/v1/captures",
     manifest_with(_set("metadata", {"note": "a\u0000b"})), 422, "metadata.note"),
    ("manifest-name-too-long", "POST", "/v1/captures", manifest_with(_set("name", "n" * 201)),
     422, "at most 200 characters"),
    ("manifest-rig-version-2^31", "POST", "/v1/captures", manifest_with(_huge_rig_ref), 422,
     "less than or equal to 2147483647"),
    ("manifest-nfc-nfd-duplicate", "POST", "/v1/captures", manifest_with(_nfd_duplicate), 422,
     "duplicate file path"),
    ("manifest-file-is-folder", "POST", "/v1/captures", manifest_with(_folder_clash), 422,
     "path is also used as a folder"),
    ("manifest-not-object", "POST", "/v1/captures", raw("[1, 2]"), 422,
     "manifest must be a JSON object"),
    ("manifest-malformed", "POST", "/v1/captures", raw('{"rig": '), 422, "malformed JSON at line 1"),
    ("manifest-text-plain", "POST", "/v1/captures",
     {"content": b"{}", "headers": {"content-type": "text/plain"}}, 415, "application/json"),
    ("manifest-file-too-big", "POST", "/v1/captures",
     manifest_with(_set("files.0.size", 2**62)), 413, "over the limit"),
    # --- commit
    ("commit-unknown", "POST", "/v1/captures/nope/commit", {}, 404, "no capture nope"),
    ("commit-missing-files", "POST", "/v1/captures/{cap}/commit", {"json": VALIDATE_ONLY}, 422,
     "nothing was committed"),
    ("commit-bad-stages", "POST", "/v1/captures/{cap}/commit", {"json": {"stages": ["register"]}},
     422, "prefix of"),
    ("commit-extra-option", "POST", "/v1/captures/{cap}/commit", {"json": {"bogus": 1}}, 422,
     "Extra inputs are not permitted"),
    ("commit-nan-option", "POST", "/v1/captures/{cap}/commit",
     raw('{"register": {"atlas_resolution": NaN}}'), 422, "NaN"),
    ("commit-twice", "POST", "/v1/captures/{done}/commit", {"json": VALIDATE_ONLY}, 409,
     "already committed"),
    # --- tus uploads and archives
    ("tus-head-1e20", "HEAD", "/v1/captures/{cap}/files/100000000000000000000", {}, 422, ""),
    ("tus-head-0", "HEAD", "/v1/captures/{cap}/files/0", {}, 422, ""),
    ("tus-head-unknown", "HEAD", "/v1/captures/{cap}/files/2147483647", {}, 404, ""),
    ("tus-options-1e20", "OPTIONS", "/v1/captures/{cap}/files/100000000000000000000", {}, 422,
     "less than or equal to 2147483647"),
    ("tus-patch-1e20", "PATCH", "/v1/captures/{cap}/files/100000000000000000000",
     {"content": b"x", "headers": {**TUS, "Upload-Offset": "0"}}, 422, "path.file_id"),
    ("tus-patch-text-id", "PATCH", "/v1/captures/{cap}/files/abc",
     {"content": b"x", "headers": {**TUS, "Upload-Offset": "0"}}, 422, "valid integer"),
    ("tus-patch-unknown-file", "PATCH", "/v1/captures/{cap}/files/2147483647",
     {"content": b"x", "headers": {**TUS, "Upload-Offset": "0"}}, 404, "has no file 2147483647"),
    ("tus-patch-wrong-capture", "PATCH", "/v1/captures/nope/files/{file}",
     {"content": b"x", "headers": {**TUS, "Upload-Offset": "0"}}, 404, "capture nope has no file"),
    ("tus-patch-content-type", "PATCH", "/v1/captures/{cap}/files/{file}",
     {"content": b"x", "headers": {**TUS, "Content-Type": "text/plain", "Upload-Offset": "0"}},
     415, "application/offset+octet-stream"),
    ("tus-patch-no-offset", "PATCH", "/v1/captures/{cap}/files/{file}",
     {"content": b"x", "headers": TUS}, 400, "Upload-Offset header"),
    ("tus-patch-offset-text", "PATCH", "/v1/captures/{cap}/files/{file}",
     {"content": b"x", "headers": {**TUS, "Upload-Offset": "zero"}}, 400, "Upload-Offset header"),
    ("tus-patch-wrong-offset", "PATCH", "/v1/captures/{cap}/files/{file}",
     {"content": b"x", "headers": {**TUS, "Upload-Offset": "7"}}, 409,
     "does not match the server's offset 0"),
    ("tus-patch-huge-offset", "PATCH", "/v1/captures/{cap}/files/{file}",
     {"content": b"x", "headers": {**TUS, "Upload-Offset": str(BIG)}}, 413, "more than the declared"),
    ("tus-patch-version", "PATCH", "/v1/captures/{cap}/files/{file}",
     {"content": b"x", "headers": {**TUS, "Tus-Resumable": "0.2", "Upload-Offset": "0"}}, 412,
     "unsupported Tus-Resumable"),
    ("tus-patch-checksum-syntax", "PATCH", "/v1/captures/{cap}/files/{file}",
     {"content": b"x", "headers": {**TUS, "Upload-Offset": "0", "Upload-Checksum": "sha256"}},
     400, "Upload-Checksum must be"),
    ("tus-patch-checksum-algo", "PATCH", "/v1/captures/{cap}/files/{file}",
     {"content": b"x", "headers": {**TUS, "Upload-Offset": "0", "Upload-Checksum": "crc32 AAAA"}},
     400, "unsupported checksum algorithm 'crc32'"),
    ("tus-patch-checksum-mismatch", "PATCH", "/v1/captures/{cap}/files/{file}",
     {"content": b"x", "headers": {**TUS, "Upload-Offset": "0",
                                   "Upload-Checksum": "sha256 " + "A" * 43 + "="}},
     460, "does not match Upload-Checksum"),
    ("tus-patch-committed", "PATCH", "/v1/captures/{done}/files/2147483647",
     {"content": b"x", "headers": {**TUS, "Upload-Offset": "0"}}, 404, "has no file"),
    ("archive-unknown-capture", "POST", "/v1/captures/nope/archive",
     {"content": b"x", "headers": {"content-type": "application/x-tar"}}, 404, "no capture nope"),
    ("archive-content-type", "POST", "/v1/captures/{cap}/archive",
     {"content": b"x", "headers": {"content-type": "text/plain"}}, 415,
     "archive Content-Type must be one of"),
    # --- tokens
    ("token-name-nul", "POST", "/v1/tokens", {"json": {"scopes": ["read"], "name": "a\u0000b"}},
     422, "body.name"),
    ("token-name-surrogate", "POST", "/v1/tokens",
     raw('{"scopes": ["read"], "name": "\\ud800x"}'), 422, "lone UTF-16 surrogate"),
    ("token-name-too-long", "POST", "/v1/tokens", {"json": {"scopes": ["read"], "name": "n" * 201}},
     422, "at most 200 characters"),
    ("token-no-scopes", "POST", "/v1/tokens", {"json": {"scopes": []}}, 422, "at least 1 item"),
    ("token-bad-scope", "POST", "/v1/tokens", {"json": {"scopes": ["root"]}}, 422,
     "Input should be 'read', 'upload' or 'admin'"),
    ("token-revoke-unknown", "DELETE", "/v1/tokens/nope", {}, 404, "no token nope"),
    ("token-revoke-nul", "DELETE", "/v1/tokens/%00", {}, 422, "NUL"),
    ("token-none", "GET", "/v1/tokens", {"token": None}, 401, "missing bearer token"),
    ("token-wrong", "GET", "/v1/tokens", {"token": "mtq_wrong"}, 401, "invalid or revoked token"),
    ("token-read-scope", "GET", "/v1/tokens", {"token": "read"}, 403, "needs the 'admin' scope"),
    # --- rigs
    ("rig-version-1e20", "GET", "/v1/rigs/{rig}/versions/100000000000000000000", {}, 422,
     "less than or equal to 2147483647"),
    ("rig-version-2^31", "GET", "/v1/rigs/{rig}/versions/2147483648", {}, 422,
     "less than or equal to 2147483647"),
    ("rig-version-0", "GET", "/v1/rigs/{rig}/versions/0", {}, 422, "greater than or equal to 1"),
    ("rig-version-text", "GET", "/v1/rigs/{rig}/versions/latest", {}, 422, "valid integer"),
    ("rig-version-missing", "GET", "/v1/rigs/{rig}/versions/2147483647", {}, 404,
     "no rig dome-bad version 2147483647"),
    ("rig-unknown", "GET", "/v1/rigs/nope", {}, 404, "no rig nope"),
    ("rig-nul", "GET", "/v1/rigs/a%00b", {}, 422, "NUL"),
    ("rig-post-version-2^31", "POST", "/v1/rigs",
     {"json": {"id": "r2", "kind": "dome", "version": 2**31}}, 422, "less than or equal"),
    ("rig-post-nan", "POST", "/v1/rigs", raw('{"id": "r", "kind": "dome", "x": NaN}'), 422, "NaN"),
    ("rig-post-deep", "POST", "/v1/rigs", raw("[" * 100000), 422, "the limit is 64"),
    ("rig-post-id-nul", "POST", "/v1/rigs", {"json": {"id": "r\u0000", "kind": "dome"}}, 422,
     "NUL"),
    ("rig-post-kind", "POST", "/v1/rigs", {"json": {"id": "r", "kind": "cube"}}, 422, "kind"),
    ("rig-post-text", "POST", "/v1/rigs", {"content": b"{}", "headers": {"content-type": "text/plain"}},
     415, "application/json"),
    # --- materials, shares, pipeline
    ("material-unknown", "GET", "/v1/materials/nope", {}, 404, "no material nope"),
    ("material-package-unknown", "GET", "/v1/materials/nope/package", {}, 404, "no material"),
    ("materials-offset-huge", "GET", "/v1/materials?offset=9223372036854775808", {}, 422,
     "less than or equal"),
    ("materials-limit-text", "GET", "/v1/materials?limit=x", {}, 422, "valid integer"),
    ("shares-of-a-job", "GET", "/v1/materials/{job}/shares", {}, 404, "no material"),
    ("shares-of-nothing", "GET", "/v1/materials/nope/shares", {}, 404, "no material nope"),
    ("share-create-unknown", "POST", "/v1/materials/nope/shares", {}, 404, "no material nope"),
    ("share-create-of-a-job", "POST", "/v1/materials/{job}/shares", {}, 404, "no material"),
    ("share-revoke-of-a-job", "DELETE", "/v1/materials/{job}/shares/s", {}, 404, "no share s"),
    ("share-revoke-unknown", "DELETE", "/v1/materials/nope/shares/s", {}, 404, "no share s"),
    ("shared-unknown", "GET", "/v1/shared/not-a-secret", {"token": None}, 404,
     "no such shared material"),
    ("shared-nul", "GET", "/v1/shared/%00", {"token": None}, 422, "NUL"),
    ("shared-export-unknown", "GET", "/v1/shared/not-a-secret/export/npz", {"token": None}, 404,
     "no such shared material"),
    ("shared-export-format", "GET", "/v1/shared/not-a-secret/export/obj", {"token": None}, 422,
     "glb"),
    ("reconstruction-unknown", "GET", "/v1/captures/nope/reconstruction", {}, 404, "no capture"),
    ("reconstruction-not-yet", "GET", "/v1/captures/{cap}/reconstruction", {}, 404,
     "has no register job"),
    ("samples-not-yet", "GET", "/v1/captures/{done}/samples", {}, 404, "has no extract job"),
    ("fit-unknown-model", "POST", "/v1/captures/{done}/fits", {"json": {"model": "nope"}}, 422,
     "unknown model"),
    ("fit-no-extraction", "POST", "/v1/captures/{done}/fits", {"json": {"model": "ssf"}}, 409,
     "has no extraction"),
    ("artifact-unknown", "GET", "/v1/jobs/{job}/artifacts/x.ply", {}, 404,
     "has no downloadable output"),
]


def test_the_table_is_large_enough() -> None:
    assert len(CASES) >= 60
    assert len({c[0] for c in CASES}) == len(CASES)


def test_every_refusal_in_the_table_is_documented_for_its_operation() -> None:
    """The OpenAPI lists, for each operation, every status this table expects of it (with
    the one error body: tests/unit/service/test_error_contract.py)."""
    import re

    from service.app import openapi_schema

    spec = openapi_schema()
    templates = sorted(spec["paths"], key=lambda p: p.count("{"))  # literal segments first
    undocumented = []
    for cid, method, path, _req, status, _part in CASES:
        url = path.split("?")[0].replace("{", "").replace("}", "")
        op = next((spec["paths"][t].get(method.lower()) for t in templates
                   if re.fullmatch(re.sub(r"\{[^}]+\}", "[^/]+", t), url)), None)
        if op is None:
            assert cid in ("no-route", "job-method"), cid  # no such operation, by design
            continue
        if str(status) not in op["responses"]:
            undocumented.append((cid, method, path, status))
    assert undocumented == []


def check_body(r: httpx.Response) -> str:
    """The documented error body; returns its text (detail and reasons) to search."""
    body = r.json()
    assert set(body) == {"detail", "problems"}, body
    assert isinstance(body["detail"], str) and body["detail"]
    for p in body["problems"]:
        assert set(p) == {"file", "field", "reason"}, p
        assert isinstance(p["field"], str) and isinstance(p["reason"], str)
    return " | ".join([body["detail"], *(p["reason"] for p in body["problems"]),
                       *(p["field"] for p in body["problems"])])


@pytest.mark.parametrize(("method", "path", "req", "status", "part"),
                         [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input(world: dict[str, Any], method: str, path: str, req: Any, status: int,
                   part: str) -> None:
    dep: Deployment = world["dep"]
    kw = req(world["manifest"]) if callable(req) else dict(req)
    token = kw.pop("token", "admin")
    token = {"admin": "test-admin-secret", "read": world["read"]}.get(token, token)
    with dep.client(token=token) as c:
        r = c.request(method, path.format(**world["ids"]), **kw)
    assert r.status_code == status, r.text
    if method == "HEAD":
        return  # no body, by definition
    assert part in check_body(r), r.text


def test_nfc_and_nfd_names_are_one_file(world: dict[str, Any]) -> None:
    """An image named in NFD refers to the file declared in NFC (and is stored in NFC)."""
    m = copy.deepcopy(world["manifest"])
    nfc = unicodedata.normalize("NFC", "images/café.exr")
    old = m["files"][0]["path"]
    m["files"][0]["path"] = nfc
    for im in m["images"]:
        if im["file"] == old:
            im["file"] = unicodedata.normalize("NFD", nfc)
    with world["dep"].client() as c:
        r = c.post("/v1/captures", json=m)
        assert r.status_code == 201, r.text
        assert nfc in [f["path"] for f in r.json()["files"]]


def test_an_nfd_archive_entry_uploads_the_nfc_file(world: dict[str, Any]) -> None:
    """macOS tar writes NFD names: the entry still fills the file declared in NFC."""
    import io
    import tarfile

    root: Path = world["root"]
    data = b"caf\xc3\xa9 bytes"
    (root / "notes").mkdir(exist_ok=True)
    (root / "notes" / "cafe.txt").write_bytes(data)
    m = copy.deepcopy(world["manifest"])
    m["name"] = "nfd archive"
    nfc = unicodedata.normalize("NFC", "notes/café.txt")
    m["files"].append({"path": nfc, "size": len(data), "sha256": sha256(root / "notes/cafe.txt")})
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        info = tarfile.TarInfo(unicodedata.normalize("NFD", nfc))
        info.size = len(data)
        tf.addfile(info, io.BytesIO(data))
    with world["dep"].client() as c:
        cap = c.post("/v1/captures", json=m).json()
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=buf.getvalue(),
                   headers={"content-type": "application/x-tar"})
        assert r.status_code == 200, r.text
        assert r.json()["accepted"] == [nfc], r.text
        files = c.get(f"/v1/captures/{cap['id']}").json()["files"]
        assert next(f for f in files if f["path"] == nfc)["state"] == "complete"


@pytest.mark.parametrize("sent", ["whole", "half"])
def test_capture_deleted_during_a_patch_is_404(world: dict[str, Any], sent: str) -> None:
    """The PATCH that was streaming when its capture was deleted answers 404, not 500, and
    not 204 either when it sent only part of the file."""
    dep: Deployment = world["dep"]
    root: Path = world["root"]
    m = copy.deepcopy(world["manifest"])
    m["name"] = f"doomed {sent}"
    big = root / "images" / "doomed.bin"
    big.write_bytes(bytes(range(256)) * 4096)  # 1 MiB
    m["files"].append({"path": "images/doomed.bin", "size": big.stat().st_size,
                       "sha256": sha256(big)})
    with dep.client() as c:
        cap = c.post("/v1/captures", json=m).json()
        f = next(x for x in cap["files"] if x["path"] == "images/doomed.bin")
        data = big.read_bytes()
        if sent == "half":
            data = data[: len(data) // 2]
        started, deleted = threading.Event(), threading.Event()

        def body() -> Iterator[bytes]:
            for i in range(0, len(data), 1 << 16):
                yield data[i:i + (1 << 16)]
                if i == 0:
                    started.set()
                    assert deleted.wait(30)

        def delete() -> int:
            assert started.wait(30)
            time.sleep(0.3)  # the PATCH holds its part file now
            with dep.client() as c2:
                code = c2.delete(f"/v1/captures/{cap['id']}").status_code
            deleted.set()
            return code

        with ThreadPoolExecutor(1) as pool:
            fut = pool.submit(delete)
            r = c.patch(f["upload_url"], content=body(), headers={**TUS, "Upload-Offset": "0"})
            assert fut.result() == 204
    assert r.status_code == 404, r.text
    assert f"has no file {f['id']}" in check_body(r)


def test_a_capture_deleted_while_its_job_is_created_is_422(world: dict[str, Any]) -> None:
    """The capture passes the job's existence check, then is deleted (committed by another
    connection) just before the job row is flushed: the foreign key refuses the row, and
    the answer is the same 422 as for a capture that never existed, not a 500."""
    from sqlalchemy import event, text
    from sqlalchemy.orm import Session

    from storage.models import Job

    dep: Deployment = world["dep"]
    with dep.client() as c:
        cap = c.post("/v1/captures", json={**world["manifest"], "name": "raced"}).json()
        fired = []

        def delete_first(session: Session, _ctx: Any, _objs: Any) -> None:
            if not fired and any(isinstance(o, Job) and o.capture_id == cap["id"]
                                 for o in session.new):
                fired.append(1)
                with dep.services.db.engine.begin() as conn:
                    conn.execute(text("DELETE FROM captures WHERE id = :i"), {"i": cap["id"]})

        event.listen(Session, "before_flush", delete_first)
        try:
            r = c.post("/v1/jobs", json={"kind": "validate", "capture_id": cap["id"]})
        finally:
            event.remove(Session, "before_flush", delete_first)
    assert fired
    assert r.status_code == 422, r.text
    assert f"unknown capture {cap['id']}" in check_body(r)


def test_a_capture_deleted_while_its_fit_is_queued_is_404(world: dict[str, Any]) -> None:
    """The same race on ``POST /v1/captures/{id}/fits``: the capture and its extraction
    pass the lookup, the capture is deleted before the fit's row is flushed: 404."""
    from sqlalchemy import event, text
    from sqlalchemy.orm import Session

    from storage import jobs as jobrepo
    from storage.models import Job

    dep: Deployment = world["dep"]
    with dep.client() as c:
        cap = c.post("/v1/captures", json={**world["manifest"], "name": "raced fit"}).json()
        with dep.services.db.session() as s:  # an extraction that is done, in one transaction
            jobrepo.create_job(s, "extract", capture_id=cap["id"]).state = "succeeded"
        fired = []

        def delete_first(session: Session, _ctx: Any, _objs: Any) -> None:
            if not fired and any(isinstance(o, Job) and o.kind == "fit"
                                 and o.capture_id == cap["id"] for o in session.new):
                fired.append(1)
                with dep.services.db.engine.begin() as conn:
                    conn.execute(text("DELETE FROM captures WHERE id = :i"), {"i": cap["id"]})

        event.listen(Session, "before_flush", delete_first)
        try:
            r = c.post(f"/v1/captures/{cap['id']}/fits", json={"model": "microfacet"})
        finally:
            event.remove(Session, "before_flush", delete_first)
    assert fired
    assert r.status_code == 404, r.text
    assert f"no capture {cap['id']}" in check_body(r)


def test_healthz_stays_fast_while_big_manifests_are_checked(world: dict[str, Any]) -> None:
    """More big manifests at once than the default thread pool has threads: /healthz
    still answers at once (heavy request work has its own bounded pool)."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from manifest import big_manifest  # type: ignore[import-not-found]

    dep: Deployment = world["dep"]
    body = json.dumps(big_manifest(1500)).encode()

    def post() -> int:
        with dep.client(timeout=300) as c:
            return c.post("/v1/captures", content=body, headers=JSON).status_code

    with ThreadPoolExecutor(8) as pool:
        futs = [pool.submit(post) for _ in range(8)]
        time.sleep(1.0)
        slowest = 0.0
        with dep.client(token=None) as c:
            while not all(f.done() for f in futs):
                t = time.monotonic()
                c.get("/healthz")
                slowest = max(slowest, time.monotonic() - t)
                time.sleep(0.2)
        assert [f.result() for f in futs] == [201] * 8
    assert slowest < 2.0, f"/healthz took {slowest:.1f} s while manifests were checked"
