"""Every endpoint of the foundation through the real ASGI app (uvicorn on loopback)."""

from __future__ import annotations

import pytest

from storage import tokens as tokrepo
from storage.db import Database
from tests.integration.conftest import Deployment


@pytest.fixture(scope="module")
def tokens(embedded: Deployment) -> dict[str, str]:
    db = Database(embedded.services.settings.db_url)
    out = {}
    with db.session() as s:
        for scope in ("read", "upload"):
            out[scope] = tokrepo.create_token(s, [scope], f"test {scope}")[1]
        tok, secret = tokrepo.create_token(s, ["admin"], "revoked")
        tokrepo.revoke(s, tok.id)
        out["revoked"] = secret
    return out


def test_healthz_reports_each_component(embedded: Deployment) -> None:
    with embedded.client(token=None) as c:
        r = c.get("/healthz")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok"
    assert {k: v["status"] for k, v in body["checks"].items()} == {
        "database": "ok", "storage": "ok", "executor": "ok", "disk": "ok"}
    assert "2 worker(s)" in body["checks"]["executor"]["detail"]
    assert body["checks"]["disk"]["free_bytes"] > 0


@pytest.mark.parametrize(
    ("method", "path"),
    [("GET", "/v1/jobs"), ("GET", "/v1/jobs/x"), ("POST", "/v1/jobs"), ("POST", "/v1/jobs/x/cancel"),
     ("POST", "/v1/jobs/x/retry"), ("GET", "/v1/jobs/events"), ("GET", "/v1/jobs/x/events")],
)
def test_every_job_endpoint_needs_a_token(embedded: Deployment, method: str, path: str,
                                          tokens: dict[str, str]) -> None:
    with embedded.client(token=None) as c:
        r = c.request(method, path)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    with embedded.client(token="mtq_wrong") as c:
        assert c.request(method, path).status_code == 401
    with embedded.client(token=tokens["revoked"]) as c:
        assert c.request(method, path).json()["detail"] == "invalid or revoked token"


def test_scopes(embedded: Deployment, tokens: dict[str, str]) -> None:
    with embedded.client(token=tokens["read"]) as c:
        assert c.get("/v1/jobs").status_code == 200
        r = c.post("/v1/jobs", json={"kind": "test.sleep"})
        assert r.status_code == 403 and "'admin' scope" in r.json()["detail"]
        assert c.post("/v1/jobs/x/cancel").status_code == 403
    with embedded.client(token=tokens["upload"]) as c:
        assert c.post("/v1/jobs", json={"kind": "test.sleep"}).status_code == 403
        assert c.post("/v1/jobs/nope/cancel").status_code == 404


def test_create_get_list_filter_paginate(embedded: Deployment) -> None:
    ids = [embedded.submit("test.sleep", params={"steps": 1, "delay": 0})["id"] for _ in range(3)]
    with embedded.client() as c:
        r = c.get(f"/v1/jobs/{ids[0]}")
        assert r.status_code == 200 and r.json()["kind"] == "test.sleep"
        assert c.get("/v1/jobs/does-not-exist").status_code == 404
        page = c.get("/v1/jobs", params={"kind": "test.sleep", "limit": 2}).json()
        assert len(page["items"]) == 2 and page["total"] >= 3 and page["next_offset"] == 2
        page2 = c.get("/v1/jobs", params={"kind": "test.sleep", "limit": 2, "offset": 2}).json()
        assert not {j["id"] for j in page["items"]} & {j["id"] for j in page2["items"]}
        assert c.get("/v1/jobs", params={"state": "bogus"}).status_code == 422
        assert c.get("/v1/jobs", params={"limit": 0}).status_code == 422
    for jid in ids:
        embedded.wait_state(jid, {"succeeded"})
    with embedded.client() as c:
        done = c.get("/v1/jobs", params={"state": "succeeded", "kind": "test.sleep"}).json()
        assert set(ids) <= {j["id"] for j in done["items"]}


