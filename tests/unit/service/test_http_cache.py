"""The pure parts of service/http_cache.py: Range and Accept-Encoding parsing."""

from __future__ import annotations

import pytest

from service.http_cache import _accepts_gzip, derived_etag, parse_range


@pytest.mark.parametrize(("header", "want"), [
    ("bytes=0-9", (0, 9)), ("bytes=5-", (5, 99)), ("bytes=-10", (90, 99)),
    ("bytes=-500", (0, 99)), ("bytes=90-1000", (90, 99)), ("bytes = 1 - 2", (1, 2)),
    ("bytes=100-", "unsatisfiable"), ("bytes=-0", "unsatisfiable"),
    ("bytes=9-3", None), ("bytes=0-1,4-5", None), ("items=0-1", None), ("bytes=-", None),
    ("bytes=a-b", None),
])
def test_parse_range(header: str, want: object) -> None:
    assert parse_range(header, 100) == want


@pytest.mark.parametrize(("header", "want"), [
    ("gzip", True), ("br, gzip;q=0.5", True), ("gzip;q=0", False), ("*, gzip;q=0", False),
    ("gzip;q=0, *", False), ("*", True), ("", False), ("identity", False), ("x-gzip", True),
    ("br;q=1, *;q=0", False),
])
def test_accepts_gzip(header: str, want: bool) -> None:
    assert _accepts_gzip(header) is want


def test_derived_etags_differ_by_computation_and_input() -> None:
    a = derived_etag("glb/1", "x", "y")
    assert a == derived_etag("glb/1", "x", "y") and len(a) == 64
    assert len({a, derived_etag("glb/2", "x", "y"), derived_etag("glb/1", "y", "x")}) == 3
