"""One job per key (``jobs.unique_key``, ``storage.jobs.submit_unique``) under concurrent
callers, on SQLite and on the real PostgreSQL: the database's unique index decides, not a
lock of this process (each thread has its own connection and transaction)."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest
from sqlalchemy import event, func, select, update

from storage import jobs as jobrepo
from storage.db import Database
from storage.models import Job, JobState

KEY = "export/m1/npz/v2"
THREADS = 12


def _parent(db: Database) -> str:
    with db.session() as s:
        return jobrepo.create_job(s, "fit").id


def _submit(db: Database, parent: str, **kw: Any) -> tuple[Job, bool]:
    return jobrepo.submit_unique(db, KEY, "export", parents=[parent],
                                 params={"material": parent, "format": "npz"}, **kw)


def _exports(db: Database) -> list[Job]:
    with db.session() as s:
        return list(s.scalars(select(Job).where(Job.kind == "export")))


def _at_once(db: Database, parent: str, **kw: Any) -> list[tuple[Job, bool]]:
    """``THREADS`` callers released together by a barrier."""
    gate = threading.Barrier(THREADS)

    def one(_: int) -> tuple[Job, bool]:
        gate.wait(10)
        return _submit(db, parent, **kw)

    with ThreadPoolExecutor(THREADS) as pool:
        return list(pool.map(one, range(THREADS)))


def _fail(db: Database, job_id: str) -> None:
    with db.session() as s:
        s.execute(update(Job).where(Job.id == job_id).values(state=JobState.FAILED,
                                                             error="boom"))


def test_many_callers_at_once_make_one_job(db: Database) -> None:
    parent = _parent(db)
    got = _at_once(db, parent)
    ids = {j.id for j, _ in got}
    assert len(ids) == 1 and sum(created for _, created in got) == 1
    rows = _exports(db)
    assert [r.id for r in rows] == list(ids) and rows[0].unique_key == KEY
    with db.session() as s:  # and it is a normal job: queued, with its parent
        assert jobrepo.parents_of(s, ids)[rows[0].id] == [parent]
    assert rows[0].state == JobState.QUEUED


def test_a_caller_that_lost_the_race_reads_the_winner(db: Database) -> None:
    """Deterministic interleaving: B reads "no holder" while A's insert is not yet
    committed, B's insert then waits on the database (PostgreSQL: the unique index; SQLite:
    the write lock) and, once A commits, fails and returns A's job. Without the index B
    would make a second job."""
    parent = _parent(db)
    b_inserting = threading.Event()
    b_thread: list[int] = []

    def spy(_conn: Any, _cur: Any, statement: str, *_: Any) -> None:
        if threading.get_ident() in b_thread and statement.lstrip().upper().startswith(
                "INSERT INTO JOBS"):
            b_inserting.set()

    event.listen(db.engine, "before_cursor_execute", spy)
    try:
        a = db.new_session()
        a.begin()
        ja = jobrepo.create_job(a, "export", parents=[parent])
        ja.unique_key = KEY
        a.flush()  # A's row and its key exist, uncommitted
        out: list[tuple[Job, bool]] = []

        def b() -> None:
            b_thread.append(threading.get_ident())
            out.append(_submit(db, parent))

        t = threading.Thread(target=b)
        t.start()
        assert b_inserting.wait(30), "B never tried to insert"
        t.join(0.5)
        assert t.is_alive(), "B's insert did not wait for A's transaction"
        a.commit()
        a.close()
        t.join(30)
        assert not t.is_alive()
    finally:
        event.remove(db.engine, "before_cursor_execute", spy)
    (jb, created), = out
    assert (jb.id, created) == (ja.id, False)
    assert [r.id for r in _exports(db)] == [ja.id]


def test_a_failed_holder_is_returned_unless_replaced(db: Database) -> None:
    parent = _parent(db)
    first, created = _submit(db, parent)
    assert created
    _fail(db, first.id)
    again, created = _submit(db, parent)  # no replace: the failed job itself
    assert (again.id, again.state, created) == (first.id, JobState.FAILED, False)
    got = _at_once(db, parent, replace=(JobState.FAILED, JobState.CANCELLED))
    ids = {j.id for j, _ in got}
    assert len(ids) == 1 and first.id not in ids and sum(c for _, c in got) == 1
    with db.session() as s:
        assert s.get(Job, first.id).unique_key is None  # type: ignore[union-attr]
        assert s.scalar(select(func.count()).select_from(Job).where(
            Job.unique_key == KEY)) == 1
    new = ids.pop()
    # the new holder is queued, not in the replace states: asked again, it stays
    assert _submit(db, parent, replace=(JobState.FAILED,))[0].id == new
    assert len(_exports(db)) == 2


def test_a_holder_retried_meanwhile_keeps_its_key(db: Database) -> None:
    """The replace is a compare-and-set on the holder's state: a failed holder retried
    (queued again, by another connection) between the caller's read and its replace is not
    replaced: the caller returns it."""
    parent = _parent(db)
    first, _ = _submit(db, parent)
    _fail(db, first.id)
    pending = [True]

    def retry_first(_conn: Any, _cur: Any, statement: str, *_: Any) -> None:
        text = statement.lstrip().upper()
        if pending and text.startswith("UPDATE JOBS") and "UNIQUE_KEY" in text:
            pending.clear()  # the caller has read "failed"; the job is retried now
            jobrepo.retry(db, first.id, 1)

    event.listen(db.engine, "before_cursor_execute", retry_first)
    try:
        got, created = _submit(db, parent, replace=(JobState.FAILED,))
    finally:
        event.remove(db.engine, "before_cursor_execute", retry_first)
    assert not pending, "the replace was never tried"
    assert (got.id, got.state, created) == (first.id, JobState.QUEUED, False)
    assert [r.unique_key for r in _exports(db)] == [KEY]


def test_a_missing_parent_is_not_found(db: Database) -> None:
    with pytest.raises(jobrepo.NotFound):
        _submit(db, "nope")
    assert _exports(db) == []


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def url_at_0004(request: pytest.FixtureRequest, tmp_path: Any) -> Any:
    """An empty database migrated to 0004 (before ``jobs.unique_key``)."""
    from storage import migrate
    from storage.db import dispose_engine
    from tests.conftest import _clean_pg

    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'matacq.db'}"
    else:
        url = request.getfixturevalue("pg_url")
        _clean_pg(url)
    migrate.upgrade(url, "0004")
    yield url
    dispose_engine(url)


def test_migration_keys_the_export_each_get_served_before(url_at_0004: str) -> None:
    """Of each (material, format, version) the newest succeeded export gets the key, else
    the newest live one, else the newest; the others none. Then no second job is made."""
    import datetime as dt

    from sqlalchemy import text

    from storage import migrate

    t0 = dt.datetime(2026, 12, 1, tzinfo=dt.UTC)
    rows = [  # id, material, format, state, age (s)
        ("a1", "m1", "npz", "succeeded", 30), ("a2", "m1", "npz", "failed", 10),
        ("a3", "m1", "npz", "succeeded", 20),  # newest succeeded of m1/npz
        ("b1", "m1", "glb", "failed", 20), ("b2", "m1", "glb", "queued", 30),
        ("c1", "m2", "npz", "failed", 30), ("c2", "m2", "npz", "cancelled", 20)]
    eng = Database(url_at_0004).engine
    with eng.begin() as c:
        for jid, mat, fmt, state, age in rows:
            c.execute(text(
                "INSERT INTO jobs (id, kind, inputs, params, state, progress, message, "
                "attempts, max_attempts, cancel_requested, version, created_at, updated_at) "
                "VALUES (:id, 'export', '{}', :p, :st, 0, '', 0, 3, false, 1, :t, :t)"),
                {"id": jid, "st": state, "t": t0 - dt.timedelta(seconds=age),
                 "p": f'{{"material": "{mat}", "format": "{fmt}", "version": 2}}'})
    migrate.upgrade(url_at_0004)
    db = Database(url_at_0004)
    with db.session() as s:
        keys = {jid: key for jid, key in s.execute(select(Job.id, Job.unique_key))}
    assert keys == {"a1": None, "a2": None, "a3": "export/m1/npz/v2", "b1": None,
                    "b2": "export/m1/glb/v2", "c1": None, "c2": "export/m2/npz/v2"}
    got, created = jobrepo.submit_unique(db, "export/m1/npz/v2", "export")
    assert (got.id, created) == ("a3", False)
