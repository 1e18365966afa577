"""Every error answer has one shape, ``{detail: str, problems: [{file, field, reason}]}``.

:func:`install` makes FastAPI's own errors (request validation, ``HTTPException``, unknown
routes and methods), the project's :class:`ProblemError` and the storage's one
:class:`~storage.errors.NotFound` (404: a lookup named nothing, or the record vanished while
a request used it, e.g. a capture deleted during an upload) answer in that shape, and
renders it so that any text can be encoded. Routes raise; none translates a lookup by hand.

A write that the storage refuses answers in the same shape, from one place
(:func:`storage_problem`): no space left (``ENOSPC``, ``EDQUOT``, SQLite's "database or
disk is full") is 507 Insufficient Storage, a read-only or forbidden data dir
(``EROFS``, ``EACCES``, ``EPERM``, SQLite's "attempt to write a readonly database") is
503 (PostgreSQL: SQLSTATE 53100 disk_full, 25006 read_only_sql_transaction); the detail
names the cause, and reads keep working meanwhile.
"""

from __future__ import annotations

import errno
import json
import logging
from collections.abc import Mapping, Sequence
from typing import TypedDict

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

from storage.errors import NotFound

log = logging.getLogger("matacq")


class ProblemPublic(BaseModel):
    file: str | None = None
    field: str
    reason: str


class ProblemsPublic(BaseModel):
    """The body of every 4xx (and 5xx) answer."""

    detail: str
    problems: list[ProblemPublic] = []


class Problem(TypedDict):
    """A problem as the answer carries it (:class:`ProblemPublic`'s fields)."""

    file: str | None
    field: str
    reason: str


#: what a problem may be given as: a model with ``file``, ``field``, ``reason`` (e.g.
#: ``acquisition.manifest.Problem``) or a mapping of them
ProblemLike = BaseModel | Mapping[str, object]


def as_problem(p: ProblemLike) -> Problem:
    d = p.model_dump() if isinstance(p, BaseModel) else p
    file = d.get("file")
    return {"file": None if file is None else str(file), "field": str(d.get("field") or "$"),
            "reason": str(d.get("reason") or "")}


