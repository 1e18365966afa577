"""The service's garbage collector: ``storage.gc`` run when a capture is deleted and every
``MATACQ_GC_INTERVAL_S`` in a thread of its own beside the job runner."""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable

from service.settings import Settings
from storage import gc
from storage.blobs import BlobStore
from storage.db import Database

log = logging.getLogger("matacq.gc")


def collect(settings: Settings, db: Database, blobs: BlobStore,
            job_ids: Iterable[str] | None = None) -> gc.GcReport:
    return gc.collect(db, settings.data_dir, blobs, grace_s=settings.gc_grace_s, job_ids=job_ids)


class GarbageCollector:
    """Runs :func:`collect` every ``settings.gc_interval_s`` (never when it is 0)."""

    def __init__(self, settings: Settings, db: Database, blobs: BlobStore) -> None:
        self.settings, self.db, self.blobs = settings, db, blobs
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.last: gc.GcReport | None = None

    def start(self) -> None:
        if self.settings.gc_interval_s > 0:
            self._thread = threading.Thread(target=self._loop, name="matacq-gc", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)

    def _loop(self) -> None:
        while not self._stop.wait(self.settings.gc_interval_s):
            try:
                self.last = collect(self.settings, self.db, self.blobs)
            except Exception:  # a full disk, a database hiccup: try again next time
                log.exception("garbage collection failed")
