"""Archive uploads (tar, tar.gz/bz2/xz, zip) extracted into a capture's declared files.

Tar archives are extracted while they stream in: the request body feeds a
reader thread (``TarStream``) through a small bounded queue, so memory stays bounded
whatever the archive size. The thread inflates gzip, bzip2 or xz itself (``Inflater``) and
hands tarfile the plain stream, so every inflated byte passes the bomb guards: entry
data, headers, and the entries tarfile reads past when it skips them. Zip keeps its
directory at the end, so a zip is spooled to disk first and every entry is checked before
any is extracted.

Rejected outright (the whole archive, 4xx): absolute paths, ``..``, backslashes, symlinks,
hard links, devices and other special entries, duplicate names, more entries than
``MATACQ_MAX_ARCHIVE_ENTRIES``, and bombs: regular-file entries whose header sizes add up
to more than the capture declares (plus ``SLACK``, refused from the header before its
bytes are inflated), or a stream that inflates by more than ``MATACQ_MAX_ARCHIVE_RATIO``.
A rejected archive stores none of its entries: entries are staged under the capture's
upload folder and only verified and stored once the whole archive has been read.
Entries the manifest does not declare, or whose size or digest disagree with it, are
reported as problems and skipped; the others are kept.
"""

from __future__ import annotations

import asyncio
import bz2
import hashlib
import lzma
import queue
import stat
import tarfile
import threading
import uuid
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import IO, Any, TypedDict

from acquisition.manifest import nfc
from service import captures, uploads
from service.errors import Problem, ProblemError, as_problem
from service.services import Services
from storage import captures as caprepo
from storage.models import CaptureState, FileState

CHUNK = 1 << 20
INPUT_CHUNK = 64 << 10  # compressed bytes inflated at a time: the ratio guard's step
SLACK = 16 << 20  # headers, padding, small undeclared entries beyond the declared bytes
HEADER_ALLOWANCE = 4096  # inflated bytes of headers and padding allowed per entry seen


def safe_name(raw: str) -> str | None:
    """The capture-relative path of an entry, or None if it tries to escape."""
    if not raw or "\\" in raw or raw.startswith("/") or "\x00" in raw:
        return None
    name = raw[2:] if raw.startswith("./") else raw
    parts = PurePosixPath(name).parts
    if not parts or any(p in ("..", "") for p in parts) or ":" in parts[0]:
        return None
    return nfc("/".join(parts))  # declared paths are NFC: an NFD entry names the same file


@dataclass
class DeclaredFile:
    """A file the manifest declares, as the extraction tracks it."""

    id: int
    size: int
    sha256: str | None
    state: str


class ArchiveResult(TypedDict):
    """What an archive upload did (the body of its answer)."""

    accepted: list[str]
    already_present: list[str]
    problems: list[Problem]
    entries: int


@dataclass
class Staged:
    """An entry's bytes, written and hashed, waiting for the archive to be read whole."""

    name: str
    file: DeclaredFile
    path: Path
    sha256: str


