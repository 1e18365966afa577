"""The runner's claim order (``jobrepo.runnable``): priority, fair share, age; both databases."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import update

from storage import jobs as jobrepo
from storage.db import Database
from storage.models import Capture, Job

PRIO = {"validate": 0, "register": 1, "extract": 1, "fit": 2}
T0 = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)


def capture(db: Database) -> str:
    with db.session() as s:
        cap = Capture(rig_kind="dome", state="committed")
        s.add(cap)
        s.flush()
        return cap.id


def make(db: Database, kind: str, cap: str | None, minute: int) -> str:
    """A queued job created ``minute`` minutes after T0 (explicit: same-second rows tie)."""
    with db.session() as s:
        job = jobrepo.create_job(s, kind, capture_id=cap)
        s.execute(update(Job).where(Job.id == job.id)
                  .values(created_at=T0 + dt.timedelta(minutes=minute)))
        return job.id


def order(db: Database) -> list[str]:
    return [j for j, _ in jobrepo.runnable(db, priorities=PRIO, default_priority=1)]


def test_validate_committed_after_long_jobs_comes_first(db: Database) -> None:
    a = capture(db)
    fits = [make(db, "fit", a, m) for m in range(4)]
    extract = make(db, "extract", a, 5)
    validate = make(db, "validate", capture(db), 6)
    assert order(db) == [validate, extract, *fits]


def test_ties_are_first_in_first_out(db: Database) -> None:
    a = capture(db)
    ids = [make(db, "fit", a, m) for m in (3, 1, 2)]
    assert order(db) == [ids[1], ids[2], ids[0]]
    # without priorities the order is the creation order, as before
    assert [j for j, _ in jobrepo.runnable(db)] == [ids[1], ids[2], ids[0]]


def test_captures_share_turns_within_a_priority(db: Database) -> None:
    a, b = capture(db), capture(db)
    a_fits = [make(db, "fit", a, m) for m in range(3)]  # a committed first, three fits
    b_fits = [make(db, "fit", b, 10 + m) for m in range(2)]
    assert order(db) == [a_fits[0], b_fits[0], a_fits[1], b_fits[1], a_fits[2]]


def test_running_jobs_count_against_their_captures_turn(db: Database) -> None:
    a, b = capture(db), capture(db)
    a_fits = [make(db, "fit", a, m) for m in range(3)]
    b_fit = make(db, "fit", b, 10)
    assert jobrepo.claim(db, a_fits[0], 0, "tcp://w:1") == 1  # a already has a fit running
    assert order(db) == [b_fit, a_fits[1], a_fits[2]]
    # a running job of another priority does not take a fit's turn
    validate = make(db, "validate", b, 11)
    assert jobrepo.claim(db, validate, 0, "tcp://w:1") == 1
    assert order(db) == [b_fit, a_fits[1], a_fits[2]]


def test_fail_queued_is_compare_and_set(db: Database) -> None:
    a = capture(db)
    big, running = make(db, "fit", a, 0), make(db, "fit", a, 1)
    assert jobrepo.claim(db, running, 0, "tcp://w:1") == 1
    assert jobrepo.fail_queued(db, big, "too big", error_kind="resources", message="too big")
    assert not jobrepo.fail_queued(db, running, "too big", error_kind="resources", message="x")
    with db.session() as s:
        j = jobrepo.get_job(s, big)
        assert (j.state, j.error_kind, j.attempts) == ("failed", "resources", 0)
        assert jobrepo.get_job(s, running).state == "running"
    assert jobrepo.running_workers(db) == {running: "tcp://w:1"}
