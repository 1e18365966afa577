"""Content-addressed blob store.

A blob is named by the sha256 of its bytes. Writes stream into a temporary file
in the store's own ``tmp/`` folder (same file system), are fsynced, and only
then renamed to their real name, so a crash at any moment leaves either the
whole blob or nothing under ``sha256/``; stale temporaries are swept by
:meth:`FileBlobStore.sweep_tmp`. Two writers of the same content both succeed:
the rename is atomic and the bytes are identical. A blob's mtime is when it was
last installed or touched; ``storage/gc.py`` removes blobs no row refers to.

A *tree* is a folder stored whole (a zarr store: the texel map, the sample store),
named by :func:`tree_digest`, a hash of every file's relative path, size and content
(never of mtimes). :class:`BlobStore` is the type the rest of matacq uses; a consumer
that needs a file-system path (a ``FileResponse``, a symlink, zarr) asks for it with
:meth:`BlobStore.local_path` or :meth:`BlobStore.tree_path`, the one local capability.
"""

from __future__ import annotations

import contextlib
import hashlib
import mmap
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Protocol

CHUNK = 1 << 20
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


class BlobError(Exception):
    """Base class of blob store errors."""


class DigestMismatch(BlobError):
    def __init__(self, expected: str, actual: str) -> None:
        super().__init__(f"sha256 mismatch: expected {expected}, got {actual}")
        self.expected = expected
        self.actual = actual


class SizeLimitExceeded(BlobError):
    def __init__(self, limit: int) -> None:
        super().__init__(f"blob exceeds the size limit of {limit} bytes")
        self.limit = limit


class BlobNotFound(BlobError, KeyError):
    pass


@dataclass(frozen=True)
class BlobRef:
    sha256: str
    size: int


def check_digest(sha256: str) -> str:
    digest = sha256.lower()
    if not _HEX64.match(digest):
        raise ValueError(f"not a sha256 hex digest: {sha256!r}")
    return digest


@dataclass(frozen=True)
class StoredItem:
    """A blob or tree the store holds, for the garbage collector."""

    sha256: str
    mtime: float


def tree_digest(root: Path) -> BlobRef:
    """The content hash of a folder: sha256 over ``path\\0size\\0sha256(bytes)\\n`` of each
    regular file, in the order of their relative POSIX paths; ``size`` is the total.

    Files are streamed (memory stays at one chunk plus the listing); symbolic links and
    anything but files and folders are refused, so a tree cannot reach outside itself."""
    root = Path(root)
    if not root.is_dir() or root.is_symlink():
        raise BlobError(f"{root} is not a folder")
    files: list[tuple[str, Path]] = []
    for top, dirs, names in os.walk(root):
        for name in [*dirs, *names]:
            p = Path(top) / name
            if p.is_symlink():
                raise BlobError(f"{p} is a symbolic link: a tree holds files only")
        for name in names:
            p = Path(top) / name
            if not p.is_file():
                raise BlobError(f"{p} is not a regular file")
            files.append((p.relative_to(root).as_posix(), p))
    files.sort()
    h = hashlib.sha256()
    total = 0
    for rel, p in files:
        with open(p, "rb") as f:
            digest, size = _sha256_of(f)
        total += size
        h.update(f"{rel}\0{size}\0{digest}\n".encode())
    return BlobRef(h.hexdigest(), total)


def _sha256_of(f: BinaryIO) -> tuple[str, int]:
    """(hex sha256, bytes) of what is left to read in ``f``, a chunk at a time."""
    h = hashlib.sha256()
    size = 0
    while chunk := f.read(CHUNK):
        h.update(chunk)
        size += len(chunk)
    return h.hexdigest(), size


def artifact_tree(blobs: BlobStore, data_dir: Path, sha256: str,
                  meta: Mapping[str, object] | None) -> Path:
    """The folder of a tree artifact: in the store, or, for one published before trees
    moved into the store, where its ``meta["path"]`` (relative to ``data_dir``) says;
    :class:`BlobNotFound` when neither holds it."""
    try:
        return blobs.tree_path(sha256)
    except BlobNotFound:
        legacy = (meta or {}).get("path")
        if isinstance(legacy, str) and legacy and (data_dir / legacy).is_dir():
            return data_dir / legacy
        raise


