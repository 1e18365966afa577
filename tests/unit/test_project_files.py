"""The README, docs and deployment files stay true to the code."""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml

from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]


def test_readme_lists_every_setting() -> None:
    readme = (ROOT / "README.md").read_text()
    table = readme.split("<!-- settings:start -->")[1].split("<!-- settings:end -->")[0]
    listed = set(re.findall(r"`(MATACQ_[A-Z0-9_]+)`", table))
    assert listed == {f"MATACQ_{n.upper()}" for n in Settings.model_fields}


def test_readme_states_the_two_commands() -> None:
    readme = (ROOT / "README.md").read_text()
    assert "`make serve`" in readme and "`make test`" in readme
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make test" in ci


def test_openapi_copy_and_endpoint_table_are_current() -> None:
    from scripts.gen_docs import endpoint_table
    from service.app import openapi_schema

    spec = json.loads(json.dumps(openapi_schema()))
    assert json.loads((ROOT / "docs" / "openapi.json").read_text()) == spec, (
        "docs/openapi.json is stale: run `make docs`")
    assert endpoint_table(spec) in (ROOT / "docs" / "api.md").read_text(), (
        "docs/api.md's endpoint table is stale: run `make docs`")


def test_compose_file_matches_the_native_deployment() -> None:
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert {"api", "scheduler", "worker1", "worker2", "db"} <= set(services)
    settings = {f"MATACQ_{n.upper()}" for n in Settings.model_fields}
    for name, svc in services.items():
        for var in svc.get("environment", {}):
            assert not var.startswith("MATACQ_") or var in settings, (name, var)
    assert services["api"]["environment"]["MATACQ_DASK_SCHEDULER"] == "tcp://scheduler:8786"
    assert services["scheduler"]["environment"]["DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES"] == "0"
    assert services["worker1"]["volumes"] == services["api"]["volumes"]  # shared blobs
    assert services["api"]["command"] == ["matacq", "serve"]


def test_compose_services_have_health_restart_and_secrets_from_a_file() -> None:
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    settings = {f"MATACQ_{n.upper()}" for n in Settings.model_fields}
    for name, svc in services.items():
        assert svc.get("restart") in {"unless-stopped", "always", "on-failure"}, name
        assert svc.get("healthcheck", {}).get("test"), name
    assert any("/healthz" in a and ":8000" in a for a in services["api"]["healthcheck"]["test"])
    for name, port in (("scheduler", "8787"), ("worker1", "8789"), ("worker2", "8789")):
        test = " ".join(services[name]["healthcheck"]["test"])
        assert f":{port}/health'" in test, name  # Dask's own route, not the API's /healthz
        assert f":{port}" in services[name]["command"], name  # ... on the port it opens
    # the admin token comes from an env file, documented by a committed example
    assert services["api"]["env_file"] == "matacq.env"
    assert "MATACQ_ADMIN_TOKEN" not in services["api"]["environment"]
    example = (ROOT / "docker" / "matacq.env.example").read_text()
    names = re.findall(r"^([A-Z0-9_]+)=", example, flags=re.M)
    assert "MATACQ_ADMIN_TOKEN" in names and set(names) <= settings
    assert "docker/matacq.env" in (ROOT / ".gitignore").read_text().split()
    # no image-wide HEALTHCHECK: the scheduler and the workers would inherit the API's
    assert not re.search(r"^HEALTHCHECK", (ROOT / "docker" / "Dockerfile").read_text(), re.M)


def test_dockerfile_copies_only_what_exists() -> None:
    text = (ROOT / "docker" / "Dockerfile").read_text()
    for src in re.findall(r"^COPY (?!--from)(\S+)", text, flags=re.M):
        assert (ROOT / src).exists(), src
    assert "USER matacq" in text and "COPY scripts/system-packages.txt" in text
