"""The job state machine on SQLite and on the real PostgreSQL."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import update

from storage import jobs as jobrepo
from storage import tokens as tokrepo
from storage.db import Database
from storage.models import Job, Token, utcnow


def make(db: Database, kind: str = "k", **kw):  # type: ignore[no-untyped-def]
    with db.session() as s:
        return jobrepo.create_job(s, kind, **kw)


def test_row_exists_before_anything_runs(db: Database) -> None:
    job = make(db, params={"rank": 4}, inputs={"capture": "c"})
    with db.session() as s:
        j = jobrepo.get_job(s, job.id)
        assert (j.state, j.attempts, j.params, j.progress) == ("queued", 0, {"rank": 4}, 0.0)
        assert j.created_at.tzinfo is not None


def test_claim_is_compare_and_set(db: Database) -> None:
    job = make(db)
    assert jobrepo.claim(db, job.id, 0, "w1") == 1
    assert jobrepo.claim(db, job.id, 0, "w2") is None  # never run twice at the same time
    assert jobrepo.claim(db, job.id, 1, "w2") is None  # not queued


def test_lifecycle_publishes_result_and_artifacts_atomically(db: Database) -> None:
    job = make(db)
    att = jobrepo.claim(db, job.id, 0, "w")
    assert att == 1
    assert jobrepo.report_progress(db, job.id, att, 0.5, "half") == (True, False)
    arts = [jobrepo.ArtifactSpec("a.bin", "0" * 64, 3)]
    assert jobrepo.finish_succeeded(db, job.id, att, {"ok": 1}, arts)
    with db.session() as s:
        j = jobrepo.get_job(s, job.id)
        assert (j.state, j.progress, j.result) == ("succeeded", 1.0, {"ok": 1})
        assert [a.name for a in jobrepo.artifacts_of(s, job.id)] == ["a.bin"]
        assert j.version >= 4


def test_zombie_attempt_cannot_publish(db: Database) -> None:
    job = make(db, max_attempts=3)
    att1 = jobrepo.claim(db, job.id, 0, "tcp://dead:1")
    assert att1 == 1
    assert jobrepo.requeue_lost(db, dead_workers=["tcp://dead:1"]) == [job.id]
    att2 = jobrepo.claim(db, job.id, 1, "tcp://alive:2")
    assert att2 == 2
    # the first attempt wakes up and tries to report and publish
    assert jobrepo.report_progress(db, job.id, att1, 0.9, "zombie") == (False, False)
    assert not jobrepo.finish_succeeded(db, job.id, att1, {"who": "zombie"},
                                        [jobrepo.ArtifactSpec("z", "1" * 64, 1)])
    assert jobrepo.finish_succeeded(db, job.id, att2, {"who": "second"})
    with db.session() as s:
        assert jobrepo.get_job(s, job.id).result == {"who": "second"}
        assert jobrepo.artifacts_of(s, job.id) == []


def test_retryable_failure_requeues_with_backoff_until_out_of_attempts(db: Database) -> None:
    job = make(db, max_attempts=2)
    att = jobrepo.claim(db, job.id, 0, "w")
    assert jobrepo.finish_failed(db, job.id, att, "flaky", error_kind="retryable",
                                 retryable=True, backoff_s=60) == "queued"
    assert jobrepo.runnable(db) == []  # backoff not over
    with db.session() as s:
        s.execute(update(Job).where(Job.id == job.id).values(not_before=utcnow()))
    assert jobrepo.runnable(db) == [(job.id, 1)]
    att = jobrepo.claim(db, job.id, 1, "w")
    assert att == 2
    assert jobrepo.finish_failed(db, job.id, att, "flaky again", error_kind="retryable",
                                 retryable=True, backoff_s=0) == "failed"


def test_input_error_fails_at_once(db: Database) -> None:
    job = make(db, max_attempts=5)
    att = jobrepo.claim(db, job.id, 0, "w")
    assert jobrepo.finish_failed(db, job.id, att, "bad input: x", error_kind="input",
                                 retryable=False, backoff_s=0) == "failed"


def test_parents_gate_runnability_and_failures_propagate(db: Database) -> None:
    a = make(db, "a")
    b = make(db, "b", parents=[a.id])
    assert [j for j, _ in jobrepo.runnable(db)] == [a.id]
    att = jobrepo.claim(db, a.id, 0, "w")
    jobrepo.finish_failed(db, a.id, att, "x", error_kind="error", retryable=False, backoff_s=0)
    assert jobrepo.fail_orphans(db) == [b.id]
    with db.session() as s:
        jb = jobrepo.get_job(s, b.id)
        assert jb.state == "failed" and a.id in (jb.error or "")
    # retrying the parent requeues the child it stopped
    jobrepo.retry(db, a.id, 3)
    with db.session() as s:
        assert jobrepo.get_job(s, b.id).state == "queued"
    assert [j for j, _ in jobrepo.runnable(db)] == [a.id]


def test_cancel_queued_and_running(db: Database) -> None:
    q = make(db)
    assert jobrepo.request_cancel(db, q.id).state == "cancelled"
    with pytest.raises(jobrepo.InvalidTransition):
        jobrepo.request_cancel(db, q.id)
    r = make(db)
    att = jobrepo.claim(db, r.id, 0, "w")
    j = jobrepo.request_cancel(db, r.id)
    assert j.state == "running" and j.cancel_requested
    assert jobrepo.heartbeat(db, r.id, att) == (True, True)
    assert jobrepo.finish_cancelled(db, r.id, att)


def test_stale_lease_is_requeued(db: Database) -> None:
    job = make(db)
    jobrepo.claim(db, job.id, 0, "w")
    with db.session() as s:
        s.execute(update(Job).where(Job.id == job.id)
                  .values(heartbeat_at=utcnow() - dt.timedelta(seconds=100)))
    assert jobrepo.requeue_lost(db, lease_timeout_s=30) == [job.id]
    with db.session() as s:
        j = jobrepo.get_job(s, job.id)
        assert j.state == "queued" and j.error_kind == "lost"


def _age_lease(db: Database, job_id: str, seconds: float = 100) -> None:
    with db.session() as s:
        s.execute(update(Job).where(Job.id == job_id)
                  .values(heartbeat_at=utcnow() - dt.timedelta(seconds=seconds)))


def test_runner_renews_lease_only_of_the_attempt_on_its_worker(db: Database) -> None:
    job = make(db, max_attempts=3)
    att = jobrepo.claim(db, job.id, 0, "tcp://w1:1")
    _age_lease(db, job.id)
    # Dask sees the task on another worker, or an older attempt: no renewal
    assert jobrepo.renew_leases(db, [(job.id, att, "tcp://w2:2"), (job.id, att - 1, "tcp://w1:1")]) == []
    assert jobrepo.renew_leases(db, [(job.id, att, "tcp://w1:1")]) == [job.id]
    assert jobrepo.requeue_lost(db, lease_timeout_s=30) == []  # alive: the runner renewed it
    _age_lease(db, job.id)
    assert jobrepo.requeue_lost(db, lease_timeout_s=30) == [job.id]
    assert jobrepo.renew_leases(db, [(job.id, att, "tcp://w1:1")]) == []  # lost stays lost


def test_cancelled_job_is_never_requeued(db: Database) -> None:
    # its worker died or its lease ran out after the cancel was asked
    for how in ("dead worker", "stale lease", "retryable error"):
        job = make(db, max_attempts=5)
        att = jobrepo.claim(db, job.id, 0, "tcp://w:1")
        assert att is not None
        jobrepo.request_cancel(db, job.id)
        if how == "dead worker":
            assert jobrepo.requeue_lost(db, dead_workers=["tcp://w:1"]) == [job.id]
        elif how == "stale lease":
            _age_lease(db, job.id)
            assert jobrepo.requeue_lost(db, lease_timeout_s=30) == [job.id]
        else:
            assert jobrepo.finish_failed(db, job.id, att, "RetryableError: x", error_kind="retryable",
                                         retryable=True, backoff_s=0) == "cancelled"
        with db.session() as s:
            j = jobrepo.get_job(s, job.id)
            assert (j.state, j.attempts, j.finished_at is not None) == ("cancelled", 1, True), how
        assert jobrepo.runnable(db) == []


@pytest.mark.parametrize("how", ["worker died", "retryable error"])
def test_cancel_asked_while_the_attempt_is_being_ended_is_kept(db: Database, how: str) -> None:
    # The cancel lands between the read of the row and the write that requeues it (a
    # worker dying while the user presses cancel): the job still ends cancelled.
    from sqlalchemy import event

    job = make(db, max_attempts=3)
    att = jobrepo.claim(db, job.id, 0, "w")
    assert att == 1
    engine = db.engine
    fired: list[bool] = []

    def cancel_first(conn, cursor, statement, params, context, executemany):  # type: ignore[no-untyped-def]
        if statement.lstrip().upper().startswith("UPDATE JOBS") and not fired:
            fired.append(True)
            jobrepo.request_cancel(db, job.id)  # another connection, committed at once

    event.listen(engine, "before_cursor_execute", cancel_first)
    try:
        if how == "worker died":
            jobrepo.requeue_lost(db, job_id=job.id, attempt=att, reason="worker died")
        else:
            jobrepo.finish_failed(db, job.id, att, "x", error_kind="retryable", retryable=True,
                                  backoff_s=0)
    finally:
        event.remove(engine, "before_cursor_execute", cancel_first)
    assert fired
    with db.session() as s:
        j = jobrepo.get_job(s, job.id)
        assert (j.state, j.attempts, j.cancel_requested) == ("cancelled", 1, True), j.message
    assert jobrepo.runnable(db) == []


def test_list_filters_and_pagination(db: Database) -> None:
    for i in range(7):
        make(db, "even" if i % 2 == 0 else "odd")
    with db.session() as s:
        items, total = jobrepo.list_jobs(s, kind="even", limit=3)
        assert total == 4 and len(items) == 3
        items2, _ = jobrepo.list_jobs(s, kind="even", limit=3, offset=3)
        assert len(items2) == 1 and items2[0].id not in {i.id for i in items}
    assert jobrepo.counts_by_state(db)["queued"] == 7


def test_unknown_parent(db: Database) -> None:
    with pytest.raises(jobrepo.NotFound), db.session() as s:
        jobrepo.create_job(s, "k", parents=["nope"])


def test_tokens_hashed_and_scoped(db: Database) -> None:
    with db.session() as s:
        tok, secret = tokrepo.create_token(s, ["upload"], "rig 1")
        assert secret not in str(tok.secret_sha256) and tok.secret_sha256 == tokrepo.hash_secret(secret)
    with db.session() as s:
        t = tokrepo.verify(s, secret)
        assert t is not None and tokrepo.grants(t.scopes, "read") and not tokrepo.grants(t.scopes, "admin")
        assert tokrepo.verify(s, secret + "x") is None
        tokrepo.revoke(s, tok.id)
    with db.session() as s:
        assert tokrepo.verify(s, secret) is None
    with pytest.raises(ValueError), db.session() as s:
        tokrepo.create_token(s, ["root"])


def test_token_use_is_recorded_at_most_once_per_resolution(db: Database) -> None:
    """Checking a token writes nothing; ``touch`` writes ``last_used_at`` only when the last
    record is older than the resolution (a busy client costs no write per request)."""
    with db.session() as s:
        tok, secret = tokrepo.create_token(s, ["read"], "busy client")
    with db.session() as s:
        assert tokrepo.verify(s, secret) is not None
        assert not s.dirty and not s.new
    with db.session() as s:
        assert s.get(Token, tok.id).last_used_at is None
        assert tokrepo.touch(s, tok.id)
    with db.session() as s:
        first = s.get(Token, tok.id).last_used_at
        assert first is not None
        assert not tokrepo.touch(s, tok.id)  # within a minute: no write
        assert tokrepo.touch(s, tok.id, resolution_s=0.0)
    with db.session() as s:
        assert s.get(Token, tok.id).last_used_at > first
