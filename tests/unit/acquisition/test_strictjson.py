"""The JSON input limits every request body obeys (acquisition.strictjson), and the
manifest check's linear growth (issue 12)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pytest

from acquisition import strictjson
from acquisition.manifest import manifest_problems, parse_manifest

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "bench"))
from manifest import big_manifest  # type: ignore[import-not-found]


@pytest.mark.parametrize(("text", "depth"), [
    ("1", 0), ("[]", 1), ('{"a": [1, {"b": []}]}', 4), ('"[[[["', 0), ('["\\"[[", []]', 2),
    ('["\\\\", [["\\\\\\"]"]]]', 3), ('{"k[": "]]]]"}', 1),
])
def test_depth_ignores_brackets_in_strings(text: str, depth: int) -> None:
    assert strictjson.depth(text.encode()) == depth


def test_a_100000_deep_document_is_refused_before_parsing() -> None:
    with pytest.raises(strictjson.JSONInputError, match="nests 100000 levels deep; the limit is 64"):
        strictjson.loads("[" * 100000 + "]" * 100000)
    assert strictjson.loads("[" * 64 + "]" * 64) is not None
    with pytest.raises(strictjson.JSONInputError, match="nests 65"):
        strictjson.loads("[" * 65 + "]" * 65)


@pytest.mark.parametrize(("text", "field", "reason"), [
    ('{"a": NaN}', "$", "NaN is not a number"),
    ('[Infinity]', "$", "Infinity is not a number"),
    ('[1e999]', "$", "overflows a double"),
    ('[9223372036854775808]', "$", "64-bit range"),
    ('[-9223372036854775808]', "$", "64-bit range"),
    ("[" + "1" * 10000 + "]", "$", "64-bit range"),
    ('{"a": {"b": ["x\\u0000"]}}', "a.b[0]", "NUL"),
    ('{"a\\u0000": 1}', "$", "a key contains a NUL"),
    ('{"n": "\\ud800"}', "n", "lone UTF-16 surrogate"),
    ('{"n": "\\udc00x"}', "n", "lone UTF-16 surrogate"),
])
def test_refusals_name_the_field(text: str, field: str, reason: str) -> None:
    with pytest.raises(strictjson.JSONInputError) as info:
        strictjson.loads(text)
    assert info.value.field == field and reason in info.value.reason


def test_what_is_fine_passes() -> None:
    assert strictjson.loads('["\\ud83d\\ude00", 9223372036854775807, 1.5e300, "caf\\u00e9"]') == [
        "😀", 2**63 - 1, 1.5e300, "café"]
    assert strictjson.loads('{"hangul": "한"}'.encode()) == {"hangul": "한"}
    with pytest.raises(json.JSONDecodeError):
        strictjson.loads("{not json")


def test_a_manifest_gets_the_limits_as_problems() -> None:
    m, problems = parse_manifest("[" * 1000 + "]" * 1000)
    assert m is None and problems[0].field == "$" and "the limit is 64" in problems[0].reason
    m, problems = parse_manifest({"rig": {"kind": "dome"}, "name": "a\x00"})
    assert m is None and problems[0].field == "name" and "NUL" in problems[0].reason


def _check_seconds(n: int) -> float:
    body = json.dumps(big_manifest(n)).encode()
    best = float("inf")
    for _ in range(3):
        t = time.process_time()
        manifest, problems = parse_manifest(body)
        assert manifest is not None, problems[:3]
        assert manifest_problems(manifest) == []
        best = min(best, time.process_time() - t)
    return best


def test_the_manifest_check_grows_linearly() -> None:
    """8× the files costs about 8× the time (a quadratic check: 64×). Loose bound: < 24×."""
    small, large = _check_seconds(1000), _check_seconds(8000)
    assert large / small < 24, f"1k files {small:.3f} s, 8k files {large:.3f} s"
