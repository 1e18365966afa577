"""The JSON the server answers, as the client reads it (TypedDicts).

Each mirrors a response model of the server (``service/schemas.py``, ``routes/*.py``),
which is the source of truth: ``JobJSON`` is ``JobPublic``, ``CaptureJSON`` is
``CapturePublic`` and so on, with date-times as the ISO strings they are on the wire.
Values the server passes through unread (a job's params and result, an artifact's meta)
are arbitrary JSON objects: ``dict[str, object]``, to be narrowed where they are read.
"""

from __future__ import annotations

from typing import Literal, TypedDict

#: a JSON object whose fields the client does not know in advance
JSONObject = dict[str, object]


class ProblemJSON(TypedDict, total=False):
    """``ProblemPublic``: one problem of a refused request: what, where."""

    file: str | None
    field: str | None
    reason: str


class CheckJSON(TypedDict, total=False):
    """``CheckPublic``: one check of ``/healthz``."""

    status: Literal["ok", "degraded", "error"]
    detail: str
    free_bytes: int | None


class HealthJSON(TypedDict):
    """``HealthPublic``: ``GET /healthz``."""

    status: Literal["ok", "degraded", "error"]
    version: str
    checks: dict[str, CheckJSON]


class FileJSON(TypedDict):
    """``FilePublic``: one declared file of a capture and its upload."""

    id: int
    path: str
    role: str
    size: int
    sha256: str
    received: int
    state: str
    upload_url: str
    problems: list[ProblemJSON]


class CaptureJSON(TypedDict):
    """``CapturePublic``; ``files`` with one capture, ``jobs`` after a commit."""

    id: str
    name: str
    rig_kind: str
    state: str
    rig: JSONObject | None
    total_bytes: int
    received_bytes: int
    files_total: int
    files_complete: int
    created_at: str
    updated_at: str
    files: list[FileJSON] | None
    jobs: list[str] | None


class ArtifactJSON(TypedDict):
    """``ArtifactPublic``: one output of a job."""

    name: str
    sha256: str
    size: int
    media_type: str
    meta: JSONObject


class JobJSON(TypedDict):
    """``JobPublic``: a job record (also what the event stream sends per change)."""

    id: str
    kind: str
    capture_id: str | None
    state: str
    progress: float
    message: str
    attempts: int
    max_attempts: int
    worker: str | None
    cancel_requested: bool
    params: JSONObject
    inputs: JSONObject
    parents: list[str]
    error: str | None
    error_kind: str | None
    result: JSONObject | None
    artifacts: list[ArtifactJSON]
    version: int
    created_at: str
    updated_at: str
    started_at: str | None
    finished_at: str | None
    not_before: str | None


class MaterialJSON(TypedDict, total=False):
    """``MaterialPublic``: a succeeded fit's material (``header`` with one material)."""

    id: str
    capture_id: str | None
    model: str
    params: JSONObject
    size: int
    created_at: str | None
    report: JSONObject | None
    header: JSONObject | None
    package_url: str
    viewer_url: str | None
    mesh_url: str
    texels_url: str


class ShareJSON(TypedDict):
    """``SharePublic``: a link that reads one material without a token."""

    id: str
    url: str | None
    created_at: str
    revoked: bool


class ModelJSON(TypedDict):
    """``ModelPublic``: one registered fit model."""

    name: str
    summary: str
    consumes: Literal["samples", "dense"]
    needs: list[str]
    params: JSONObject
