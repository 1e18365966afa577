"""A property-based fuzzer (schemathesis) against the live service on PostgreSQL (where
NUL bytes and integer ranges bite first), each generated request sent with the admin
token and with none: no answer may be a 5xx or break the documented schema (issue 12).

Bounded: a few examples per operation (``MATACQ_FUZZ_EXAMPLES``, default 5), no shrinking
deadline; the whole test stays well under three minutes on a loaded 2-core machine.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance

from service.app import openapi_schema
from tests.conftest import PgDatabases
from tests.integration.conftest import ADMIN, Deployment, _settings_env
from tests.integration.test_bad_input import _api

EXAMPLES = int(os.environ.get("MATACQ_FUZZ_EXAMPLES", "5"))
# /healthz takes no input (and answers 503 here: this deployment runs no executor)
schema = schemathesis.openapi.from_dict(openapi_schema()).exclude(path="/healthz")
SSE = ("/v1/jobs/events", "/v1/jobs/{job_id}/events")  # streams: only their refusals are fuzzed
CHECKS = [not_a_server_error, response_schema_conformance]
counts = {"cases": 0, "requests": 0, "5xx": 0}


@schemathesis.serializer("application/offset+octet-stream", "application/x-tar",
                         "application/gzip", "application/zip")
def _binary(_ctx: Any, value: Any) -> dict[str, Any]:
    """tus chunks and archives are raw bytes."""
    if isinstance(value, bytes):
        return {"data": value}
    return {"data": str(value).encode("utf-8", "surrogatepass")}


@pytest.fixture(scope="module")
def fuzz_api(tmp_path_factory: pytest.TempPathFactory, pg: PgDatabases) -> Iterator[Deployment]:
    env = _settings_env(tmp_path_factory.mktemp("fuzz") / "data",
                        MATACQ_DATABASE_URL=pg.get("fuzz"))
    dep = Deployment("fuzz", env, _api(env))
    dep.start()
    yield dep
    dep.stop()
    print(f"\nfuzz: {counts['cases']} cases, {counts['requests']} requests, "
          f"{counts['5xx']} answered 5xx")


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
          phases=[Phase.explicit, Phase.generate],
          suppress_health_check=list(HealthCheck))
def test_fuzz(case: Any, fuzz_api: Deployment) -> None:
    counts["cases"] += 1
    for token in (ADMIN, None):
        if token and case.operation.path in SSE:
            continue
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        r = case.call(base_url=fuzz_api.base_url, headers=headers, timeout=30)
        counts["requests"] += 1
        counts["5xx"] += r.status_code >= 500
        case.validate_response(r, checks=CHECKS)
