"""JSON as the service accepts it: bounded, finite, storable.

:func:`loads` is ``json.loads`` with the limits every request body (manifests, rig
calibrations, job parameters, tokens…) obeys, so that a client's mistake is refused with a
precise reason before anything recursive or a database sees it:

* nesting deeper than :data:`MAX_DEPTH` (checked by a linear scan *before* parsing, so a
  100 000-deep document never reaches the recursive parser);
* ``NaN``, ``Infinity``, ``-Infinity`` and numbers that overflow a double (``1e400``);
* integers beyond the 64-bit range of the database columns (±(2⁶³ − 1));
* strings (values or keys) containing NUL (PostgreSQL cannot store it) or a lone UTF-16
  surrogate such as ``"\\ud800"`` (not Unicode text; it cannot even be encoded back).

Each refusal is a :class:`JSONInputError` naming the JSON path (``images[3].file``) and why.
"""

from __future__ import annotations

import json
import re
from typing import Any

import numpy as np

#: The deepest nesting of arrays/objects accepted (a manifest needs 4).
MAX_DEPTH = 64
INT64_MAX = 2**63 - 1
_SURROGATE = re.compile("[\ud800-\udfff]")
_NOT_STRUCTURAL = bytes(range(256)).translate(None, b'"[]{}')
# what may decode to NUL or a lone surrogate: only then are the strings walked
_SUSPECT = re.compile(rb"\\u0000|\\u[dD][89a-fA-F]|\xed[\xa0-\xbf]")
_OPEN = np.zeros(256, dtype=np.int64)
_OPEN[[ord("["), ord("{")]] = 1
_OPEN[[ord("]"), ord("}")]] = -1


class JSONInputError(ValueError):
    """A JSON document the service refuses: ``field`` (a JSON path, ``$`` for the whole)
    and ``reason``."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


def depth(data: bytes) -> int:
    """The deepest nesting of arrays and objects in ``data`` (linear; strings ignored)."""
    # escaped backslashes first, then escaped quotes: what is left of `"` delimits strings
    bare = data.replace(b"\\\\", b"").replace(b'\\"', b"").translate(None, _NOT_STRUCTURAL)
    structural = np.frombuffer(b"".join(bare.split(b'"')[::2]), dtype=np.uint8)
    if structural.size == 0:
        return 0
    return max(int(np.cumsum(_OPEN[structural]).max()), 0)


def _constant(name: str) -> Any:
    raise JSONInputError("$", f"{name} is not a number JSON allows here (finite numbers only)")


def _float(text: str) -> float:
    value = float(text)
    if not np.isfinite(value):
        raise JSONInputError("$", f"number {text[:40]} overflows a double")
    return value


def _int(text: str) -> int:
    if len(text.lstrip("-")) > 19 or not -INT64_MAX <= (value := int(text)) <= INT64_MAX:
        raise JSONInputError("$", f"integer {text[:40]}{'…' if len(text) > 40 else ''} is "
                             "beyond the 64-bit range (±9223372036854775807)")
    return value


def _path(parts: list[str | int]) -> str:
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out or "$"


def check_strings(obj: Any) -> None:
    """Raise :class:`JSONInputError` for the first string (or key) with NUL or a lone
    surrogate. Iterative, so it is safe on any depth :func:`loads` lets through."""
    stack: list[tuple[Any, list[str | int]]] = [(obj, [])]
    while stack:
        node, where = stack.pop()
        if isinstance(node, str):
            _check_text(node, where)
        elif isinstance(node, dict):
            for k, v in node.items():
                _check_text(k, where, key=True)
                stack.append((v, [*where, k]))
        elif isinstance(node, list):
            stack.extend((v, [*where, i]) for i, v in enumerate(node))


def _check_text(text: str, where: list[str | int], key: bool = False) -> None:
    what = "a key" if key else "the string"
    if "\x00" in text:
        raise JSONInputError(_path(where), f"{what} contains a NUL character (\\u0000)")
    if _SURROGATE.search(text):
        raise JSONInputError(_path(where), f"{what} contains a lone UTF-16 surrogate "
                             "(e.g. \\ud800): not Unicode text")


def loads(data: bytes | str, *, max_depth: int = MAX_DEPTH) -> Any:
    """``json.loads`` with the limits above. Malformed JSON still raises
    ``json.JSONDecodeError``; everything else refused raises :class:`JSONInputError`."""
    raw = data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data
    d = depth(raw)
    if d > max_depth:
        raise JSONInputError("$", f"JSON nests {d} levels deep; the limit is {max_depth}")
    obj = json.loads(data, parse_constant=_constant, parse_float=_float, parse_int=_int)
    if (b"\\u" in raw and _SUSPECT.search(raw)) or b"\xed" in raw:
        check_strings(obj)
    return obj
