"""Conditional, ranged and compressed responses for immutable downloads
(docs/material-format.md, "Downloads over HTTP").

Every material download (package, mesh, texel map, exports) is a function of content
hashes the store already has, so its strong ``ETag`` is known before the body is built:
``If-None-Match`` answers 304 without reading (or computing) anything.

* ``ETag``: ``"<hex>"`` for the identity bytes, ``"<hex>-gz"`` for the gzip-coded ones (a
  strong validator names one representation, RFC 9110 §8.8.3). ``If-None-Match`` uses the
  weak comparison (§13.1.2), so either tag of a body gives 304.
* ``Cache-Control``: ``public, max-age=31536000, immutable`` on share links (no
  credential in the request); ``private, max-age=31536000, immutable`` where a token is
  required, so shared caches do not store what a bearer token fetched. ``Vary:
  Accept-Encoding`` on all.
* ``Range: bytes=a-b`` / ``a-`` / ``-n`` (one range) → 206 with ``Content-Range``; a first
  byte at or past the end → 416 with ``Content-Range: bytes */size``. Several ranges, or a
  header that is not a byte range, → 200 with the whole body (RFC 9110 §14.2 lets a server
  ignore Range). ``If-Range`` with another ETag → 200 whole. Ranges are of the identity
  bytes (a ranged answer is never gzip-coded).
* ``Accept-Encoding: gzip`` (q > 0) → gzip when it saves at least ``GZIP_MIN_SAVING`` of
  the bytes, for bodies up to ``GZIP_MAX_BYTES``; the coded body (or the "does not help"
  verdict) is kept per ETag in a small in-process cache.
"""

from __future__ import annotations

import gzip
import re
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from fastapi import Request, Response
from fastapi.responses import StreamingResponse

from service.errors import ProblemError

YEAR = 31536000
PUBLIC = f"public, max-age={YEAR}, immutable"
PRIVATE = f"private, max-age={YEAR}, immutable"
GZIP_MAX_BYTES = 64 << 20
GZIP_MIN_SAVING = 0.10
GZIP_CACHE_BYTES = 128 << 20
CHUNK = 1 << 20

#: The statuses these responses add to an operation's 200 (merged into its ``responses``).
CACHED_RESPONSES: dict[int | str, dict[str, Any]] = {
    206: {"description": "Partial content: the single byte range asked for with `Range: "
          "bytes=a-b` (`Content-Range` says which); several ranges are answered 200 whole"},
    304: {"description": "Not modified: `If-None-Match` names this body's ETag (no body)"},
    416: {"description": "Range not satisfiable: the range starts at or past the end "
          "(`Content-Range: bytes */size`)"},
}

Body = bytes | Path | Callable[[], bytes]
_RANGE = re.compile(r"^bytes=(\d*)-(\d*)$")


