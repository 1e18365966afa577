from __future__ import annotations

import pytest

from service.settings import SettingsError, load_settings


def test_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in list(__import__("os").environ):
        if k.startswith("MATACQ_"):
            monkeypatch.delenv(k)
    s = load_settings()
    assert s.db_url.startswith("sqlite:///") and s.db_url.endswith("data/matacq.db")
    assert s.dask_scheduler == "" and s.port == 8000


@pytest.mark.parametrize(
    ("var", "value"),
    [
        ("MATACQ_PORT", "seventy"),
        ("MATACQ_PORT", "70000"),
        ("MATACQ_DASK_SCHEDULER", "localhost:8786"),
        ("MATACQ_DATABASE_URL", "mysql://x"),
        ("MATACQ_DASK_WORKERS", "0"),
        ("MATACQ_LOG_LEVEL", "loud"),
        ("MATACQ_DASK_MEMORY_LIMIT", "lots"),
        ("MATACQ_DASK_MEMORY_LIMIT", "0"),
        ("MATACQ_ADMISSION_MEMORY_FRACTION", "1.5"),
        ("MATACQ_DASK_EXPECTED_WORKERS", "-1"),
    ],
)
def test_bad_values_name_the_variable(monkeypatch: pytest.MonkeyPatch, var: str, value: str) -> None:
    monkeypatch.setenv(var, value)
    with pytest.raises(SettingsError) as e:
        load_settings()
    assert var in str(e.value)


def test_lease_must_outlast_heartbeats(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MATACQ_JOB_HEARTBEAT_S", "10")
    monkeypatch.setenv("MATACQ_JOB_LEASE_TIMEOUT_S", "15")
    with pytest.raises(SettingsError) as e:
        load_settings()
    assert "MATACQ_JOB_LEASE_TIMEOUT_S" in str(e.value)


def test_postgres_url_gets_the_psycopg_driver(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MATACQ_DATABASE_URL", "postgresql://u@h/db")
    assert load_settings().db_url == "postgresql+psycopg://u@h/db"


def test_memory_limit_takes_dask_sizes(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MATACQ_DASK_MEMORY_LIMIT", " 8GiB ")
    assert load_settings().dask_memory_limit == "8GiB"
