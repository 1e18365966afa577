"""The tus state machine (service/uploads.py) driven directly: no HTTP, real files, and for
:func:`uploads.patch` a real service on SQLite."""

from __future__ import annotations

import asyncio
import base64
import hashlib
import json
from collections.abc import AsyncIterator, Coroutine, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TypeVar

import pytest

from service import captures, uploads
from service.services import Services
from service.settings import Settings
from storage import captures as caprepo
from tests.support.captures import tiny_capture

T = TypeVar("T")


def arun(coro: Coroutine[object, object, T]) -> T:
    """``asyncio.run`` in a thread of its own: the browser tests' sync Playwright leaves an
    event loop running in the main thread, where ``asyncio.run`` refuses to start."""
    with ThreadPoolExecutor(1) as pool:
        return pool.submit(asyncio.run, coro).result()

DATA = bytes(range(256)) * 40  # 10 240 bytes


@pytest.fixture(autouse=True)
def _fresh_hashers(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(uploads, "_hashers", {})
    monkeypatch.setattr(uploads, "WRITE_BUFFER", 1000)  # several batches: double buffering runs


def run(upload: uploads.PartUpload, chunks: list[bytes], *, cut: bool = False) -> uploads.Phase:
    async def go() -> uploads.Phase:
        for c in chunks:
            await upload.feed(c)
        return await upload.end(cut=cut)

    with upload:
        return arun(go())


def open_part(path: Path, offset: int, size: int = len(DATA),
              checksum: uploads.Checksum | None = None) -> uploads.PartUpload:
    return arun(uploads.PartUpload.open(path, 7, size, offset, checksum))


def pieces(data: bytes, n: int = 700) -> list[bytes]:
    return [data[i:i + n] for i in range(0, len(data), n)]


def sha(data: bytes, algo: str = "sha256") -> uploads.Checksum:
    return uploads.Checksum(algo, hashlib.new(algo, data).digest())


@pytest.mark.parametrize("carried", [True, False], ids=["digest-carried", "digest-from-disk"])
def test_resume_appends_at_the_offset_and_the_whole_digest_is_the_files(
        tmp_path: Path, carried: bool) -> None:
    part = tmp_path / "7.exr"
    first = open_part(part, 0)
    assert run(first, pieces(DATA[:4321])) is uploads.Phase.RECEIVED
    assert first.end_offset == 4321 == part.stat().st_size
    if not carried:  # a restart: the next PATCH hashes what is on disk
        uploads._hashers.clear()
    second = open_part(part, 4321)
    assert run(second, pieces(DATA[4321:])) is uploads.Phase.COMPLETE
    assert part.read_bytes() == DATA
    assert second.sha256 == hashlib.sha256(DATA).hexdigest()


def test_a_wrong_offset_is_409_and_says_the_servers(tmp_path: Path) -> None:
    part = tmp_path / "7.exr"
    part.write_bytes(DATA[:100])
    for wrong in (0, 50, 101):
        with pytest.raises(uploads.Refused) as e:
            open_part(part, wrong)
        assert (e.value.status, e.value.offset) == (409, 100)
    assert part.read_bytes() == DATA[:100]
    assert run(open_part(part, 100), [DATA[100:200]]) is uploads.Phase.RECEIVED


def test_a_second_upload_of_the_same_file_is_409_while_the_first_holds_it(tmp_path: Path) -> None:
    part = tmp_path / "7.exr"
    with open_part(part, 0):
        with pytest.raises(uploads.Refused) as e:
            open_part(part, 0)
        assert e.value.status == 409 and "in progress" in e.value.detail
    open_part(part, 0).close()  # released


@pytest.mark.parametrize("algo", sorted(uploads.CHECKSUMS))
def test_a_checksum_mismatch_is_460_and_drops_only_this_patchs_bytes(
        tmp_path: Path, algo: str) -> None:
    part = tmp_path / "7.exr"
    assert run(open_part(part, 0, checksum=sha(DATA[:3000], algo)),
               pieces(DATA[:3000])) is uploads.Phase.RECEIVED
    bad = open_part(part, 3000, checksum=sha(b"something else", algo))
    with pytest.raises(uploads.Refused) as e:
        run(bad, pieces(DATA[3000:6000]))
    assert (e.value.status, e.value.offset) == (460, 3000)
    assert bad.phase is uploads.Phase.DISCARDED and bad.end_offset == 3000
    assert part.read_bytes() == DATA[:3000]
    # the digest carried on is of the kept bytes only: the file still completes correctly
    done = open_part(part, 3000, checksum=sha(DATA[3000:], algo))
    assert run(done, pieces(DATA[3000:])) is uploads.Phase.COMPLETE
    assert done.sha256 == hashlib.sha256(DATA).hexdigest()


def test_a_body_cut_short_with_a_checksum_is_dropped_without_one_kept(tmp_path: Path) -> None:
    part = tmp_path / "7.exr"
    checked = open_part(part, 0, checksum=sha(DATA[:5000]))
    assert run(checked, pieces(DATA[:2000]), cut=True) is uploads.Phase.DISCARDED
    assert part.stat().st_size == 0
    plain = open_part(part, 0)
    assert run(plain, pieces(DATA[:2000]), cut=True) is uploads.Phase.RECEIVED
    assert part.read_bytes() == DATA[:2000]


@pytest.mark.parametrize("offset", [0, 1500])
def test_a_patch_beyond_the_declared_size_is_413_and_drops_its_bytes(
        tmp_path: Path, offset: int) -> None:
    part = tmp_path / "7.exr"
    part.write_bytes(DATA[:offset])
    up = open_part(part, offset, size=4000)
    with pytest.raises(uploads.Refused) as e:
        run(up, pieces(DATA[offset:4001]))  # one byte too many, after batches were written
    assert e.value.status == 413 and e.value.offset is None
    assert up.phase is uploads.Phase.DISCARDED
    assert part.read_bytes() == DATA[:offset]
    with pytest.raises(RuntimeError):  # a refused PATCH takes no more bytes
        arun(up.feed(b"x"))


@pytest.mark.parametrize("header", ["sha256", "sha256 not*base64", "sha256 " + "A" * 3])
def test_a_malformed_checksum_header_is_400(header: str) -> None:
    with pytest.raises(uploads.Refused) as e:
        uploads.Checksum.parse(header)
    assert e.value.status == 400


def test_checksum_header_parsing() -> None:
    digest = hashlib.sha1(b"abc").digest()
    assert uploads.Checksum.parse(f"SHA1 {base64.b64encode(digest).decode()}") == \
        uploads.Checksum("sha1", digest)
    assert uploads.Checksum.parse(None) is None and uploads.Checksum.parse("") is None
    with pytest.raises(uploads.Refused) as e:
        uploads.Checksum.parse(f"crc32 {base64.b64encode(b'1234').decode()}")
    assert e.value.status == 400 and "crc32" in e.value.detail


# --- uploads.patch: lookups, recording and completion on a real service ------------------------

@pytest.fixture
def service(tmp_path: Path) -> Iterator[Services]:
    svc = Services.open(Settings(data_dir=tmp_path / "data"), executor=False)
    try:
        yield svc
    finally:
        svc.close()


async def body(chunks: list[bytes], *, cut: bool = False) -> AsyncIterator[bytes]:
    for c in chunks:
        yield c
    if cut:
        raise uploads.BodyCut


def test_patch_resumes_records_and_completes_a_declared_file(
        service: Services, tmp_path: Path) -> None:
    manifest = tiny_capture(tmp_path / "cap", n_views=1, n_lights=1)
    cap = captures.create_capture(service, json.dumps(manifest).encode())
    row = cap.files[0]
    data = (tmp_path / "cap" / row.path).read_bytes()
    cut = len(data) // 2

    first = arun(uploads.patch(service, cap.id, row.id, 0, body(pieces(data[:cut]), cut=True)))
    assert first == uploads.Patched(cut, uploads.Phase.RECEIVED)
    assert uploads.resume_offset(service, cap.id, row.id) == (cut, len(data))
    with pytest.raises(uploads.Refused) as e:  # the client's retry from 0 is told where to go on
        arun(uploads.patch(service, cap.id, row.id, 0, body([data])))
    assert (e.value.status, e.value.offset) == (409, cut)
    with pytest.raises(uploads.Refused) as e:
        arun(uploads.patch(service, cap.id, row.id, cut, body([]), length=len(data)))
    assert e.value.status == 413

    done = arun(uploads.patch(service, cap.id, row.id, cut, body(pieces(data[cut:])),
                                     checksum=sha(data[cut:])))
    assert done == uploads.Patched(len(data), uploads.Phase.COMPLETE)
    with service.db.session() as s:
        stored = caprepo.get_file(s, cap.id, row.id)
        assert (stored.state, stored.received, stored.problems) == ("complete", len(data), [])
    assert service.blobs.size(row.sha256) == len(data)
    with pytest.raises(uploads.Refused) as e:
        arun(uploads.patch(service, cap.id, row.id, len(data), body([b"x"])))
    assert (e.value.status, e.value.offset) == (409, len(data))
    with pytest.raises(uploads.Refused) as e:
        arun(uploads.patch(service, cap.id, row.id + 1000, 0, body([b"x"])))
    assert e.value.status == 404