@dataclass
class Extraction:
    services: Services
    capture_id: str
    files: dict[str, DeclaredFile]  # by declared path
    max_entries: int
    max_ratio: float
    accepted: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    seen: set[str] = field(default_factory=set)
    staged: list[Staged] = field(default_factory=list)
    entries: int = 0
    claimed: int = 0  # bytes the regular-file entries' headers declare, so far
    stage_id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])

    @property
    def declared(self) -> int:
        return sum(f.size for f in self.files.values())

    @property
    def budget(self) -> int:
        return self.declared + SLACK

    def reject(self, status: int, reason: str, name: str | None = None) -> ProblemError:
        return ProblemError(status, f"archive rejected: {reason}",
                            [*self.problems, {"file": name, "field": "archive", "reason": reason}])

    def entry(self, raw: str, kind: str, size: int = 0) -> str | None:
        """Check an entry header. Returns the path to extract, or None to skip it.

        A regular file's ``size`` counts against the budget whether or not it is kept:
        skipping an entry of a compressed stream still inflates it."""
        self.entries += 1
        if self.entries > self.max_entries:
            raise self.reject(413, f"more than {self.max_entries} entries")
        name = safe_name(raw)
        if name is None:
            raise self.reject(422, f"unsafe entry path {raw!r} (absolute, '..' or backslash)", raw)
        if kind == "dir":
            return None
        if kind != "file":
            raise self.reject(422, f"entry {raw!r} is a {kind}; only regular files are allowed", raw)
        if name in self.seen:
            raise self.reject(422, f"duplicate entry {name!r}", name)
        self.seen.add(name)
        self.claimed += size
        if self.claimed > self.budget:
            raise self.reject(413, f"entry {raw!r} declares {size} bytes; with the entries before "
                              f"it that is more than the {self.declared} bytes the capture "
                              "declares (archive bomb?)", name)
        f = self.files.get(name)
        if f is None:
            self.problems.append({"file": name, "field": "archive",
                                  "reason": "not declared in the manifest; skipped"})
            return None
        if f.state == FileState.COMPLETE:
            self.skipped.append(name)
            return None
        if size != f.size:
            self.problems.append({"file": name, "field": "archive",
                                  "reason": f"entry has {size} bytes, the manifest declares {f.size}"})
            return None
        return name

    def check_inflated(self, inflated: int, consumed: int) -> None:
        """Every byte a compressed tar inflates to passes here (``consumed``: compressed)."""
        if inflated > self.max_ratio * max(consumed, 1) + SLACK:
            raise self.reject(413, f"archive expands more than {self.max_ratio:g}× "
                              "(archive bomb?)")
        if inflated > self.claimed + SLACK + HEADER_ALLOWANCE * self.entries:
            raise self.reject(413, "archive inflates to more bytes than its entries declare "
                              "(archive bomb?)")

    def write(self, name: str, size: int, read: Callable[[int], bytes]) -> None:
        """Stage an entry: its bytes to a file of this request's own, hashed on the way."""
        f = self.files[name]
        dest = (captures.upload_dir(self.services, self.capture_id)
                / f"archive-{self.stage_id}-{f.id}{PurePosixPath(name).suffix.lower()}")
        try:
            n, digest = _copy(read, size, dest)
        except BaseException:
            dest.unlink(missing_ok=True)
            raise
        if n > size:
            dest.unlink(missing_ok=True)
            raise self.reject(413, f"entry {name!r} expands beyond its declared size "
                              "(archive bomb?)", name)
        if n != size or digest != f.sha256:
            dest.unlink(missing_ok=True)
            self.problems.append({"file": name, "field": "archive", "reason":
                                  f"entry ended after {n} of {size} bytes" if n != size else
                                  f"entry has sha256 {digest}, the manifest declares "
                                  f"{f.sha256}; skipped"})
            return
        self.staged.append(Staged(name, f, dest, digest))

    def discard(self) -> None:
        """The archive was rejected: nothing it staged is kept."""
        for st in self.staged:
            st.path.unlink(missing_ok=True)
        self.staged.clear()

    def commit(self) -> None:
        """The archive was read whole: verify and store each staged entry, under the same
        per-file lock a PATCH takes (an entry whose file is being PATCHed is skipped)."""
        staged, self.staged = self.staged, []
        try:
            for st in staged:
                self._store(st)
        finally:  # a stored entry's file was moved into the blob store
            for st in staged:
                st.path.unlink(missing_ok=True)

    def _store(self, st: Staged) -> None:
        with self.services.db.session() as s:
            row = caprepo.get_file(s, self.capture_id, st.file.id)
            part = uploads.part_path(self.services, row)
            if row.state == FileState.COMPLETE:  # a PATCH finished it meanwhile
                self.skipped.append(st.name)
                return
        lock = uploads.try_lock_part(part)
        if lock is None:
            self.problems.append({"file": st.name, "field": "archive", "reason":
                                  "another upload of this file is in progress; entry skipped"})
            return
        try:
            probs = captures.finish_file(self.services, self.capture_id, st.file.id, st.path,
                                         st.sha256)
        except ProblemError as exc:
            self.problems.extend(exc.problems)
            return
        finally:
            lock.close()
        st.file.state = FileState.COMPLETE
        self.accepted.append(st.name)
        self.problems.extend(as_problem(p) for p in probs)

    def result(self) -> ArchiveResult:
        return {"accepted": self.accepted, "already_present": self.skipped,
                "problems": self.problems, "entries": self.entries}


def _copy(read: Callable[[int], bytes], size: int, dest: Path) -> tuple[int, str]:
    """Write what ``read`` gives to ``dest``, stopping one byte past ``size``: (bytes, sha256)."""
    h = hashlib.sha256()
    n = 0
    with open(dest, "wb") as out:
        while n <= size:
            chunk = read(min(CHUNK, size - n + 1))
            if not chunk:
                break
            n += len(chunk)
            h.update(chunk)
            out.write(chunk)
    return n, h.hexdigest()


def _tar_kind(m: tarfile.TarInfo) -> str:
    if m.isdir():
        return "dir"
    if m.isreg():
        return "file"
    if m.issym():
        return "symlink"
    if m.islnk():
        return "hard link"
    if m.ischr() or m.isblk():
        return "device"
    if m.isfifo():
        return "fifo"
    return "special entry"


class Cancelled(Exception):
    """The request that fed this archive has ended (client gone, or an error answered)."""


