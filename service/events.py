"""Job change events: one poller per process reads changed rows, fans out to subscribers.

Workers on other machines write job rows directly, so the database is the one
place every change passes through. The poller reads rows changed since its last
look (with a margin for clocks that disagree a little) and passes on only those
whose ``version`` is new.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
from collections.abc import Callable, Mapping
from typing import TypedDict, cast

from storage import jobs as jobrepo
from storage.db import Database
from storage.models import Job

log = logging.getLogger("matacq.events")
MARGIN = dt.timedelta(seconds=5)


class JobEvent(TypedDict):
    """A job change as subscribers get it: the job's public JSON (``JobPublic``), of which
    these are the keys the streams filter on."""

    id: str
    version: int
    state: str
    kind: str
    capture_id: str | None


class JobEvents:
    def __init__(self, db: Database, render: Callable[[Job], Mapping[str, object]],
                 interval_s: float = 0.25) -> None:
        self.db = db
        self.render = render
        self.interval_s = interval_s
        self._subs: set[asyncio.Queue[JobEvent]] = set()
        self._seen: dict[str, int] = {}
        self._since = dt.datetime.now(dt.UTC) - MARGIN
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="job-events")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass

    def subscribe(self) -> asyncio.Queue[JobEvent]:
        q: asyncio.Queue[JobEvent] = asyncio.Queue(maxsize=10000)
        self._subs.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue[JobEvent]) -> None:
        self._subs.discard(q)

    def _poll(self) -> list[JobEvent]:
        rows = jobrepo.changed_since(self.db, self._since - MARGIN, limit=5000)
        out: list[JobEvent] = []
        for job in rows:
            if self._seen.get(job.id, 0) >= job.version:
                continue
            self._seen[job.id] = job.version
            out.append(cast(JobEvent, self.render(job)))  # JobPublic's JSON
            if job.updated_at > self._since:
                self._since = job.updated_at
        return out

    async def _run(self) -> None:
        while True:
            try:
                events = await asyncio.to_thread(self._poll) if self._subs else []
            except Exception:
                log.exception("job event poll failed")
                events = []
            if not self._subs:
                # nobody listens: skip ahead so a new subscriber does not get old history
                self._since = dt.datetime.now(dt.UTC) - MARGIN
            for ev in events:
                for q in list(self._subs):
                    try:
                        q.put_nowait(ev)
                    except asyncio.QueueFull:
                        self._subs.discard(q)
            await asyncio.sleep(self.interval_s)
