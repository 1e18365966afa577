"""A crash point for the commit-atomicity test, loaded into a real ``matacq serve`` process
through ``MATACQ_JOB_MODULES`` (it registers no job kind).

With ``TEST_CRASH_BEFORE_JOB_COMMIT=1`` in that process's environment, the process dies
with :data:`EXIT_CODE` (``os._exit``: like ``kill -9``, no cleanup, no rollback sent, the
database connection simply drops) the first time a transaction that inserted job rows is
about to commit, i.e. after the jobs were added and before the commit. Only
``POST /v1/captures/{id}/commit`` (and ``POST /v1/jobs``) insert job rows.
"""

from __future__ import annotations

import os
from typing import Any

from sqlalchemy import event
from sqlalchemy.orm import Session

from storage.models import Job

ENV = "TEST_CRASH_BEFORE_JOB_COMMIT"
EXIT_CODE = 86


def _count_new_jobs(session: Session, _flush_context: Any) -> None:
    # after_flush still sees the flushed objects in session.new
    added = sum(isinstance(o, Job) for o in session.new)
    if added:
        session.info["jobs_added"] = session.info.get("jobs_added", 0) + added


def _crash_before_commit(session: Session) -> None:
    if session.info.get("jobs_added"):
        os._exit(EXIT_CODE)


def _forget(session: Session, *_: Any) -> None:
    session.info.pop("jobs_added", None)


if os.environ.get(ENV) == "1":
    event.listen(Session, "after_flush", _count_new_jobs)
    event.listen(Session, "before_commit", _crash_before_commit)
    event.listen(Session, "after_rollback", _forget)
