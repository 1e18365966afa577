"""Archive uploads refuse bombs cheaply and are all-or-nothing when refused (issue 12).

The bombs are real, valid tar.gz streams built lazily: a few MiB of deflate that declare
and hold GiB of zeros. Deflate output after a full flush depends only on the input that
follows, so one compressed MiB of zeros is repeated; the gzip trailer's CRC of the zeros
comes from the CRC's affine map, squared up, so nothing here inflates or hashes GiB.
"""

from __future__ import annotations

import copy
import gzip
import io
import struct
import tarfile
import threading
import time
import unicodedata
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import PgDatabases
from tests.integration.conftest import Deployment, _settings_env
from tests.integration.test_bad_input import _api, check_body
from tests.support.captures import sha256, tiny_capture

MiB = 1 << 20
GiB = 1 << 30
TAR_GZ = {"content-type": "application/gzip"}


# --- lazy, valid tar.gz bombs ------------------------------------------------------------

Affine = tuple[list[int], int]  # a map c -> const ^ xor of cols[i] for each bit i set in c


def _apply(f: Affine, c: int) -> int:
    cols, const = f
    for i in range(32):
        if c >> i & 1:
            const ^= cols[i]
    return const


def _then(f: Affine, g: Affine) -> Affine:
    """g after f."""
    const = _apply(g, f[1])
    return [_apply(g, col ^ f[1]) ^ const for col in f[0]], const


def crc32_zeros(crc: int, n_mib: int) -> int:
    """``zlib.crc32(bytes(n_mib * MiB), crc)`` without hashing them."""
    zeros = bytes(MiB)
    const = zlib.crc32(zeros, 0)
    step: Affine = ([zlib.crc32(zeros, 1 << i) ^ const for i in range(32)], const)
    while n_mib:
        if n_mib & 1:
            crc = _apply(step, crc)
        step, n_mib = _then(step, step), n_mib >> 1
    return crc


def tar_gz_of_zeros(entries: list[tuple[str, int]]) -> Iterator[bytes]:
    """A tar.gz whose regular-file entries (name, size in MiB) hold zeros, streamed."""
    deflate = zlib.compressobj(9, zlib.DEFLATED, -15)
    crc = length = 0
    yield b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x02\xff"  # gzip header, no name, mtime 0

    def plain(data: bytes) -> bytes:
        nonlocal crc, length
        crc, length = zlib.crc32(data, crc), length + len(data)
        return deflate.compress(data) + deflate.flush(zlib.Z_FULL_FLUSH)

    for name, n_mib in entries:
        info = tarfile.TarInfo(name)
        info.size = n_mib * MiB
        yield plain(info.tobuf(tarfile.GNU_FORMAT))
        if n_mib:
            first = plain(bytes(MiB))
            yield first
            again = deflate.compress(bytes(MiB)) + deflate.flush(zlib.Z_FULL_FLUSH)
            assert again == first  # after a full flush deflate forgets what came before
            for _ in range(n_mib - 1):
                yield again
            crc, length = crc32_zeros(crc, n_mib - 1), length + (n_mib - 1) * MiB
    yield plain(bytes(2 * 512 + 8 * 1024))  # end-of-archive blocks, padded to a record
    yield deflate.flush() + struct.pack("<II", crc, length & 0xFFFFFFFF)


def test_the_lazy_bombs_are_valid_tar_gz() -> None:
    data = b"".join(tar_gz_of_zeros([("a.bin", 3), ("b.bin", 0), ("c.bin", 2)]))
    assert len(data) < 16 << 10
    assert crc32_zeros(12345, 5) == zlib.crc32(bytes(5 * MiB), 12345)
    with tarfile.open(fileobj=io.BytesIO(gzip.decompress(data)), mode="r:") as tf:
        assert [(m.name, m.size) for m in tf] == [("a.bin", 3 * MiB), ("b.bin", 0),
                                                 ("c.bin", 2 * MiB)]
        assert tf.extractfile("c.bin").read() == bytes(2 * MiB)  # type: ignore[union-attr]


# --- a live API on each database ---------------------------------------------------------


@pytest.fixture(scope="module", params=["sqlite", "postgres"])
def dep(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
        ) -> Iterator[Deployment]:
    root = tmp_path_factory.mktemp(f"bombs-{request.param}")
    extra = {}
    if request.param == "postgres":
        pg: PgDatabases = request.getfixturevalue("pg")
        extra["MATACQ_DATABASE_URL"] = pg.get("bombs")
    env = _settings_env(root / "data", **extra)
    d = Deployment(request.param, env, _api(env))
    d.start()
    yield d
    d.stop()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    root = tmp_path_factory.mktemp("bombs-capture")
    return root, tiny_capture(root, n_views=1, n_lights=2)