def test_create_rejects_unknown_kind_parent_and_fields(embedded: Deployment) -> None:
    with embedded.client() as c:
        r = c.post("/v1/jobs", json={"kind": "no.such.kind"})
        assert r.status_code == 422 and "unknown job kind" in r.json()["detail"]
        r = c.post("/v1/jobs", json={"kind": "test.sleep", "parents": ["missing"]})
        assert r.status_code == 422 and "missing" in r.json()["detail"]
        assert c.post("/v1/jobs", json={"kind": "test.sleep", "bogus": 1}).status_code == 422
        assert c.post("/v1/jobs", content=b"{not json",
                      headers={"content-type": "application/json"}).status_code == 422


def test_cancel_and_retry_conflicts(embedded: Deployment) -> None:
    job = embedded.submit("test.sleep", params={"steps": 1, "delay": 0})
    embedded.wait_state(job["id"], {"succeeded"})
    with embedded.client() as c:
        r = c.post(f"/v1/jobs/{job['id']}/cancel")
        assert r.status_code == 409 and "already succeeded" in r.json()["detail"]
        r = c.post(f"/v1/jobs/{job['id']}/retry")
        assert r.status_code == 409 and "only failed or cancelled" in r.json()["detail"]
        assert c.post("/v1/jobs/nope/retry").status_code == 404
        assert c.get("/v1/jobs/nope/events").status_code == 404


def test_openapi_documents_every_route_with_examples(embedded: Deployment) -> None:
    with embedded.client(token=None) as c:
        spec = c.get("/openapi.json").json()
    paths = spec["paths"]
    for p in ["/healthz", "/v1/jobs", "/v1/jobs/{job_id}", "/v1/jobs/{job_id}/cancel",
              "/v1/jobs/{job_id}/retry", "/v1/jobs/events", "/v1/jobs/{job_id}/events"]:
        assert p in paths, p
        for op in paths[p].values():
            assert op.get("summary"), (p, op)
    schemas = spec["components"]["schemas"]
    assert schemas["JobPublic"]["examples"] and schemas["HealthPublic"]["examples"]
    assert "HTTPBearer" in spec["components"]["securitySchemes"]


PUBLIC = {"/healthz", "/v1/schemas/capture", "/v1/schemas/rig", "/v1/shared/{secret}",
          "/v1/shared/{secret}/package", "/v1/shared/{secret}/export/{format}",
          "/v1/shared/{secret}/mesh.ply",
          "/v1/shared/{secret}/texels", "/v1/shared/{secret}/shots",
          "/v1/shared/{secret}/shots/{shot_id}/photo", "/v1/shared/{secret}/texels/{texel}/samples",
          "/v1/captures/{capture_id}/files/{file_id}:OPTIONS"}


def _operations(spec: dict) -> list[tuple[str, str, dict]]:  # type: ignore[type-arg]
    return [(path, method.upper(), op) for path, ops in spec["paths"].items()
            for method, op in ops.items()]


def test_every_operation_declares_its_scope(embedded: Deployment) -> None:
    with embedded.client(token=None) as c:
        spec = c.get("/openapi.json").json()
    for path, method, op in _operations(spec):
        scope = op.get("x-matacq-scope")
        assert scope in ("public", "read", "upload", "admin"), (path, method)
        public = path in PUBLIC or f"{path}:{method}" in PUBLIC
        assert (scope == "public") == public, (path, method, scope)


def test_every_non_public_operation_answers_401_without_a_token(embedded: Deployment) -> None:
    with embedded.client(token=None) as c:
        spec = c.get("/openapi.json").json()
        for path, method, op in _operations(spec):
            if op["x-matacq-scope"] == "public":
                continue
            url = path.replace("{", "").replace("}", "")  # any id: auth comes first
            r = c.request(method, url)
            assert r.status_code == 401, (method, path, r.status_code)
