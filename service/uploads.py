"""Resumable uploads without HTTP: the tus 1.0 core protocol with the checksum extension.

A declared file's bytes collect in its *part file* (``<upload dir>/<capture>/<file id>
<suffix>``), whose size is the upload's offset. One PATCH holds the part file under an
exclusive ``flock`` (any process; an archive upload takes the same lock) and moves
through :class:`Phase`::

    open(offset)      409 unless ``offset`` is the part file's size (the answer says it)
      │ feed(chunk)*  413 past the declared size: this PATCH's bytes are dropped
      ▼
    end(cut)          with an Upload-Checksum: 460 unless this PATCH's bytes match it
      │               (dropped); a body cut short cannot be verified (dropped, no answer)
      ▼
    RECEIVED          kept and fsynced, more to come; or
    COMPLETE          every declared byte is there: :func:`patch` then has the file
                      verified (whole-file sha256, image checks) and stored

Bytes are written in batches of ``WRITE_BUFFER`` in a worker thread while the next batch
arrives (double buffering). The whole file's sha256 is carried from one PATCH to the next
in a per-process cache, and recomputed from disk when a PATCH starts where no cached
digest ends (a restart, another process).
"""

from __future__ import annotations

import asyncio
import base64
import fcntl
import hashlib
import os
import threading
import time
from collections.abc import AsyncIterable, Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path, PurePosixPath
from typing import BinaryIO, Protocol

from service import captures
from service.services import Services
from storage import captures as caprepo
from storage.models import Capture, CaptureFile, CaptureState, FileState


class Hasher(Protocol):
    """What a PATCH needs of a ``hashlib`` object."""

    def update(self, data: bytes, /) -> None: ...
    def digest(self) -> bytes: ...
    def hexdigest(self) -> str: ...


CHECKSUMS: dict[str, Callable[[], Hasher]] = {
    "sha256": hashlib.sha256, "sha1": hashlib.sha1, "md5": hashlib.md5}
WRITE_BUFFER = 4 << 20


