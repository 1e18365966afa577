"""Archive uploads (tar, tar.gz/bz2/xz, zip) extracted into a capture's declared files.

Tar archives are extracted while they stream in: the request body feeds a
reader thread through a small bounded queue, so memory stays bounded whatever
the archive size. Zip keeps its directory at the end, so a zip is spooled to
disk first and every entry is checked before any is extracted.

Rejected outright: absolute paths, ``..``, backslashes, symlinks, hard links,
devices and other special entries, duplicate names, more entries than
``MATACQ_MAX_ARCHIVE_ENTRIES``, and bombs (an entry or stream that expands by
more than ``MATACQ_MAX_ARCHIVE_RATIO``, or more bytes than the capture declares).
Entries the manifest does not declare, or whose size or digest disagree with
it, are reported as problems and skipped; the others are kept.
"""

from __future__ import annotations

import hashlib
import queue
import stat
import tarfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import IO, Any

from acquisition.manifest import nfc
from service import captures
from service.errors import ProblemError
from service.services import Services
from storage import captures as caprepo

CHUNK = 1 << 20
SLACK = 16 << 20  # headers, padding and directories beyond the declared bytes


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
class Extraction:
    services: Services
    capture_id: str
    files: dict[str, Any]  # path -> {id, size, sha256, state}
    max_entries: int
    max_ratio: float
    accepted: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    problems: list[dict[str, Any]] = field(default_factory=list)
    seen: set[str] = field(default_factory=set)
    entries: int = 0
    extracted: int = 0

    @property
    def budget(self) -> int:
        return sum(f["size"] for f in self.files.values()) + SLACK

    def reject(self, status: int, reason: str, name: str | None = None) -> ProblemError:
        return ProblemError(status, f"archive rejected: {reason}",
                            [*self.problems, {"file": name, "field": "archive", "reason": reason}])

    def entry(self, raw: str, kind: str) -> str | None:
        """Check an entry header. Returns the path to extract, or None to skip it."""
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
        f = self.files.get(name)
        if f is None:
            self.problems.append({"file": name, "field": "archive",
                                  "reason": "not declared in the manifest; skipped"})
            return None
        if f["state"] == "complete":
            self.skipped.append(name)
            return None
        return name

    def write(self, name: str, size: int, read: Callable[[int], bytes]) -> None:
        f = self.files[name]
        if size != f["size"]:
            self.problems.append({"file": name, "field": "archive",
                                  "reason": f"entry has {size} bytes, the manifest declares {f['size']}"})
            return
        with self.services.db.session() as s:
            row = caprepo.get_file(s, self.capture_id, f["id"])
        part = captures.part_path(self.services, row)
        lock = captures.try_lock_part(part)  # the same lock a PATCH of this file takes
        if lock is None:
            self.problems.append({"file": name, "field": "archive", "reason":
                                  "another upload of this file is in progress; entry skipped"})
            return
        try:
            self._write(name, f, part, size, read)
        finally:
            lock.close()

    def _write(self, name: str, f: dict[str, Any], part: Path, size: int,
               read: Callable[[int], bytes]) -> None:
        dest = part.with_suffix(".archive" + Path(name).suffix)
        h = hashlib.sha256()
        n = 0
        with open(dest, "wb") as out:
            while True:
                chunk = read(min(CHUNK, size - n + 1))
                if not chunk:
                    break
                n += len(chunk)
                self.extracted += len(chunk)
                if n > size or self.extracted > self.budget:
                    out.close()
                    dest.unlink(missing_ok=True)
                    raise self.reject(413, f"entry {name!r} expands beyond its declared size "
                                      "(archive bomb?)", name)
                h.update(chunk)
                out.write(chunk)
        if n != size:
            dest.unlink(missing_ok=True)
            self.problems.append({"file": name, "field": "archive",
                                  "reason": f"entry ended after {n} of {size} bytes"})
            return
        try:
            probs = captures.finish_file(self.services, self.capture_id, f["id"], dest, h.hexdigest())
        except ProblemError as exc:
            dest.unlink(missing_ok=True)
            self.problems.extend(exc.problems)
            return
        f["state"] = "complete"
        self.accepted.append(name)
        self.problems.extend(probs)

    def result(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "already_present": self.skipped,
                "problems": self.problems, "entries": self.entries}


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


class QueueReader:
    """A file-like object over chunks arriving in a queue (``None`` ends the stream)."""

    def __init__(self, q: queue.Queue[bytes | None]) -> None:
        self.q = q
        self.buf = b""
        self.eof = False
        self.consumed = 0

    def read(self, n: int = -1) -> bytes:
        while not self.eof and (n < 0 or len(self.buf) < n):
            chunk = self.q.get()
            if chunk is None:
                self.eof = True
            else:
                self.buf += chunk
                self.consumed += len(chunk)
        if n < 0:
            out, self.buf = self.buf, b""
        else:
            out, self.buf = self.buf[:n], self.buf[n:]
        return out


def extract_tar(ex: Extraction, reader: QueueReader) -> dict[str, Any]:
    try:
        tf = tarfile.open(fileobj=reader, mode="r|*")  # type: ignore[call-overload]
    except tarfile.TarError as exc:
        raise ex.reject(422, f"not a readable tar archive: {exc}") from None
    try:
        for m in tf:
            name = ex.entry(m.name, _tar_kind(m))
            fobj = tf.extractfile(m) if name is not None else None
            if name is not None and fobj is not None:
                def read(k: int, fobj: IO[bytes] = fobj, entry: str = m.name) -> bytes:
                    data = fobj.read(k)
                    if ex.extracted > ex.max_ratio * max(reader.consumed, 1) + SLACK:
                        raise ex.reject(413, f"archive expands more than {ex.max_ratio:g}× "
                                        "(archive bomb?)", entry)
                    return data
                ex.write(name, m.size, read)
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise ex.reject(422, f"archive is truncated or corrupt: {exc}") from None
    finally:
        tf.close()
    return ex.result()


def extract_zip(ex: Extraction, path: Path) -> dict[str, Any]:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ex.reject(422, f"not a readable zip archive: {exc}") from None
    with zf:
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
        for info in infos:
            name = ex.entry(info.filename, "dir" if info.is_dir() else "file")
            if name is None:
                continue
            try:
                with zf.open(info) as fobj:
                    ex.write(name, info.file_size, fobj.read)
            except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError) as exc:
                ex.problems.append({"file": name, "field": "archive",
                                    "reason": f"entry is corrupt: {exc}"})
    return ex.result()


def new_extraction(services: Services, capture_id: str) -> Extraction:
    with services.db.session() as s:
        cap = caprepo.get_capture(s, capture_id)
        if cap.state != "uploading":
            raise ProblemError(409, f"capture is already {cap.state}")
        files = {f.path: {"id": f.id, "size": f.size, "sha256": f.sha256, "state": f.state}
                 for f in cap.files}
    st = services.settings
    return Extraction(services, capture_id, files, st.max_archive_entries, st.max_archive_ratio)
