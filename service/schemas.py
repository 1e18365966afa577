"""API shapes, named as a family: ``JobPublic``, ``JobsPublic``, ``JobCreate``…"""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from acquisition.extract_options import ExtractOptions
from acquisition.registration.options import RegistrationOptions
from service.errors import ProblemError

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
Stage = Literal["validate", "register", "extract"]
#: the chain a commit queues (a prefix of it), then any fits
PIPELINE: tuple[Stage, ...] = ("validate", "register", "extract")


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
    """One component: ``ok``; ``degraded`` (it works, but needs an operator: the data dir
    is nearly full); ``error`` (it does not work)."""

    status: Literal["ok", "degraded", "error"]
    detail: str = ""
    #: the disk check's measurement: bytes free on the data dir's file system
    free_bytes: int | None = None


class HealthPublic(BaseModel):
    """``status`` is the worst of the checks: ``error`` answers 503 (take the instance out
    of rotation), ``ok`` and ``degraded`` answer 200 (it still serves; someone must free
    space)."""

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
                        "disk": {"status": "ok", "detail": "41.2 GiB free of 100.0 GiB at data "
                                 "(degraded below 1.0 GiB)", "free_bytes": 44236234752},
                    },
                }
            ]
        }
    )

    status: Literal["ok", "degraded", "error"]
    version: str
    checks: dict[str, CheckPublic]


class ErrorPublic(BaseModel):
    detail: Any


#: What a commit without ``fits`` queues (see ``bench/fidelity.py`` for why).
DEFAULT_FITS: tuple[tuple[str, dict[str, Any]], ...] = (("microfacet", {}),)


class FitRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"model": "ssf", "params": {"components": 4, "lambda_spatial": 1.0}},
                     {"model": "tucker", "params": {"ranks": [8, 8, 32, 3]}}]})
    model: str = Field(description="A model of the irregular samples: microfacet (a GGX lobe "
                       "per texel) or ssf; or a dense-tensor model: pca, tucker, cp, cta, kcta, "
                       "std, wcp, wtucker, halrtc, em, em-tucker, em-cp, halfdiff, ssf-complete "
                       "(`GET /v1/models` lists them with their parameters)")
    params: dict[str, Any] = Field({}, description="The model's parameters; omitted ones take "
                                   "the defaults `GET /v1/models` shows")

    def check(self, where: str = "") -> None:
        """Refuse (422) what the fit job would fail on: an unknown model, a parameter it does
        not take (the reason lists the valid ones), or a value the model's own validation
        refuses; the problem's field names the parameter (``<where>.params.<name>``)."""
        from fitting.base import InvalidParams
        from fitting.registry import check_params  # numba and scipy: only when checking

        try:
            check_params(self.model, self.params)
        except InvalidParams as exc:
            field = ("model" if exc.param == "model"
                     else f"params.{exc.param}" if exc.param else "params")
            raise ProblemError(422, f"invalid fit request: {exc}", [
                {"file": None, "field": f"{where}.{field}" if where else field,
                 "reason": str(exc)}]) from None


class CommitOptions(BaseModel):
    """The body of ``POST /v1/captures/{id}/commit``: which stages to queue and their options.

    ``register`` and ``extract`` are the jobs' own params records, so an unknown or ill-typed
    option is refused here (422), before anything runs."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True, json_schema_extra={"examples": [
        {"register": {"atlas_resolution": 512}, "extract": {"holdout_fraction": 0.1},
         "fits": [{"model": "ssf", "params": {"components": 4}}]}]})
    stages: list[Stage] = Field(list(PIPELINE), min_length=1, max_length=len(PIPELINE), description=(
        "Which stages to queue: a non-empty prefix of validate, register, extract "
        "(e.g. only validate)"))
    register_: RegistrationOptions = Field(default_factory=RegistrationOptions, alias="register",
                                           description="Options of the register job")
    extract: ExtractOptions = Field(default_factory=ExtractOptions,
                                    description="Options of the extract job")
    fits: list[FitRequest] | None = Field(None, description=(
        "Fits to queue after extraction (need the extract stage). Omitted: the default fits "
        "(a `microfacet` material, the model with the lowest error on the physically based "
        "test captures); `[]`: none"))

    @field_validator("stages")
    @classmethod
    def _prefix(cls, stages: list[Stage]) -> list[Stage]:
        if tuple(stages) != PIPELINE[: len(stages)]:
            raise ValueError(f"stages must be a non-empty prefix of {list(PIPELINE)}, got {stages}")
        return stages

    @field_validator("fits")
    @classmethod
    def _fits_need_extract(cls, fits: list[FitRequest] | None, info: ValidationInfo
                           ) -> list[FitRequest] | None:
        stages = info.data.get("stages")
        if fits and stages is not None and stages[-1] != "extract":
            raise ValueError("fits need the extract stage")
        return fits

    def fit_requests(self) -> list[FitRequest]:
        """The fits to queue: the given ones, or the defaults when the field was omitted and
        the extract stage runs."""
        if self.fits is not None:
            return self.fits
        if self.stages[-1] != "extract":
            return []
        return [FitRequest(model=m, params=dict(p)) for m, p in DEFAULT_FITS]

    def params_of(self, stage: Stage) -> dict[str, Any]:
        """The job params of ``stage``: only the options the client gave (the job fills in
        the defaults, some of which come from the service's settings)."""
        if stage == "register":
            return self.register_.model_dump(mode="json", exclude_unset=True)
        if stage == "extract":
            return self.extract.model_dump(mode="json", exclude_unset=True)
        return {}
