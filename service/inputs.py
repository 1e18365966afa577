"""What every request is held to before a route sees it (issue 12: no 500 for a client's
mistake). Three shared mechanisms:

* :class:`StrictRoute` — the route class of every router: JSON bodies are parsed by
  :func:`acquisition.strictjson.loads` (depth limit, no NaN/Infinity, 64-bit integers,
  no NUL or lone surrogates in any string), refused as 422 with the field that is wrong;
* :class:`InputGuard` — ASGI middleware refusing NUL in the path or the query (PostgreSQL
  cannot compare or store it) with 422;
* the bounded integer types of :mod:`service.deps` for path and query parameters.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Coroutine
from typing import Any
from urllib.parse import unquote_to_bytes

from fastapi import HTTPException, Request, Response
from fastapi.routing import APIRoute
from starlette.types import ASGIApp, Receive, Scope, Send

from acquisition import strictjson
from service.errors import problem_response


class BadJSON(HTTPException):
    def __init__(self, field: str, reason: str) -> None:
        super().__init__(422, f"invalid JSON body: {field}: {reason}")
        self.problems = [{"file": None, "field": f"body.{field}" if field != "$" else "body",
                          "reason": reason}]


class StrictRequest(Request):
    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            body = await self.body()
            try:
                self._json = strictjson.loads(body)
            except strictjson.JSONInputError as exc:
                raise BadJSON(exc.field, exc.reason) from None
            except UnicodeDecodeError as exc:
                raise json.JSONDecodeError(f"not UTF-8: {exc.reason}", "", exc.start) from None
        return self._json


class StrictRoute(APIRoute):
    """Parses JSON bodies with the service's input limits (see the module)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def strict(request: Request) -> Response:
            return await handler(StrictRequest(request.scope, request.receive))

        return strict


class InputGuard:
    """Refuse NUL characters in the path or query string before anything else runs."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            where = None
            if "\x00" in scope.get("path", ""):
                where = "path"
            elif b"\x00" in unquote_to_bytes(scope.get("query_string", b"")):
                where = "query"
            if where is not None:
                resp = problem_response(422, f"the {where} contains a NUL character (%00)", [
                    {"file": None, "field": where, "reason": "NUL characters are not allowed"}])
                await resp(scope, receive, send)
                return
        await self.app(scope, receive, send)
