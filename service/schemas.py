"""API shapes, named as a family: ``JobPublic``, ``JobsPublic``, ``JobCreate``…"""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class ArtifactPublic(BaseModel):
    name: str
    sha256: str
    size: int
    media_type: str
    meta: dict[str, Any] = {}


class JobPublic(BaseModel):
    model_config = ConfigDict(
        from_attributes=True,
        json_schema_extra={
            "examples": [
                {
                    "id": "5f0c2b0d8c7e4f7a9d1e2a3b4c5d6e7f",
                    "kind": "register",
                    "capture_id": "0b1c2d3e4f5a6b7c8d9e0f1a2b3c4d5e",
                    "state": "running",
                    "progress": 0.42,
                    "message": "matching 12/24 views",
                    "attempts": 1,
                    "max_attempts": 3,
                    "worker": "tcp://127.0.0.1:40211",
                    "params": {},
                    "inputs": {},
                    "parents": [],
                    "error": None,
                    "result": None,
                    "version": 7,
                    "created_at": "2026-12-13T10:00:00Z",
                    "updated_at": "2026-12-13T10:00:05Z",
                }
            ]
        },
    )

    id: str
    kind: str
    capture_id: str | None = None
    state: JobState
    progress: float = Field(ge=0, le=1)
    message: str = ""
    attempts: int
    max_attempts: int
    worker: str | None = None
    cancel_requested: bool = False
    params: dict[str, Any] = {}
    inputs: dict[str, Any] = {}
    parents: list[str] = []
    error: str | None = None
    error_kind: str | None = None
    result: dict[str, Any] | None = None
    artifacts: list[ArtifactPublic] = []
    version: int
    created_at: dt.datetime
    updated_at: dt.datetime
    started_at: dt.datetime | None = None
    finished_at: dt.datetime | None = None
    not_before: dt.datetime | None = None


class JobsPublic(BaseModel):
    items: list[JobPublic]
    total: int
    limit: int
    offset: int
    next_offset: int | None = None


class JobCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"kind": "validate", "params": {}, "parents": []}]},
    )

    kind: str = Field(min_length=1, max_length=64)
    params: dict[str, Any] = {}
    inputs: dict[str, Any] = {}
    capture_id: str | None = None
    parents: list[str] = []
    max_attempts: int | None = Field(None, ge=1, le=100)


class CheckPublic(BaseModel):
    status: Literal["ok", "error"]
    detail: str = ""


class HealthPublic(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "status": "ok",
                    "version": "0.1.0",
                    "checks": {
                        "database": {"status": "ok", "detail": "sqlite"},
                        "storage": {"status": "ok", "detail": "data/blobs"},
                        "executor": {"status": "ok", "detail": "2 worker(s) at tcp://127.0.0.1:8786"},
                    },
                }
            ]
        }
    )

    status: Literal["ok", "error"]
    version: str
    checks: dict[str, CheckPublic]


class ErrorPublic(BaseModel):
    detail: Any