class ProblemError(Exception):
    def __init__(self, status: int, detail: str, problems: Sequence[ProblemLike] = (),
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.problems: list[Problem] = [as_problem(p) for p in problems]
        self.headers = headers or {}


class ProblemResponse(JSONResponse):
    """JSON that always encodes: text that is not Unicode (a lone surrogate) is escaped."""

    def render(self, content: object) -> bytes:
        return json.dumps(content, ensure_ascii=False, allow_nan=False,
                          separators=(",", ":")).encode("utf-8", "backslashreplace")


def problem_response(status: int, detail: str, problems: Sequence[ProblemLike] = (),
                     headers: dict[str, str] | None = None) -> ProblemResponse:
    return ProblemResponse({"detail": detail, "problems": [as_problem(p) for p in problems]},
                           status_code=status, headers=headers)


def _field(loc: Sequence[str | int]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "$"


def validation_problems(exc: RequestValidationError) -> list[Problem]:
    out: list[Problem] = []
    for e in exc.errors():
        reason = str(e.get("msg", "invalid")).removeprefix("Value error, ")
        if e.get("type") == "json_invalid":
            loc: Sequence[str | int] = ("body",)
            reason = f"malformed JSON: {e.get('ctx', {}).get('error', reason)}"
        else:
            loc = e.get("loc", ())
        out.append({"file": None, "field": _field(loc), "reason": reason})
    return out


#: errno → (status, what the answer says the cause is)
_STORAGE_ERRNO = {
    errno.ENOSPC: (507, "no space left on the data file system"),
    errno.EDQUOT: (507, "disk quota of the data file system exceeded"),
    errno.EROFS: (503, "the data file system is read-only"),
    errno.EACCES: (503, "permission denied on the data file system"),
    errno.EPERM: (503, "operation not permitted on the data file system"),
}
#: SQLite's messages for the same causes (sqlite3.OperationalError carries no errno)
_STORAGE_SQLITE = {
    "database or disk is full": (507, "no space left on the data file system (the database is full)"),
    "attempt to write a readonly database": (503, "the database is read-only"),
}


#: PostgreSQL's SQLSTATEs for the same causes (disk_full, read_only_sql_transaction)
_STORAGE_SQLSTATE = {
    "53100": (507, "no space left for the database"),
    "25006": (503, "the database is read-only"),
}


def storage_problem(exc: BaseException) -> tuple[int, str] | None:
    """(status, detail) when ``exc`` (or what it wraps) is the storage refusing a write:
    507 for no space, 503 for read-only or forbidden; None for any other error."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        if isinstance(cur, OSError) and cur.errno in _STORAGE_ERRNO:
            status, cause = _STORAGE_ERRNO[cur.errno]
            where = f" ({cur.filename})" if cur.filename else ""
            return status, f"storage unavailable: {cause}{where}; reads keep working"
        sqlstate = getattr(cur, "sqlstate", None)
        if isinstance(sqlstate, str) and sqlstate in _STORAGE_SQLSTATE:
            status, cause = _STORAGE_SQLSTATE[sqlstate]
            return status, f"storage unavailable: {cause}; reads keep working"
        text = str(cur).lower()
        for msg, (status, cause) in _STORAGE_SQLITE.items():
            if msg in text and _is_db_error(cur):
                return status, f"storage unavailable: {cause}; reads keep working"
        cur = getattr(cur, "orig", None) or cur.__cause__ or cur.__context__
    return None


def _is_db_error(exc: BaseException) -> bool:
    import sqlite3

    from sqlalchemy.exc import DBAPIError

    return isinstance(exc, DBAPIError | sqlite3.OperationalError)


def install(app: FastAPI) -> None:
    @app.exception_handler(ProblemError)
    async def _problem(_: Request, exc: ProblemError) -> ProblemResponse:
        return problem_response(exc.status, exc.detail, exc.problems, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> ProblemResponse:
        problems = validation_problems(exc)
        first: Problem = problems[0] if problems else {"file": None, "field": "$",
                                                      "reason": "invalid"}
        more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
        return problem_response(422, f"invalid request: {first['field']}: {first['reason']}{more}",
                                problems)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> ProblemResponse:
        detail = exc.detail if isinstance(exc.detail, str) else json.dumps(exc.detail)
        return problem_response(exc.status_code, detail, getattr(exc, "problems", ()),
                                dict(exc.headers or {}))

    @app.exception_handler(NotFound)
    async def _not_found(_: Request, exc: NotFound) -> ProblemResponse:
        # the one translation of a storage lookup that found nothing: the id in the path
        # names nothing, or the record was deleted under the request (the capture of a file
        # that is being uploaded); either way the resource is gone, the client's 404
        return problem_response(404, str(exc))

    from sqlalchemy.exc import DBAPIError

    async def _storage(request: Request, exc: Exception) -> ProblemResponse:
        found = storage_problem(exc)
        if found is None:
            return await _crash(request, exc)
        log.warning("%s %s: %s (%s)", request.method, request.url.path, found[1], exc)
        return problem_response(*found)

    # the storage causes get handlers of their own (the catch-all below re-raises into the
    # server's log after answering; a full disk is an operating condition, not a crash)
    for storage_cls in (OSError, DBAPIError):
        app.add_exception_handler(storage_cls, _storage)

    @app.exception_handler(Exception)
    async def _crash(request: Request, exc: Exception) -> ProblemResponse:
        found = storage_problem(exc)
        if found is not None:
            return problem_response(*found)
        log.error("unhandled error in %s %s", request.method, request.url.path, exc_info=exc)
        return problem_response(500, "internal server error (it is logged)")
