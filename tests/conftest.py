"""Shared fixtures: databases (SQLite and the real PostgreSQL), settings, deployments."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# subprocesses (dask workers, the CLI) must import the same code and the test job kinds
os.environ["PYTHONPATH"] = os.pathsep.join(
    p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p
)

PG_ADMIN_URL = os.environ.get(
    "MATACQ_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
)


@pytest.fixture(scope="session")
def pg_url() -> Iterator[str]:
    """A fresh PostgreSQL database for this run, dropped afterwards.

    The server on 127.0.0.1:5432 is real. Set MATACQ_TEST_POSTGRES=skip to run
    without it (never in CI: there the PostgreSQL tests must run).
    """
    if os.environ.get("MATACQ_TEST_POSTGRES") == "skip":
        pytest.skip("MATACQ_TEST_POSTGRES=skip")
    from sqlalchemy import create_engine, text

    name = f"matacq_test_{uuid.uuid4().hex[:10]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    url = PG_ADMIN_URL.rsplit("/", 1)[0] + f"/{name}"
    try:
        yield url
    finally:
        from storage.db import dispose_engine

        dispose_engine(url)
        with admin.connect() as c:
            c.execute(text(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                "WHERE datname = :n AND pid <> pg_backend_pid()"), {"n": name})
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
        admin.dispose()


def _clean_pg(url: str) -> None:
    from sqlalchemy import text

    from storage.db import get_engine

    with get_engine(url).begin() as c:
        c.execute(text("DROP SCHEMA public CASCADE; CREATE SCHEMA public"))


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A migrated, empty database of each kind."""
    from storage import migrate

    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'matacq.db'}"
    else:
        url = request.getfixturevalue("pg_url")
        _clean_pg(url)
    migrate.upgrade(url)
    yield url
    from storage.db import dispose_engine

    dispose_engine(url)


@pytest.fixture
def db(db_url: str):  # type: ignore[no-untyped-def]
    from storage.db import Database

    return Database(db_url)