class BlobStore(Protocol):
    """What the rest of matacq needs from blob storage (blobs and trees, by digest)."""

    def put_stream(
        self, chunks: Iterable[bytes], expected_sha256: str | None = None, max_size: int | None = None
    ) -> BlobRef: ...

    def put_bytes(self, data: bytes) -> BlobRef: ...

    def put_file(self, path: Path, expected_sha256: str | None = None) -> BlobRef: ...

    def exists(self, sha256: str) -> bool: ...

    def size(self, sha256: str) -> int: ...

    def open(self, sha256: str) -> BinaryIO: ...

    def iter_chunks(self, sha256: str, chunk_size: int = CHUNK) -> Iterator[bytes]: ...

    def touch(self, sha256: str) -> bool: ...

    def local_path(self, sha256: str) -> Path:
        """A local file holding the blob's bytes, for consumers that need a path."""
        ...

    def adopt(self, path: Path, sha256: str) -> BlobRef:
        """Move in a file whose digest the caller computed while writing it."""
        ...

    def put_tree(self, path: Path) -> BlobRef:
        """Move the folder ``path`` into the store, named by :func:`tree_digest`."""
        ...

    def tree_path(self, sha256: str) -> Path:
        """The stored tree's folder (read it, never write it); BlobNotFound if absent."""
        ...

    def delete(self, sha256: str) -> bool: ...

    def stored(self) -> Iterator[StoredItem]:
        """Every blob and tree the store holds."""
        ...

    def remove_stale(self, sha256: str, cutoff: float) -> int | None:
        """Remove a blob or tree last installed before ``cutoff`` (epoch seconds); the
        bytes freed, or None when it is gone or newer (installed again meanwhile)."""
        ...

    def sweep_tmp(self, older_than_s: float = 3600.0) -> int: ...

    def check(self) -> None: ...

    def describe(self) -> str:
        """Where the store keeps its bytes, for people (health checks, logs)."""
        ...


class BlobWriter:
    """Incremental writer: ``write()`` chunks, then ``commit()``; ``abort()`` on failure."""

    def __init__(self, store: FileBlobStore, max_size: int | None = None) -> None:
        self._store = store
        self._max = max_size
        fd, name = tempfile.mkstemp(dir=store.tmp_dir, prefix="w-", suffix=".part")
        self._file = os.fdopen(fd, "wb")
        self.tmp_path = Path(name)
        self._hash = hashlib.sha256()
        self.size = 0
        self._done = False

    def write(self, data: bytes | memoryview) -> None:
        self.size += len(data)
        if self._max is not None and self.size > self._max:
            self.abort()
            raise SizeLimitExceeded(self._max)
        self._hash.update(data)
        self._file.write(data)

    def commit(self, expected_sha256: str | None = None) -> BlobRef:
        digest = self._hash.hexdigest()
        if expected_sha256 is not None and check_digest(expected_sha256) != digest:
            self.abort()
            raise DigestMismatch(expected_sha256.lower(), digest)
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._store._install(self.tmp_path, digest)
        self._done = True
        return BlobRef(digest, self.size)

    def abort(self) -> None:
        if self._done:
            return
        self._done = True
        with contextlib.suppress(OSError):
            self._file.close()
        with contextlib.suppress(FileNotFoundError):
            self.tmp_path.unlink()

    def __enter__(self) -> BlobWriter:
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        if not self._done:
            self.abort()


