"""What several routers share: request-body limits, content types, documented errors."""

from __future__ import annotations

from typing import Any

from fastapi import Request

from service.errors import ProblemError, ProblemsPublic


async def read_limited(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise ProblemError(413, f"body of {declared} bytes is over the limit of {limit}")
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise ProblemError(413, f"body is over the limit of {limit} bytes")
    return bytes(body)


def require_json(request: Request) -> None:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "application/json":
        raise ProblemError(415, f"expected Content-Type application/json, got {ctype or 'none'!r}")


#: FastAPI's type of an operation's documented ``responses``.
Responses = dict[int | str, dict[str, Any]]

PROBLEMS: Responses = {
    413: {"model": ProblemsPublic, "description": "too large"},
    415: {"model": ProblemsPublic, "description": "wrong content type"},
    422: {"model": ProblemsPublic, "description": "the manifest has problems (file, field, reason)"},
}


def refusal(status: int, description: str) -> Responses:
    """The OpenAPI ``responses`` entry of a refusal: its status, what it means, and the one
    error body (:class:`ProblemsPublic`); merge several with ``{**a, **b}``."""
    return {status: {"model": ProblemsPublic, "description": description}}


NOT_FOUND = refusal(404, "no such capture")