def archive_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("archive-") and t.is_alive()]


def post_archive(dep: Deployment, cap: dict[str, Any], body: Any) -> tuple[Any, float]:
    t0 = time.monotonic()
    with dep.client(timeout=120) as c:
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=body, headers=TAR_GZ)
    return r, time.monotonic() - t0


def files_of(dep: Deployment, cap: dict[str, Any]) -> dict[str, str]:
    with dep.client() as c:
        return {f["path"]: f["state"] for f in c.get(f"/v1/captures/{cap['id']}").json()["files"]}


@pytest.mark.parametrize("declared", [False, True], ids=["undeclared", "wrong-size"])
def test_a_4_gib_entry_is_refused_from_its_header(dep: Deployment, tiny: tuple[Path, dict],
                                                  declared: bool) -> None:
    """4 MiB of tar.gz holding one 4 GiB entry: 413 at once, nothing inflated, no thread left."""
    _, manifest = tiny
    with dep.client() as c:
        cap = c.post("/v1/captures", json=manifest).json()
    name = manifest["files"][0]["path"] if declared else "images/huge.bin"
    r, took = post_archive(dep, cap, tar_gz_of_zeros([(name, 4096)]))
    assert r.status_code == 413, r.text
    assert f"entry {name!r} declares {4 * GiB} bytes" in check_body(r)
    assert took < 15, f"refusing the bomb took {took:.1f} s"
    assert archive_threads() == []
    assert set(files_of(dep, cap).values()) == {"pending"}


def test_skipped_entries_count_toward_the_ratio_guard(dep: Deployment,
                                                      tiny: tuple[Path, dict]) -> None:
    """An undeclared entry within the capture's declared bytes is skipped, but tarfile must
    inflate it to reach the next header: those bytes count, so 1 GiB of zeros is a bomb."""
    root, manifest = tiny
    m = copy.deepcopy(manifest)
    m["name"] = "big declared"
    m["files"].append({"path": "scan/big.bin", "size": GiB, "sha256": "0" * 64})
    with dep.client() as c:
        cap = c.post("/v1/captures", json=m).json()
    r, took = post_archive(dep, cap, tar_gz_of_zeros([("scan/other.bin", 1024)]))
    assert r.status_code == 413, r.text
    assert "expands more than 200× (archive bomb?)" in check_body(r)
    assert took < 15, f"refusing the bomb took {took:.1f} s"
    assert archive_threads() == []


def _tar_gz(root: Path, names: list[str]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for n in names:
            tf.add(root / n, arcname=n)
    return buf.getvalue()


def test_a_rejected_archive_stores_none_of_its_entries(dep: Deployment,
                                                       tiny: tuple[Path, dict]) -> None:
    """Two good entries, then a duplicate: 422, and the two good ones are not stored."""
    root, manifest = tiny
    names = [f["path"] for f in manifest["files"]]
    m = copy.deepcopy(manifest)
    m["name"] = "all or nothing"
    with dep.client() as c:
        cap = c.post("/v1/captures", json=m).json()
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=_tar_gz(root, [*names, names[0]]),
                   headers=TAR_GZ)
        assert r.status_code == 422, r.text
        assert f"duplicate entry {names[0]!r}" in check_body(r)
        assert set(files_of(dep, cap).values()) == {"pending"}
        assert not any(dep.services.blobs.exists(sha256(root / n)) for n in names)
        staged = Path(dep.services.settings.upload_dir) / cap["id"]
        assert [p.name for p in staged.glob("*") if p.stat().st_size] == []
        # the same entries without the duplicate are all accepted
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=_tar_gz(root, names),
                   headers=TAR_GZ)
        assert r.status_code == 200, r.text
        assert sorted(r.json()["accepted"]) == sorted(names)
        assert set(files_of(dep, cap).values()) == {"complete"}
    assert all(dep.services.blobs.exists(sha256(root / n)) for n in names)
    assert archive_threads() == []


def fresh(tmp_path: Path, seed: int) -> tuple[Path, dict[str, Any]]:
    """A capture whose bytes no earlier test stored (stored bytes are complete at once)."""
    return tmp_path, tiny_capture(tmp_path, n_views=1, n_lights=2, seed=seed)


