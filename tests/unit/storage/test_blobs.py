from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from storage.blobs import (
    BlobError,
    BlobNotFound,
    BlobStore,
    DigestMismatch,
    FileBlobStore,
    SizeLimitExceeded,
    tree_digest,
)


def digest(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def test_put_stream_is_content_addressed(tmp_path: Path) -> None:
    store = FileBlobStore(tmp_path)
    data = os.urandom(3 << 20)
    ref = store.put_stream(data[i : i + 65536] for i in range(0, len(data), 65536))
    assert ref.sha256 == digest(data) and ref.size == len(data)
    assert store.path(ref.sha256).read_bytes() == data
    assert b"".join(store.iter_chunks(ref.sha256)) == data
    with store.mmap(ref.sha256) as mm:
        assert mm[:100] == data[:100] and len(mm) == len(data)
    assert list(store.tmp_dir.iterdir()) == []


def test_digest_mismatch_leaves_nothing(tmp_path: Path) -> None:
    store = FileBlobStore(tmp_path)
    with pytest.raises(DigestMismatch) as e:
        store.put_stream([b"abc"], expected_sha256="0" * 64)
    assert e.value.actual == digest(b"abc")
    assert not store.exists(digest(b"abc"))
    assert list(store.tmp_dir.iterdir()) == []


def test_size_limit(tmp_path: Path) -> None:
    store = FileBlobStore(tmp_path)
    with pytest.raises(SizeLimitExceeded):
        store.put_stream([b"x" * 10, b"y" * 10], max_size=15)
    assert list(store.tmp_dir.iterdir()) == []


def test_interrupted_write_leaves_no_blob(tmp_path: Path) -> None:
    store = FileBlobStore(tmp_path)

    def chunks():  # type: ignore[no-untyped-def]
        yield b"a" * 1000
        raise ConnectionResetError("client went away")

    with pytest.raises(ConnectionResetError):
        store.put_stream(chunks())
    assert list(store.objects.rglob("*")) == []
    assert list(store.tmp_dir.iterdir()) == []


def test_killed_writer_leaves_only_a_temporary_that_is_swept(tmp_path: Path) -> None:
    """A writer killed with SIGKILL mid-write never leaves a blob under a real name."""
    code = (
        "import sys, time; from storage.blobs import FileBlobStore\n"
        f"s = FileBlobStore({str(tmp_path)!r}); w = s.writer()\n"
        "w.write(b'x' * 4096); w._file.flush(); print('writing', flush=True); time.sleep(60)\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None and p.stdout.readline().strip() == "writing"
    p.send_signal(signal.SIGKILL)
    p.wait(10)
    store = FileBlobStore(tmp_path)
    assert [q for q in store.objects.rglob("*") if q.is_file()] == []
    assert len(list(store.tmp_dir.iterdir())) == 1
    assert store.sweep_tmp(older_than_s=0) == 1
    assert list(store.tmp_dir.iterdir()) == []


def test_concurrent_writers_of_same_content(tmp_path: Path) -> None:
    store = FileBlobStore(tmp_path)
    data = os.urandom(1 << 20)
    refs = []
    errors = []

    def put() -> None:
        try:
            refs.append(store.put_stream(data[i : i + 4096] for i in range(0, len(data), 4096)))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=put) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert {r.sha256 for r in refs} == {digest(data)}
    assert store.path(digest(data)).read_bytes() == data
    assert list(store.tmp_dir.iterdir()) == []


def test_put_file_moves_and_verifies(tmp_path: Path) -> None:
    store = FileBlobStore(tmp_path / "store")
    src = store.tmp_dir / "incoming"
    src.write_bytes(b"hello")
    with pytest.raises(DigestMismatch):
        store.put_file(src, "f" * 64)
    ref = store.put_file(src, digest(b"hello"))
    assert not src.exists() and store.size(ref.sha256) == 5


def test_missing_blob_and_bad_digest(tmp_path: Path) -> None:
    store = FileBlobStore(tmp_path)
    with pytest.raises(BlobNotFound):
        store.open("a" * 64)
    with pytest.raises(ValueError):
        store.path("../../etc/passwd")
    assert store.delete("a" * 64) is False
    ref = store.put_bytes(b"z")
    assert store.delete(ref.sha256) and not store.exists(ref.sha256)


def test_sweep_keeps_fresh_temporaries(tmp_path: Path) -> None:
    store = FileBlobStore(tmp_path)
    w = store.writer()
    w.write(b"in progress")
    assert store.sweep_tmp(older_than_s=3600) == 0
    old = time.time() - 7200
    os.utime(w.tmp_path, (old, old))
    assert store.sweep_tmp(older_than_s=3600) == 1
    w.abort()


def _tree(root: Path) -> Path:
    (root / "c" / "0").mkdir(parents=True)
    (root / ".zattrs").write_text('{"format": "x"}')
    (root / "c" / "0" / "0").write_bytes(os.urandom(3 << 20))  # more than one read chunk
    (root / "c" / "0" / "1").write_bytes(b"")
    return root


def test_tree_digest_hashes_content_not_mtimes(tmp_path: Path) -> None:
    tree = _tree(tmp_path / "t")
    ref = tree_digest(tree)
    assert ref.size == (3 << 20) + len('{"format": "x"}')
    for p in tree.rglob("*"):
        os.utime(p, (1.0, 1.0))
    assert tree_digest(tree) == ref  # mtimes are not content
    big = tree / "c" / "0" / "0"
    data = bytearray(big.read_bytes())
    data[(2 << 20) + 7] ^= 1  # one bit of one byte, past the first chunk
    big.write_bytes(bytes(data))
    assert tree_digest(tree).sha256 != ref.sha256 and tree_digest(tree).size == ref.size
    data[(2 << 20) + 7] ^= 1
    big.write_bytes(bytes(data))
    assert tree_digest(tree) == ref
    (tree / "c" / "0" / "1").rename(tree / "c" / "0" / "2")  # a name is content too
    assert tree_digest(tree).sha256 != ref.sha256


def test_tree_digest_refuses_links(tmp_path: Path) -> None:
    tree = _tree(tmp_path / "t")
    (tree / "link").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(BlobError, match="symbolic link"):
        tree_digest(tree)


def test_put_tree_moves_the_folder_in(tmp_path: Path) -> None:
    store: BlobStore = FileBlobStore(tmp_path / "blobs")
    tree = _tree(tmp_path / "jobs" / "t")
    files = {p.relative_to(tree).as_posix(): p.read_bytes() for p in tree.rglob("*")
             if p.is_file()}
    ref = store.put_tree(tree)
    assert ref == tree_digest(store.tree_path(ref.sha256)) and not tree.exists()
    stored = store.tree_path(ref.sha256)
    assert {p.relative_to(stored).as_posix(): p.read_bytes() for p in stored.rglob("*")
            if p.is_file()} == files
    assert [i.sha256 for i in store.stored()] == [ref.sha256]
    again = _tree(tmp_path / "jobs" / "u")  # other bytes: another tree
    other = store.put_tree(again)
    assert other.sha256 != ref.sha256
    for rel, data in files.items():  # the same bytes again: stored once, source removed
        (tmp_path / "v" / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "v" / rel).write_bytes(data)
    assert store.put_tree(tmp_path / "v") == ref and not (tmp_path / "v").exists()
    assert store.remove_stale(ref.sha256, time.time() - 60) is None  # just installed
    assert store.remove_stale(ref.sha256, time.time() + 60) == ref.size
    with pytest.raises(BlobNotFound):
        store.tree_path(ref.sha256)
    assert store.delete(other.sha256) and not store.delete(other.sha256)
