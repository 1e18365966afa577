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

from storage.blobs import BlobNotFound, DigestMismatch, FileBlobStore, SizeLimitExceeded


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
