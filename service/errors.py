"""Errors that become 4xx answers with a list of problems: ``{detail, problems: [...]}``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel


class ProblemPublic(BaseModel):
    file: str | None = None
    field: str
    reason: str


class ProblemsPublic(BaseModel):
    detail: str
    problems: list[ProblemPublic] = []


class ProblemError(Exception):
    def __init__(self, status: int, detail: str, problems: Sequence[Any] = (),
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.problems = [p if isinstance(p, dict) else p.model_dump() for p in problems]
        self.headers = headers or {}


def install(app: FastAPI) -> None:
    @app.exception_handler(ProblemError)
    async def _problem(_: Request, exc: ProblemError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail, "problems": exc.problems},
                            status_code=exc.status, headers=exc.headers)
