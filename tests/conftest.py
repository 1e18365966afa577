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


class PgDatabases:
    """Creates fresh PostgreSQL databases for this run on the real local server; drops
    them all at the end. Each user (unit tests, the scaled deployment) gets its own."""

    def __init__(self) -> None:
        from sqlalchemy import create_engine

        self.admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
        self.run = uuid.uuid4().hex[:8]
        self.urls: dict[str, str] = {}

    def get(self, purpose: str) -> str:
        from sqlalchemy import text

        if purpose not in self.urls:
            name = f"matacq_test_{self.run}_{purpose}"
            with self.admin.connect() as c:
                c.execute(text(f'CREATE DATABASE "{name}"'))
            self.urls[purpose] = PG_ADMIN_URL.rsplit("/", 1)[0] + f"/{name}"
        return self.urls[purpose]

    def drop_all(self) -> None:
        from sqlalchemy import text

        from storage.db import dispose_engine

        for url in self.urls.values():
            dispose_engine(url)
            name = url.rsplit("/", 1)[1]
            with self.admin.connect() as c:
                c.execute(text(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                    "WHERE datname = :n AND pid <> pg_backend_pid()"), {"n": name})
                c.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
        self.admin.dispose()


@pytest.fixture(scope="session")
def pg() -> Iterator[PgDatabases]:
    """The real PostgreSQL server on 127.0.0.1:5432. Set MATACQ_TEST_POSTGRES=skip to run
    without it (never in CI: there the PostgreSQL tests must run)."""
    if os.environ.get("MATACQ_TEST_POSTGRES") == "skip":
        pytest.skip("MATACQ_TEST_POSTGRES=skip")
    dbs = PgDatabases()
    try:
        yield dbs
    finally:
        dbs.drop_all()


@pytest.fixture(scope="session")
def pg_url(pg: PgDatabases) -> str:
    """A PostgreSQL database for the unit tests (emptied by ``db_url`` before each)."""
    return pg.get("unit")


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