def test_a_client_that_drops_mid_archive_leaves_no_thread_and_nothing_staged(
        dep: Deployment, tmp_path: Path) -> None:
    root, m = fresh(tmp_path, 101)
    names = [f["path"] for f in m["files"]]
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        for n in names:
            tf.add(root / n, arcname=n)
    data = buf.getvalue()
    cut = data[: len(data) - 1024 - 512]  # every entry but the end-of-archive blocks
    sent = threading.Event()

    def body() -> Iterator[bytes]:
        yield cut
        sent.set()
        time.sleep(0.5)  # the server has read the entries and staged them
        raise ConnectionAbortedError("the client drops")

    with dep.client() as c:
        cap = c.post("/v1/captures", json=m).json()
        with pytest.raises(Exception, match="the client drops"):
            c.post(f"/v1/captures/{cap['id']}/archive", content=body(),
                   headers={"content-type": "application/x-tar"})
    assert sent.is_set()
    deadline = time.monotonic() + 10
    while archive_threads() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert archive_threads() == []
    assert set(files_of(dep, cap).values()) == {"pending"}
    staged = Path(dep.services.settings.upload_dir) / cap["id"]
    assert [p.name for p in staged.glob("archive-*")] == []


def test_a_capture_deleted_during_its_archive_upload_is_404(dep: Deployment,
                                                            tmp_path: Path) -> None:
    root, m = fresh(tmp_path, 102)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        for f in m["files"]:
            tf.add(root / f["path"], arcname=f["path"])
    data = buf.getvalue()
    with dep.client() as c:
        cap = c.post("/v1/captures", json=m).json()
        assert {f["state"] for f in cap["files"]} == {"pending"}

        def body() -> Iterator[bytes]:
            yield data[:1024]  # the first entry's header and some of its bytes
            time.sleep(0.3)
            with dep.client() as c2:
                assert c2.delete(f"/v1/captures/{cap['id']}").status_code == 204
            yield data[1024:]

        r = c.post(f"/v1/captures/{cap['id']}/archive", content=body(),
                   headers={"content-type": "application/x-tar"})
    assert r.status_code == 404, r.text
    assert f"no capture {cap['id']} (deleted during the upload)" in check_body(r)
    assert archive_threads() == []
    assert not (Path(dep.services.settings.upload_dir) / cap["id"]).exists()


def test_nfc_and_nfd_entries_are_one_file_so_a_duplicate(dep: Deployment,
                                                          tiny: tuple[Path, dict]) -> None:
    """café in NFC and in NFD name the same file: the second is a duplicate entry."""
    _, manifest = tiny
    data = b"x"
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        for form in ("NFC", "NFD"):
            info = tarfile.TarInfo(unicodedata.normalize(form, "notes/café.txt"))
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    with dep.client() as c:
        cap = c.post("/v1/captures", json=manifest).json()
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=buf.getvalue(),
                   headers={"content-type": "application/x-tar"})
    assert r.status_code == 422, r.text
    assert "duplicate entry 'notes/café.txt'" in check_body(r)


@pytest.mark.parametrize("mode", ["w:bz2", "w:xz", "w:gz"])
def test_bzip2_xz_and_concatenated_gzip_tars_are_inflated_too(dep: Deployment, tmp_path: Path,
                                                              mode: str) -> None:
    """The service inflates tars itself: each compression, and gzip members back to back
    (as ``cat a.tar.gz b.tar.gz`` or pigz make; then zero padding, as from a tape), still
    fill the declared files."""
    root, m = fresh(tmp_path, {"w:bz2": 103, "w:xz": 104, "w:gz": 105}[mode])
    names = [f["path"] for f in m["files"]]
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tf:
        for n in names:
            tf.add(root / n, arcname=n)
    data = buf.getvalue()
    if mode == "w:gz":  # the same tar split over two gzip members
        plain = gzip.decompress(data)
        data = gzip.compress(plain[:5000]) + gzip.compress(plain[5000:]) + bytes(512)
    with dep.client() as c:
        cap = c.post("/v1/captures", json=m).json()
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=data[:len(data) // 2],
                   headers=TAR_GZ)
        assert r.status_code == 422, r.text  # cut in half: refused, and nothing stored
        text = check_body(r)  # bzip2 gives nothing before its block ends: the first header
        assert "truncated or corrupt" in text or "not a readable tar archive: it ends early" in text
        assert set(files_of(dep, cap).values()) == {"pending"}
        r = c.post(f"/v1/captures/{cap['id']}/archive", content=data, headers=TAR_GZ)
        assert r.status_code == 200, r.text
        assert sorted(r.json()["accepted"]) == sorted(names)
