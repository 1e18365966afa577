"""Checks that keep issue 12 fixed: every error is documented in one shape, every
integer parameter is bounded, and every route parses JSON with the input limits."""

from __future__ import annotations

import json
from typing import Any

import pytest
from fastapi.routing import APIRoute

from service.app import create_app, openapi_schema
from service.deps import INT64_MAX
from service.inputs import StrictRoute
from service.settings import Settings

PROBLEMS_REF = "#/components/schemas/ProblemsPublic"


@pytest.fixture(scope="module")
def spec() -> dict[str, Any]:
    return openapi_schema()


def operations(spec: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [(path, method, op) for path, item in spec["paths"].items()
            for method, op in item.items() if isinstance(op, dict) and "responses" in op]


def test_every_error_answer_is_documented_as_problems_public(spec: dict[str, Any]) -> None:
    assert "HTTPValidationError" not in json.dumps(spec)
    assert set(spec["components"]["schemas"]["ProblemsPublic"]["properties"]) == {
        "detail", "problems"}
    for path, method, op in operations(spec):
        for code, resp in op["responses"].items():
            if code[0] in "45" and method != "head":
                ref = resp["content"]["application/json"]["schema"]["$ref"]
                if (path, code) == ("/healthz", "503"):  # the readiness report itself
                    assert ref.endswith("/HealthPublic")
                    continue
                assert ref == PROBLEMS_REF, (method, path, code)


def test_401_and_403_are_documented_where_a_token_is_needed(spec: dict[str, Any]) -> None:
    scoped = 0
    for path, method, op in operations(spec):
        if op["x-matacq-scope"] != "public":
            scoped += 1
            assert {"401", "403"} <= set(op["responses"]), (method, path)
        if op.get("parameters") or op.get("requestBody"):
            assert "422" in op["responses"], (method, path)
    assert scoped > 30


def test_every_integer_parameter_is_bounded(spec: dict[str, Any]) -> None:
    seen = 0
    for path, method, op in operations(spec):
        for p in op.get("parameters", []):
            sch = p.get("schema", {})
            types = [sch.get("type")] + [a.get("type") for a in sch.get("anyOf", [])]
            if "integer" in types and p["in"] in ("path", "query"):
                seen += 1
                assert sch.get("maximum", INT64_MAX + 1) <= INT64_MAX, (method, path, p["name"])
                if p["in"] == "path":
                    assert sch["maximum"] <= 2**31 - 1, (method, path, p["name"])
    assert seen >= 8


def test_every_route_parses_json_with_the_input_limits() -> None:
    app = create_app(Settings(), executor=False)
    routes = [r for router in app.state.routers for r in router.routes if isinstance(r, APIRoute)]
    assert len(routes) > 30 and all(isinstance(r, StrictRoute) for r in routes), [
        r.path for r in routes if not isinstance(r, StrictRoute)]


def test_writes_document_the_storage_answers(spec: dict[str, Any]) -> None:
    writes = [(p, m, op) for p, m, op in operations(spec) if m in ("post", "put", "patch", "delete")]
    assert len(writes) > 10
    for path, method, op in writes:
        assert {"503", "507"} <= set(op["responses"]), (method, path)


def test_storage_refusals_map_to_507_and_503(tmp_path: Any) -> None:
    """Real errors of the real components: SQLite's read-only database, and OSErrors as
    the kernel raises them (the full-disk path runs on a real tmpfs in
    tests/integration/test_disk.py)."""
    import errno
    import os

    from sqlalchemy import create_engine, text
    from sqlalchemy.exc import OperationalError

    from service.errors import storage_problem

    db = tmp_path / "ro.db"
    with create_engine(f"sqlite:///{db}").begin() as c:
        c.execute(text("CREATE TABLE t (x INTEGER)"))
    ro = create_engine(f"sqlite:///file:{db}?mode=ro&uri=true")
    with pytest.raises(OperationalError) as caught, ro.begin() as c:
        c.execute(text("INSERT INTO t VALUES (1)"))
    ro.dispose()
    assert storage_problem(caught.value) == (
        503, "storage unavailable: the database is read-only; reads keep working")
    full = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/data/blobs/tmp/w-1.part")
    assert storage_problem(RuntimeError("wrapped")) is None
    try:
        try:
            raise full
        except OSError as inner:
            raise RuntimeError("while storing") from inner
    except RuntimeError as outer:
        assert storage_problem(outer) == (
            507, "storage unavailable: no space left on the data file system "
            "(/data/blobs/tmp/w-1.part); reads keep working")
    assert storage_problem(FileNotFoundError(errno.ENOENT, "gone")) is None


@pytest.mark.postgres
def test_postgres_read_only_transaction_is_503(pg_url: str) -> None:
    from sqlalchemy import text
    from sqlalchemy.exc import DBAPIError

    from service.errors import storage_problem
    from storage.db import get_engine

    with pytest.raises(DBAPIError) as caught, get_engine(pg_url).begin() as c:
        c.execute(text("SET TRANSACTION READ ONLY"))
        c.execute(text("CREATE TABLE gc_probe (x integer)"))
    assert storage_problem(caught.value) == (
        503, "storage unavailable: the database is read-only; reads keep working")