class QueueReader:
    """A file-like object over chunks arriving in a queue (``None`` ends the stream)."""

    def __init__(self, q: queue.Queue[bytes | None]) -> None:
        self.q = q
        self.buf = b""
        self.eof = False
        self.consumed = 0
        self.cancelled = False

    def read(self, n: int = -1) -> bytes:
        while not self.eof and (n < 0 or len(self.buf) < n):
            if self.cancelled:
                raise Cancelled()
            chunk = self.q.get()
            if chunk is None:
                self.eof = True
            else:
                self.buf += chunk
                self.consumed += len(chunk)
        if self.cancelled:
            raise Cancelled()
        if n < 0:
            out, self.buf = self.buf, b""
        else:
            out, self.buf = self.buf[:n], self.buf[n:]
        return out


MAGIC = {b"\x1f\x8b": "gzip", b"BZh": "bzip2", b"\xfd7zXZ\x00": "xz"}


def _decompressor(kind: str) -> Any:
    if kind == "gzip":
        return zlib.decompressobj(16 + zlib.MAX_WBITS)
    if kind == "bzip2":
        return bz2.BZ2Decompressor()
    return lzma.LZMADecompressor(lzma.FORMAT_XZ)


class Inflater:
    """The plain tar stream of a (gzip, bzip2, xz or un-) compressed one, inflated at most
    ``n`` bytes a read; ``check(inflated, consumed)`` sees every byte it inflates."""

    def __init__(self, src: QueueReader, check: Callable[[int, int], None]) -> None:
        self.src = src
        self.check = check
        self.kind: str | None = None
        self.dec: Any = None
        self.tail = b""  # compressed bytes not yet given to the decompressor
        self.inflated = 0
        self.ended = False  # the last member has ended

    def _sniff(self) -> None:
        self.tail = self.src.read(6)
        self.kind = next((k for m, k in MAGIC.items() if self.tail.startswith(m)), "tar")
        if self.kind != "tar":
            self.dec = _decompressor(self.kind)

    def _next_member(self) -> bool:
        """A member ended: start the next one (``cat a.tar.gz b.tar.gz``, pigz), or say the
        stream is over: no more input, zero padding, or bytes that start no member (which
        tarfile ignores too)."""
        rest = (self.dec.unused_data + self.tail).lstrip(b"\0")
        while len(rest) < 6:
            more = self.src.read(INPUT_CHUNK)
            if not more:
                break
            rest = (rest + more).lstrip(b"\0")
        if not rest.startswith(next(m for m, k in MAGIC.items() if k == self.kind)):
            self.ended, self.tail = True, b""
            return False
        self.tail, self.dec = rest, _decompressor(str(self.kind))
        return True

    def read(self, n: int = -1) -> bytes:
        if self.kind is None:
            self._sniff()
        if self.src.cancelled:
            raise Cancelled()
        n = CHUNK if n < 0 else n
        if self.kind == "tar":
            out, self.tail = self.tail[:n], self.tail[n:]
            out += self.src.read(n - len(out)) if len(out) < n else b""
        else:
            try:
                out = self._inflate(n)
            except (zlib.error, lzma.LZMAError, OSError) as exc:
                raise tarfile.ReadError(f"corrupt {self.kind} stream: {exc}") from None
        self.inflated += len(out)
        self.check(self.inflated, self.src.consumed)
        return out

    def _inflate(self, n: int) -> bytes:
        while True:
            if self.ended or (self.dec.eof and not self._next_member()):
                return b""
            data, self.tail = self.tail, b""
            if self.kind == "gzip":
                data = self.dec.unconsumed_tail + data
            out: bytes = self.dec.decompress(data, n)
            if out:
                return out
            if self.dec.eof or (self.kind == "gzip" and self.dec.unconsumed_tail):
                continue
            self.tail = self.src.read(INPUT_CHUNK)
            if not self.tail:
                raise EOFError(f"the {self.kind} stream ends early")


def extract_tar(ex: Extraction, reader: QueueReader) -> ArchiveResult:
    stream = Inflater(reader, ex.check_inflated)
    try:
        # typeshed's file object also has write/tell/seek, which stream mode ("r|") never calls
        tf = tarfile.open(fileobj=stream, mode="r|", bufsize=CHUNK)  # type: ignore[call-overload]
    except tarfile.TarError as exc:
        raise ex.reject(422, f"not a readable tar archive: {exc}") from None
    except EOFError:
        raise ex.reject(422, "not a readable tar archive: it ends early") from None
    try:
        for m in tf:
            name = ex.entry(m.name, _tar_kind(m), m.size)
            fobj: IO[bytes] | None = tf.extractfile(m) if name is not None else None
            if name is not None and fobj is not None:
                ex.write(name, m.size, fobj.read)
    except (tarfile.TarError, EOFError) as exc:
        raise ex.reject(422, f"archive is truncated or corrupt: {exc}") from None
    finally:
        tf.close()
    ex.commit()
    return ex.result()