class FileBlobStore:
    """Blobs as files under ``root/sha256/ab/cd/<digest>``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.tmp_dir = self.root / "tmp"
        self.objects = self.root / "sha256"
        self.trees = self.root / "trees"
        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        self.objects.mkdir(parents=True, exist_ok=True)
        self.trees.mkdir(parents=True, exist_ok=True)

    def path(self, sha256: str) -> Path:
        d = check_digest(sha256)
        return self.objects / d[:2] / d[2:4] / d

    def local_path(self, sha256: str) -> Path:
        return self.path(sha256)

    def _tree_dir(self, sha256: str) -> Path:
        d = check_digest(sha256)
        return self.trees / d[:2] / d[2:4] / d

    def put_tree(self, path: Path) -> BlobRef:
        """Hash the folder and move it in (``trees/ab/cd/<digest>/``); if that tree is
        stored already, the folder is removed and the stored one touched. A folder on
        another file system is copied into ``tmp/`` first, so the install stays a rename."""
        path = Path(path)
        ref = tree_digest(path)
        dest = self._tree_dir(ref.sha256)
        dest.parent.mkdir(parents=True, exist_ok=True)
        if dest.is_dir():
            shutil.rmtree(path)
            os.utime(dest)
            return ref
        src = path
        if os.stat(path).st_dev != os.stat(self.tmp_dir).st_dev:
            src = Path(tempfile.mkdtemp(dir=self.tmp_dir, prefix="t-")) / "tree"
            shutil.copytree(path, src, symlinks=True)
        os.utime(src)  # a tree's mtime says when it was last installed, as a blob's
        try:
            os.replace(src, dest)
        except OSError:
            if not dest.is_dir():
                raise
            shutil.rmtree(src)  # another writer installed the same tree first
        if src != path:
            shutil.rmtree(path)
            with contextlib.suppress(OSError):
                src.parent.rmdir()
        _fsync_dir(dest.parent)
        return ref

    def tree_path(self, sha256: str) -> Path:
        d = self._tree_dir(sha256)
        if not d.is_dir():
            raise BlobNotFound(sha256)
        return d

    def writer(self, max_size: int | None = None) -> BlobWriter:
        return BlobWriter(self, max_size)

    def _install(self, tmp: Path, digest: str) -> None:
        dest = self.path(digest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.utime(tmp)  # a blob's mtime says when it was last installed (storage/gc.py)
        os.replace(tmp, dest)
        _fsync_dir(dest.parent)

    def touch(self, sha256: str) -> bool:
        """Mark a stored blob as just used (a new row is about to refer to it), so the
        garbage collector's grace period covers it; False if it is not stored."""
        for p in (self.path(sha256), self._tree_dir(sha256)):
            with contextlib.suppress(FileNotFoundError):
                os.utime(p)
                return True
        return False

    def put_stream(
        self, chunks: Iterable[bytes], expected_sha256: str | None = None, max_size: int | None = None
    ) -> BlobRef:
        with self.writer(max_size) as w:
            for chunk in chunks:
                w.write(chunk)
            return w.commit(expected_sha256)

    def put_bytes(self, data: bytes) -> BlobRef:
        return self.put_stream([data])

    def put_file(self, path: Path, expected_sha256: str | None = None) -> BlobRef:
        """Hash ``path`` and move it into the store (it must be on the same file system)."""
        with open(path, "rb") as f:
            digest, size = _sha256_of(f)
            os.fsync(f.fileno())
        if expected_sha256 is not None and check_digest(expected_sha256) != digest:
            raise DigestMismatch(expected_sha256.lower(), digest)
        self._install(Path(path), digest)
        return BlobRef(digest, size)

    def adopt(self, path: Path, sha256: str) -> BlobRef:
        """Move a file whose digest the caller has just computed while writing it."""
        digest = check_digest(sha256)
        size = Path(path).stat().st_size
        with open(path, "rb") as f:
            os.fsync(f.fileno())
        self._install(Path(path), digest)
        return BlobRef(digest, size)

    def exists(self, sha256: str) -> bool:
        return self.path(sha256).is_file()

    def size(self, sha256: str) -> int:
        try:
            return self.path(sha256).stat().st_size
        except FileNotFoundError:
            raise BlobNotFound(sha256) from None

    def open(self, sha256: str) -> BinaryIO:
        try:
            return open(self.path(sha256), "rb")
        except FileNotFoundError:
            raise BlobNotFound(sha256) from None

    def iter_chunks(self, sha256: str, chunk_size: int = CHUNK) -> Iterator[bytes]:
        with self.open(sha256) as f:
            while chunk := f.read(chunk_size):
                yield chunk

    @contextlib.contextmanager
    def mmap(self, sha256: str) -> Iterator[mmap.mmap]:
        """A read-only memory map of a blob (empty blobs cannot be mapped)."""
        with self.open(sha256) as f:
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            try:
                yield mm
            finally:
                mm.close()

    def delete(self, sha256: str) -> bool:
        """Remove a blob, or a tree of that digest; False if neither is stored."""
        try:
            self.path(sha256).unlink()
            return True
        except FileNotFoundError:
            pass
        tree = self._tree_dir(sha256)
        if tree.is_dir():
            shutil.rmtree(tree, ignore_errors=True)
            return True
        return False

    def stored(self) -> Iterator[StoredItem]:
        for top, _dirs, files in os.walk(self.objects):
            for name in files:
                if _HEX64.match(name):
                    with contextlib.suppress(FileNotFoundError):
                        yield StoredItem(name, os.stat(os.path.join(top, name)).st_mtime)
        for top, dirs, _files in os.walk(self.trees):
            if top.count(os.sep) - str(self.trees).count(os.sep) == 2:  # trees/ab/cd
                for name in dirs:
                    if _HEX64.match(name):
                        with contextlib.suppress(FileNotFoundError):
                            yield StoredItem(name, os.stat(os.path.join(top, name)).st_mtime)
                dirs.clear()  # never walk into a tree

    def remove_stale(self, sha256: str, cutoff: float) -> int | None:
        for p in (self.path(sha256), self._tree_dir(sha256)):
            try:
                st = os.stat(p)
            except FileNotFoundError:
                continue
            if st.st_mtime >= cutoff:  # installed again meanwhile (same bytes, new use)
                return None
            if p.is_dir():
                size = _tree_size(p)
                shutil.rmtree(p, ignore_errors=True)
                return size
            try:
                os.unlink(p)
            except FileNotFoundError:
                return None
            return st.st_size
        return None

    def sweep_tmp(self, older_than_s: float = 3600.0) -> int:
        """Remove temporaries left by crashed writers; returns how many were removed."""
        cutoff = time.time() - older_than_s
        removed = 0
        for p in self.tmp_dir.iterdir():
            with contextlib.suppress(FileNotFoundError):
                if p.stat().st_mtime < cutoff:
                    p.unlink()
                    removed += 1
        return removed

    def check(self) -> None:
        """Raise if the store cannot be written (used by /healthz)."""
        with self.writer() as w:
            w.write(b"")
            w.abort()
        if not os.access(self.objects, os.W_OK):
            raise BlobError(f"{self.objects} is not writable")

    def describe(self) -> str:
        return str(self.root)


def _tree_size(path: Path) -> int:
    total = 0
    for top, _dirs, files in os.walk(path):
        for name in files:
            with contextlib.suppress(FileNotFoundError):
                total += os.lstat(os.path.join(top, name)).st_size
    return total


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