class _GzipCache:
    """ETag → gzip-coded body, or None where gzip does not help; LRU bounded in bytes."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.size = 0
        self.items: OrderedDict[str, bytes | None] = OrderedDict()
        self.lock = threading.Lock()

    def get(self, key: str) -> tuple[bool, bytes | None]:
        with self.lock:
            if key not in self.items:
                return False, None
            self.items.move_to_end(key)
            return True, self.items[key]

    def put(self, key: str, value: bytes | None) -> None:
        n = len(value) if value else 0
        if n > self.limit:
            return
        with self.lock:
            if key in self.items:
                return
            self.items[key] = value
            self.size += n
            while self.size > self.limit:
                _k, old = self.items.popitem(last=False)
                self.size -= len(old) if old else 0


_gzip_cache = _GzipCache(GZIP_CACHE_BYTES)


def _accepts_gzip(header: str) -> bool:
    """Whether ``Accept-Encoding`` gives gzip a q > 0 (an explicit ``gzip`` entry wins over
    ``*``)."""
    q: dict[str, float] = {}
    for part in header.split(","):
        name, _, params = part.strip().partition(";")
        m = re.search(r"q\s*=\s*([0-9.]+)", params)
        try:
            q[name.strip().lower()] = float(m.group(1)) if m else 1.0
        except ValueError:
            continue
    for name in ("gzip", "x-gzip", "*"):
        if name in q:
            return q[name] > 0
    return False


def _etags(header: str) -> set[str]:
    """The opaque tags of an ``If-None-Match`` / ``If-Range`` value (``W/`` dropped)."""
    return {t.strip().removeprefix("W/").strip('"') for t in header.split(",") if t.strip()}


def parse_range(header: str, size: int) -> tuple[int, int] | None | str:
    """``(first, last)`` inclusive for one satisfiable byte range; ``None`` to ignore the
    header (not one byte range); ``"unsatisfiable"`` for a range past the end."""
    m = _RANGE.match(header.strip().replace(" ", ""))
    if m is None:
        return None
    a, b = m.groups()
    if a == "" and b == "":
        return None
    if a == "":  # suffix: the last n bytes
        n = int(b)
        if n == 0:
            return "unsatisfiable"
        return max(size - n, 0), size - 1
    first = int(a)
    last = int(b) if b else size - 1
    if b and last < first:
        return None  # invalid: RFC 9110 §14.1.1 says ignore it
    if first >= size:
        return "unsatisfiable"
    return first, min(last, size - 1)


def _whole(body: Body) -> bytes:
    if isinstance(body, Path):
        return body.read_bytes()
    return body() if callable(body) else body


def _slice(body: Body, first: int, last: int) -> bytes:
    if isinstance(body, Path):
        with body.open("rb") as f:
            f.seek(first)
            return f.read(last - first + 1)
    return _whole(body)[first: last + 1]


def _size(body: Body) -> tuple[int, Body]:
    """The identity length, materialising a computed body once."""
    if isinstance(body, Path):
        return body.stat().st_size, body
    data = _whole(body)
    return len(data), data


def _stream(path: Path) -> Iterator[bytes]:
    with path.open("rb") as f:
        while chunk := f.read(CHUNK):
            yield chunk


def _gzipped(etag: str, body: Body, size: int) -> bytes | None:
    if size > GZIP_MAX_BYTES:
        return None
    known, coded = _gzip_cache.get(etag)
    if known:
        return coded
    raw = _whole(body)
    out = gzip.compress(raw, compresslevel=6, mtime=0)
    value = out if len(out) <= (1 - GZIP_MIN_SAVING) * len(raw) else None
    _gzip_cache.put(etag, value)
    return value


def immutable_response(request: Request, body: Body, *, etag: str, media_type: str,
                       public: bool, filename: str | None = None) -> Response:
    """The 200/206/304 answer for a body whose bytes never change under ``etag`` (a hex
    digest). ``body`` is the bytes, a file, or a function computing them (called only when
    bytes are sent). Raises the 416 :class:`ProblemError`."""
    tag, gz_tag = f'"{etag}"', f'"{etag}-gz"'
    headers = {"Cache-Control": PUBLIC if public else PRIVATE, "Vary": "Accept-Encoding",
               "Accept-Ranges": "bytes"}
    if filename:
        headers["Content-Disposition"] = f'attachment; filename="{filename}"'
    inm = request.headers.get("if-none-match")
    use_gzip = _accepts_gzip(request.headers.get("accept-encoding", ""))
    if inm is not None:
        tags = _etags(inm)
        if "*" in tags or etag in tags or f"{etag}-gz" in tags:
            headers["ETag"] = gz_tag if f"{etag}-gz" in tags and use_gzip else tag
            headers.pop("Content-Disposition", None)
            return Response(status_code=304, headers=headers)
    size, body = _size(body)
    rng = request.headers.get("range")
    if_range = request.headers.get("if-range")
    if rng is not None and (if_range is None or etag in _etags(if_range)):
        got = parse_range(rng, size)
        if got == "unsatisfiable":
            raise ProblemError(416, f"range {rng!r} starts at or past the end ({size} bytes)",
                               [{"file": None, "field": "Range", "reason": "unsatisfiable"}],
                               headers={"Content-Range": f"bytes */{size}"})
        if isinstance(got, tuple):
            first, last = got
            headers |= {"ETag": tag, "Content-Range": f"bytes {first}-{last}/{size}"}
            return Response(_slice(body, first, last), status_code=206, media_type=media_type,
                            headers=headers)
    if use_gzip:
        coded = _gzipped(etag, body, size)
        if coded is not None:
            headers |= {"ETag": gz_tag, "Content-Encoding": "gzip"}
            return Response(coded, media_type=media_type, headers=headers)
    headers["ETag"] = tag
    if isinstance(body, Path):
        headers["Content-Length"] = str(size)
        return StreamingResponse(_stream(body), media_type=media_type, headers=headers)
    return Response(_whole(body), media_type=media_type, headers=headers)


def derived_etag(kind: str, *digests: str) -> str:
    """The ETag of a body computed from content-addressed inputs: sha256 of ``kind`` (name
    and version of the computation) and the inputs' digests."""
    import hashlib

    return hashlib.sha256(":".join((kind, *digests)).encode()).hexdigest()