class TarStream:
    """A tar extracted on a thread of its own while the request body streams in.

    The request feeds it with ``feed`` and ends it with ``close``; ``close`` also cancels
    it when the request ends early, and returns only when the thread has ended, so no
    extraction outlives its request."""

    def __init__(self, ex: Extraction, name: str) -> None:
        self.ex = ex
        self.q: queue.Queue[bytes | None] = queue.Queue(maxsize=8)
        self.reader = QueueReader(self.q)
        self.outcome: ArchiveResult | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.outcome = extract_tar(self.ex, self.reader)
        except BaseException as exc:  # handed to the request, which raises it
            self.ex.discard()
            self.error = exc

    @property
    def done(self) -> bool:
        return not self.thread.is_alive()

    async def feed(self, chunk: bytes | None) -> None:
        """Queue a chunk (``None``: the end) once there is room, or drop it if the
        extraction has already ended."""
        while not self.done:
            try:
                self.q.put_nowait(chunk)
                return
            except queue.Full:
                await asyncio.sleep(0.002)

    def cancel(self) -> None:
        """Stop the extraction at its next read; what is queued is dropped."""
        self.reader.cancelled = True
        while True:
            try:
                self.q.get_nowait()
            except queue.Empty:
                break
        self.q.put_nowait(None)  # only the request puts: after the drain there is room

    def abort(self) -> None:
        """Cancel, and wait (a bounded while) for the thread to end."""
        self.cancel()
        self.thread.join(30)

    async def close(self, *, complete: bool) -> ArchiveResult:
        """End the stream (cancelled unless the body arrived ``complete``), wait for the
        thread, and return its result or raise its error (``Cancelled`` if it was
        cancelled before the archive ended)."""
        try:
            if complete:
                await self.feed(None)
            else:
                self.cancel()
            await asyncio.to_thread(self.thread.join)
        except BaseException:  # this request is being cancelled: stop the thread first
            self.abort()
            raise
        if self.error is not None:
            raise self.error
        assert self.outcome is not None
        return self.outcome


def extract_zip(ex: Extraction, path: Path) -> ArchiveResult:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ex.reject(422, f"not a readable zip archive: {exc}") from None
    try:
        with zf:
            _extract_zip(ex, zf)
    except BaseException:
        ex.discard()
        raise
    ex.commit()
    return ex.result()


def _extract_zip(ex: Extraction, zf: zipfile.ZipFile) -> None:
    infos = zf.infolist()
    if len(infos) > ex.max_entries:
        raise ex.reject(413, f"more than {ex.max_entries} entries")
    total = 0
    for info in infos:  # every entry is checked before anything is extracted
        mode = info.external_attr >> 16
        if safe_name(info.filename) is None:
            raise ex.reject(422, f"unsafe entry path {info.filename!r} (absolute, '..' or "
                            "backslash)", info.filename)
        if stat.S_ISLNK(mode):
            raise ex.reject(422, f"entry {info.filename!r} is a symlink; only regular files "
                            "are allowed", info.filename)
        if stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):
            raise ex.reject(422, f"entry {info.filename!r} is a special file", info.filename)
        if info.file_size > ex.max_ratio * max(info.compress_size, 1) + (1 << 16):
            raise ex.reject(413, f"entry {info.filename!r} expands "
                            f"{info.file_size / max(info.compress_size, 1):.0f}× "
                            "(archive bomb?)", info.filename)
        total += info.file_size
    if total > ex.budget:
        raise ex.reject(413, f"archive holds {total} bytes, more than the capture declares")
    names = [safe_name(i.filename) for i in infos]
    dup = {n for n in names if names.count(n) > 1 and n}
    if dup:
        raise ex.reject(422, f"duplicate entry {sorted(dup)[0]!r}", sorted(dup)[0])
    for info in infos:  # undeclared entries are never read: a zip has random access
        name = ex.entry(info.filename, "dir" if info.is_dir() else "file", info.file_size)
        if name is None:
            continue
        try:
            with zf.open(info) as fobj:
                ex.write(name, info.file_size, fobj.read)
        except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError) as exc:
            ex.problems.append({"file": name, "field": "archive",
                                "reason": f"entry is corrupt: {exc}"})


def new_extraction(services: Services, capture_id: str) -> Extraction:
    with services.db.session() as s:
        cap = caprepo.get_capture(s, capture_id)
        if cap.state != CaptureState.UPLOADING:
            raise ProblemError(409, f"capture is already {cap.state}")
        files = {f.path: DeclaredFile(f.id, f.size, f.sha256, f.state) for f in cap.files}
    st = services.settings
    return Extraction(services, capture_id, files, st.max_archive_entries, st.max_archive_ratio)