class Refused(Exception):
    """A request the protocol refuses: an HTTP ``status``, why, and where the upload stands
    after it (``offset``, the ``Upload-Offset`` to tell the client; None: not said)."""

    def __init__(self, status: int, detail: str, offset: int | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.offset = offset


class BodyCut(Exception):
    """Raised by a PATCH's body iterator when the client went away before its end."""


@dataclass(frozen=True)
class Checksum:
    """An ``Upload-Checksum``: the digest of one PATCH's bytes."""

    algorithm: str
    digest: bytes

    @classmethod
    def parse(cls, header: str | None) -> Checksum | None:
        """``'<algorithm> <base64 digest>'``; 400 if malformed or of an unknown algorithm."""
        if not header:
            return None
        try:
            algo, b64 = header.strip().split(" ", 1)
            out = cls(algo.lower(), base64.b64decode(b64.strip(), validate=True))
        except ValueError:
            raise Refused(400, "Upload-Checksum must be '<algorithm> <base64 digest>'") from None
        if out.algorithm not in CHECKSUMS:
            raise Refused(400, f"unsupported checksum algorithm {out.algorithm!r}; use one of "
                          f"{list(CHECKSUMS)}")
        return out


# --- part files: where, locks, settled sizes, the carried sha256 ------------------------------

def part_path(services: Services, row: CaptureFile) -> Path:
    return (captures.upload_dir(services, row.capture_id)
            / f"{row.id}{PurePosixPath(row.path).suffix.lower()}")


def try_lock_part(path: Path) -> BinaryIO | None:
    """The part file opened (created if missing) under an exclusive lock, or None if
    another upload of the same file (PATCH or archive, any process) holds it."""
    f = open(path, "r+b" if path.exists() else "w+b")  # the caller closes it
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return None
    return f


def settled_size(path: Path, wait_s: float = 2.0) -> int:
    """The part file's size once no upload holds it (waits up to ``wait_s`` for a request
    that is still writing, e.g. one whose client just dropped); 0 if there is none."""
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        return 0
    with f:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    break  # still busy: report what is there; a PATCH will get 409
                time.sleep(0.02)
        return os.fstat(f.fileno()).st_size


_hashers: dict[int, tuple[int, Hasher]] = {}
_hashers_lock = threading.Lock()


def hasher_at(file_id: int, path: Path, offset: int) -> Hasher:
    """A sha256 of the first ``offset`` bytes of ``path``: kept from the last PATCH if it
    ended there, else recomputed from disk (after a restart, or another process)."""
    with _hashers_lock:
        kept = _hashers.pop(file_id, None)
    if kept is not None and kept[0] == offset:
        return kept[1]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        remaining = offset
        while remaining:
            chunk = f.read(min(remaining, 1 << 22))
            if not chunk:
                break
            h.update(chunk)
            remaining -= len(chunk)
    return h


def keep_hasher(file_id: int, offset: int, h: Hasher) -> None:
    with _hashers_lock:
        _hashers[file_id] = (offset, h)


# --- one PATCH: the state machine --------------------------------------------------------------

class Phase(StrEnum):
    RECEIVING = "receiving"  # the offset matched: bytes are appended
    DISCARDED = "discarded"  # this PATCH's bytes were dropped; the part file is as before it
    RECEIVED = "received"    # kept and on disk (verified where a checksum came); more to come
    COMPLETE = "complete"    # kept, and every declared byte is there


class PartUpload:
    """One PATCH's hold on a file's part file (see the module's docstring)."""

    def __init__(self, f: BinaryIO, file_id: int, size: int, offset: int, hasher: Hasher,
                 checksum: Checksum | None) -> None:
        self.file_id, self.size, self.offset = file_id, size, offset
        self.checksum = checksum
        self.phase = Phase.RECEIVING
        self.received = 0  # bytes of this PATCH accepted (written, in flight or pending)
        self._f = f
        self._io = threading.Lock()  # a write in a thread vs truncate/close on the loop
        self._hasher = hasher
        self._chunk_hash = CHECKSUMS[checksum.algorithm]() if checksum else None
        self._pending: list[bytes] = []
        self._pending_bytes = 0
        self._inflight: asyncio.Future[None] | None = None

    @classmethod
    async def open(cls, path: Path, file_id: int, size: int, offset: int,
                   checksum: Checksum | None = None) -> PartUpload:
        """Lock the part file and check ``offset`` against its size (409 if busy or wrong)."""
        f = try_lock_part(path)
        if f is None:
            raise Refused(409, "another upload of this file is in progress")
        try:
            current = os.fstat(f.fileno()).st_size
            if offset != current:
                raise Refused(409, f"Upload-Offset {offset} does not match the server's "
                              f"offset {current}", offset=current)
            hasher = await asyncio.to_thread(hasher_at, file_id, path, offset)
            f.seek(offset)
        except BaseException:
            f.close()
            raise
        return cls(f, file_id, size, offset, hasher, checksum)

    @property
    def end_offset(self) -> int:
        """Where the upload stands: after this PATCH's bytes unless they were dropped."""
        return self.offset if self.phase is Phase.DISCARDED else self.offset + self.received

    @property
    def sha256(self) -> str:
        """The whole file's sha256 (meaningful once ``COMPLETE``)."""
        return self._hasher.hexdigest()

    async def feed(self, chunk: bytes) -> None:
        """Accept the next bytes of the body; 413 (all of this PATCH dropped) past the size."""
        if self.phase is not Phase.RECEIVING:
            raise RuntimeError(f"feed() on a PATCH that is {self.phase}")
        if self.offset + self.received + len(chunk) > self.size:
            await self._settle()
            self._discard()
            raise Refused(413, f"more bytes than the declared {self.size}")
        self._pending.append(chunk)
        self._pending_bytes += len(chunk)
        self.received += len(chunk)
        if self._pending_bytes >= WRITE_BUFFER:
            await self._settle()
            batch, self._pending, self._pending_bytes = self._pending, [], 0
            self._inflight = asyncio.ensure_future(asyncio.to_thread(self._write, batch))

    async def end(self, *, cut: bool = False) -> Phase:
        """The body ended (``cut``: the client went away first). Verify the Upload-Checksum
        (460, bytes dropped, if it does not match; a cut body with one is dropped without an
        answer), fsync, and say whether the file is now complete."""
        if self.phase is not Phase.RECEIVING:
            raise RuntimeError(f"end() on a PATCH that is {self.phase}")
        await self._settle()
        if self._pending:
            batch, self._pending, self._pending_bytes = self._pending, [], 0
            await asyncio.to_thread(self._write, batch)
        if self.checksum is not None and self._chunk_hash is not None and (
                cut or self._chunk_hash.digest() != self.checksum.digest):
            self._discard()  # a chunk that cannot be verified is discarded whole
            if not cut:
                raise Refused(460, f"{self.checksum.algorithm} of this request's bytes does "
                              "not match Upload-Checksum; they were discarded", offset=self.offset)
            return self.phase
        await asyncio.to_thread(os.fsync, self._f.fileno())
        keep_hasher(self.file_id, self.end_offset, self._hasher)
        self.phase = Phase.COMPLETE if self.end_offset == self.size else Phase.RECEIVED
        return self.phase

    def close(self) -> None:
        """Release the part file (after any write still running in its thread)."""
        with self._io:
            self._f.close()

    def __enter__(self) -> PartUpload:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    async def _settle(self) -> None:
        if self._inflight is not None:
            inflight, self._inflight = self._inflight, None
            await inflight

    def _write(self, chunks: Sequence[bytes]) -> None:
        with self._io:
            for data in chunks:
                self._f.write(data)
                self._hasher.update(data)
                if self._chunk_hash is not None:
                    self._chunk_hash.update(data)

    def _discard(self) -> None:
        with self._io:
            self._f.truncate(self.offset)
        self.phase = Phase.DISCARDED


# --- the request: lookups, the state machine, recording, completion ----------------------------

@dataclass(frozen=True)
class Patched:
    """What a PATCH did: the upload's offset after it, and the phase it ended in."""

    offset: int
    phase: Phase


def _lookup(services: Services, capture_id: str, file_id: int) -> tuple[Capture, CaptureFile]:
    with services.db.session() as s:
        row = caprepo.get_file(s, capture_id, file_id)
        return caprepo.get_capture(s, capture_id), row


def resume_offset(services: Services, capture_id: str, file_id: int) -> tuple[int, int]:
    """(offset to resume from, declared length) of a file (``caprepo.NotFound`` if none).
    Settled: a PATCH whose client dropped may still be writing what it had received."""
    _cap, row = _lookup(services, capture_id, file_id)
    offset = row.size if row.state == FileState.COMPLETE else settled_size(part_path(services, row))
    return offset, row.size


def _record_received(services: Services, capture_id: str, file_id: int, end: int) -> None:
    """Note a PATCH's new offset; 404 if the capture was deleted while it streamed."""
    with services.db.session() as s:
        try:
            caprepo.get_file(s, capture_id, file_id)
        except caprepo.NotFound as exc:
            raise Refused(404, f"{exc} (deleted during the upload)") from None
        caprepo.set_received(s, file_id, end)


async def patch(services: Services, capture_id: str, file_id: int, offset: int,
                body: AsyncIterable[bytes], *, checksum: Checksum | None = None,
                length: int | None = None) -> Patched:
    """Append ``body`` (its iterator raises :class:`BodyCut` if the client goes away) at
    ``offset`` to the file's upload; the last byte has the file verified and stored.

    Refused: 404 no such capture or file, 409 capture not uploading / file complete / busy /
    wrong offset, 413 more than declared (``length``: the Content-Length, checked first),
    460 checksum mismatch; a whole-file sha256 mismatch is ``finish_file``'s 460."""
    try:
        cap, row = await asyncio.to_thread(_lookup, services, capture_id, file_id)
    except caprepo.NotFound as exc:
        raise Refused(404, str(exc)) from None
    if cap.state != CaptureState.UPLOADING:
        raise Refused(409, f"capture is already {cap.state}")
    if row.state == FileState.COMPLETE:
        raise Refused(409, "file is already complete", offset=row.size)
    if length is not None and offset + length > row.size:
        raise Refused(413, f"{offset} + {length} bytes is more than the declared {row.size}")
    path = part_path(services, row)
    with await PartUpload.open(path, row.id, row.size, offset, checksum) as up:
        try:
            async for chunk in body:
                await up.feed(chunk)
        except BodyCut:
            phase = await up.end(cut=True)
        else:
            phase = await up.end()
    if phase is Phase.DISCARDED:
        return Patched(up.end_offset, phase)
    await asyncio.to_thread(_record_received, services, capture_id, row.id, up.end_offset)
    if phase is Phase.COMPLETE:
        await asyncio.to_thread(captures.finish_file, services, capture_id, row.id, path,
                                up.sha256)
    return Patched(up.end_offset, phase)
