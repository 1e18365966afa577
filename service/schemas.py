"""Every API shape, named as a family: ``JobCreate`` (a request body), ``JobPublic`` (one
resource as answered), ``JobsPublic`` (a page of them). Routes build their answers with the
models' ``of(…)`` constructors from storage rows; no route defines a schema of its own.

``JsonValue`` marks what is arbitrary JSON by design (a job's params and result, a
manifest, a fit report); everything else has a field of its own.
"""

from __future__ import annotations

import datetime as dt
import functools
from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    JsonValue,
    ValidationInfo,
    field_validator,
)

from acquisition import rig as rigs
from acquisition.extract_options import ExtractOptions
from acquisition.registration.options import RegistrationOptions
from service.errors import ProblemError, ProblemPublic
from storage.models import CaptureState, ErrorKind, FileState, JobState

if TYPE_CHECKING:
    from storage.models import Artifact, Capture, CaptureFile, Job, RigVersion, Share, Token

#: a JSON object whose members are the caller's (params, results, reports, manifests)
JsonObject = dict[str, JsonValue]

Stage = Literal["validate", "register", "extract"]
#: the chain a commit queues (a prefix of it), then any fits
PIPELINE: tuple[Stage, ...] = ("validate", "register", "extract")

__all__ = [
    "PIPELINE", "ArtifactPublic", "CapturePublic", "CapturesPublic", "CheckPublic",
    "CommitOptions", "ErrorKind", "FilePublic", "FitRequest", "HealthPublic", "JobCreate",
    "JobPublic", "JobState", "JobsPublic", "JsonObject", "MaterialPublic", "MaterialsPublic",
    "ModelPublic", "ReconstructionPublic", "RigPublic", "RigRefPublic", "RigVersionPublic",
    "SamplesPublic", "SharePublic", "Stage", "TokenCreate", "TokenCreated", "TokenPublic",
]


class ArtifactPublic(BaseModel):
    name: str
    sha256: str
    size: int
    media_type: str
    meta: JsonObject = {}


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
    params: JsonObject = {}
    inputs: JsonObject = {}
    parents: list[str] = []
    error: str | None = None
    error_kind: ErrorKind | None = None
    result: JsonObject | None = None
    artifacts: list[ArtifactPublic] = []
    version: int
    created_at: dt.datetime
    updated_at: dt.datetime
    started_at: dt.datetime | None = None
    finished_at: dt.datetime | None = None
    not_before: dt.datetime | None = None

    @classmethod
    def of(cls, job: Job, parents: Sequence[str] = (),
           artifacts: Sequence[Artifact] = ()) -> JobPublic:
        pub = cls.model_validate(job, from_attributes=True)
        pub.parents = list(parents)
        pub.artifacts = [ArtifactPublic.model_validate(a, from_attributes=True) for a in artifacts]
        return pub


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
    params: JsonObject = {}
    inputs: JsonObject = {}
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


#: What a commit without ``fits`` queues on every rig: a ``microfacet`` material (the
#: lowest held-out error on the physically based Mitsuba captures, ``bench/fidelity.py``)
#: and an ``ssf`` one (the model of the irregular samples that also compresses them).
DEFAULT_FITS: tuple[tuple[str, JsonObject], ...] = (("microfacet", {}), ("ssf", {}))
#: What it adds where the rig's samples form a dense (view × light × texel) tensor
#: (``RigProfile.fixed_directions``): one compression model of the tensor, ``pca`` on its
#: budget default (the dense model that fitted the tiny dome fastest with a held-out
#: error as good as the others', measured in ``docs/pipeline.md``, *Default fits*).
DEFAULT_DENSE_FITS: tuple[tuple[str, JsonObject], ...] = (("pca", {}),)


def _listed(fits: tuple[tuple[str, JsonObject], ...]) -> str:
    return " and ".join(f"`{m}`" for m, _ in fits)


def default_fits(rig: rigs.RigProfile) -> list[FitRequest]:
    """The fits a commit without ``fits`` queues on a capture of rig ``rig``."""
    fits = DEFAULT_FITS + (DEFAULT_DENSE_FITS if rig.fixed_directions else ())
    return [FitRequest(model=m, params=dict(p)) for m, p in fits]


class FitRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"model": "ssf", "params": {"components": 4, "lambda_spatial": 1.0}},
                     {"model": "tucker", "params": {"ranks": [8, 8, 32, 3]}}]})
    model: str = Field(description="A model of the irregular samples: microfacet (a GGX lobe "
                       "per texel) or ssf; or a dense-tensor model: pca, tucker, cp, cta, kcta, "
                       "std, wcp, wtucker, halrtc, em, em-tucker, em-cp, halfdiff, ssf-complete "
                       "(`GET /v1/models` lists them with their parameters)")
    params: JsonObject = Field({}, description="The model's parameters; omitted ones take "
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
        f"of the capture's rig, each on its defaults: {_listed(DEFAULT_FITS)} on every rig "
        "(`microfacet`: the model with the lowest error on the physically based test "
        f"captures), and {_listed(DEFAULT_DENSE_FITS)} (compression of the dense tensor) "
        "where the rig has fixed cameras and lights "
        f"({rigs.names(rigs.kinds_where(lambda p: p.fixed_directions))}); `[]`: none"))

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

    def fit_requests(self, rig: rigs.RigProfile) -> list[FitRequest]:
        """The fits to queue on a capture of rig ``rig``: the given ones, or the rig's
        defaults (:func:`default_fits`) when the field was omitted and the extract stage
        runs."""
        if self.fits is not None:
            return self.fits
        if self.stages[-1] != "extract":
            return []
        return default_fits(rig)

    def params_of(self, stage: Stage) -> JsonObject:
        """The job params of ``stage``: only the options the client gave (the job fills in
        the defaults, some of which come from the service's settings)."""
        if stage == "register":
            return self.register_.model_dump(mode="json", exclude_unset=True)
        if stage == "extract":
            return self.extract.model_dump(mode="json", exclude_unset=True)
        return {}


# --- captures ------------------------------------------------------------------------


class FilePublic(BaseModel):
    id: int
    path: str
    role: str
    size: int
    sha256: str
    received: int
    state: FileState
    upload_url: str
    problems: list[ProblemPublic] = []

    @classmethod
    def of(cls, capture_id: str, f: CaptureFile) -> FilePublic:
        return cls(id=f.id, path=f.path, role=f.role, size=f.size, sha256=f.sha256,
                   received=f.received, state=f.state,
                   problems=[ProblemPublic.model_validate(p) for p in f.problems or []],
                   upload_url=f"/v1/captures/{capture_id}/files/{f.id}")


class RigRefPublic(BaseModel):
    """The rig calibration a capture was declared with."""

    id: str
    version: int | None = None


class CapturePublic(BaseModel):
    id: str
    name: str
    rig_kind: str
    state: CaptureState
    rig: RigRefPublic | None = None
    total_bytes: int
    received_bytes: int
    files_total: int
    files_complete: int
    created_at: str
    updated_at: str
    files: list[FilePublic] | None = None
    jobs: list[str] | None = None

    @classmethod
    def of(cls, cap: Capture, *, files: bool = False,
           jobs: list[str] | None = None) -> CapturePublic:
        rows = cap.files
        return cls(
            id=cap.id, name=cap.name, rig_kind=cap.rig_kind, state=cap.state,
            rig=RigRefPublic(id=cap.rig_id, version=cap.rig_version) if cap.rig_id else None,
            total_bytes=cap.total_bytes, received_bytes=sum(f.received for f in rows),
            files_total=len(rows),
            files_complete=sum(f.state == FileState.COMPLETE for f in rows),
            created_at=cap.created_at.isoformat(), updated_at=cap.updated_at.isoformat(),
            files=[FilePublic.of(cap.id, f) for f in rows] if files else None, jobs=jobs)


class CapturesPublic(BaseModel):
    items: list[CapturePublic]
    total: int
    limit: int
    offset: int


# --- a capture's processing results ---------------------------------------------------


class ReconstructionPublic(BaseModel):
    """The register job's outcome; the files are that job's artifacts."""

    job: str
    summary: JsonObject | None = Field(description="The register job's result")
    report: JsonObject | None = Field(description="The registration report (report.json)")
    mesh_url: str
    cameras_url: str
    points_url: str
    report_url: str

    @classmethod
    def of(cls, job: Job, report: JsonObject | None) -> ReconstructionPublic:
        base = f"/v1/jobs/{job.id}/artifacts"
        return cls(job=job.id, summary=job.result, report=report,
                   mesh_url=f"{base}/mesh.ply", cameras_url=f"{base}/cameras.json",
                   points_url=f"{base}/points.ply", report_url=f"{base}/report.json")


class SamplesPublic(BaseModel):
    """The extract job's outcome: its result and the parts of its report.json."""

    job: str
    summary: JsonObject | None = Field(description="The extract job's result")
    stats: JsonValue = None
    dense: JsonValue = None
    masked: JsonValue = None
    holdout_images: JsonValue = None
    warnings: JsonValue = None
    timings_s: JsonValue = None
    report_url: str

    @classmethod
    def of(cls, job: Job, report: JsonObject) -> SamplesPublic:
        return cls(job=job.id, summary=job.result, stats=report.get("stats"),
                   dense=report.get("dense"), masked=report.get("masked"),
                   holdout_images=report.get("holdout_images"),
                   warnings=report.get("warnings"), timings_s=report.get("timings_s"),
                   report_url=f"/v1/jobs/{job.id}/artifacts/report.json")


# --- materials ------------------------------------------------------------------------

#: The models of the samples the web viewer has a module of its own for
#: (web/viewer/models/<name>.js, picked by the package's model name).
SAMPLE_VIEWERS = ("microfacet", "ssf")


@functools.cache
def viewer_models() -> frozenset[str]:
    """Models the web viewer draws (docs/material-format.md), from the registry: the sample
    models with a module of their own and every dense model (``consumes == "dense"``: drawn
    from its package's directional part by web/viewer/models/dense.js). The others, and
    names the registry no longer knows, get no ``viewer_url``."""
    from fitting.registry import MODELS  # numba, scipy: loaded when first asked

    return frozenset(name for name, e in MODELS.items()
                     if e.consumes == "dense" or name in SAMPLE_VIEWERS)


class MaterialPublic(BaseModel):
    id: str
    capture_id: str | None
    model: str
    params: JsonObject
    size: int
    created_at: str | None
    report: JsonObject | None
    header: JsonObject | None = None
    package_url: str
    viewer_url: str | None = None
    """The web viewer's page for this material (null for models it cannot draw)."""
    mesh_url: str
    texels_url: str

    @classmethod
    def of(cls, job: Job, art: Artifact, *, header: JsonObject | None = None,
           secret: str | None = None) -> MaterialPublic:
        """``secret``: the answer of a share link (its URLs go through the link)."""
        base = f"/v1/shared/{secret}" if secret else f"/v1/materials/{job.id}"
        model = str(job.params.get("model", ""))
        viewer = (None if model not in viewer_models()
                  else f"/viewer/shared/{secret}" if secret else f"/viewer/{job.id}")
        return cls(id=job.id, capture_id=job.capture_id, model=model,
                   params=job.params.get("params", {}), size=art.size,
                   created_at=job.finished_at.isoformat() if job.finished_at else None,
                   report=job.result, header=header, package_url=f"{base}/package",
                   viewer_url=viewer, mesh_url=f"{base}/mesh.ply", texels_url=f"{base}/texels")


class MaterialsPublic(BaseModel):
    items: list[MaterialPublic]
    total: int


class SharePublic(BaseModel):
    id: str
    url: str | None = None
    created_at: str
    revoked: bool

    @classmethod
    def of(cls, share: Share, secret: str | None = None) -> SharePublic:
        """``secret``: only in the answer that creates the link."""
        return cls(id=share.id, url=f"/v1/shared/{secret}" if secret else None,
                   created_at=share.created_at.isoformat(), revoked=share.revoked)


# --- fit models -----------------------------------------------------------------------


class ModelPublic(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "name": "ssf", "summary": "Sum of separable functions fitted to irregular samples "
        "(ALGORITHMS.md §2).", "consumes": "samples", "needs": [],
        "params": {"type": "object", "additionalProperties": False, "properties": {
            "components": {"type": "integer", "default": 4}}}}]})

    name: str
    summary: str = Field(description="The first line of the model's documentation")
    consumes: Literal["samples", "dense"] = Field(description=(
        "What the model is fitted to: the irregular samples (every rig) or the dense "
        "(view, light, texel, channel) tensor (rigs with fixed cameras and lights)"))
    needs: list[str] = Field(description=(
        "Extra data the fit job gives the model (`directions`: the capture's local view and "
        "light directions)"))
    params: JsonObject = Field(description=(
        "JSON Schema of the model's `params` (a fit request's), with the defaults a fit uses"))


# --- rigs -----------------------------------------------------------------------------


class RigVersionPublic(BaseModel):
    id: str
    version: int
    kind: str
    created_at: str
    calibration: JsonObject

    @classmethod
    def of(cls, rv: RigVersion, kind: str | None = None) -> RigVersionPublic:
        """``kind``: the rig's (default: the one the calibration names)."""
        return cls(id=rv.rig_id, version=rv.version,
                   kind=kind if kind is not None else str(rv.calibration.get("kind", "")),
                   created_at=rv.created_at.isoformat(), calibration=rv.calibration)


class RigPublic(BaseModel):
    id: str
    kind: str
    latest_version: int
    versions: list[int] = []


# --- tokens ---------------------------------------------------------------------------


class TokenCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"scopes": ["upload"], "name": "dome rig 2"}]})
    scopes: list[Literal["read", "upload", "admin"]] = Field(min_length=1)
    name: str = Field("", max_length=200)


class TokenPublic(BaseModel):
    id: str
    name: str
    scopes: list[str]
    created_at: str
    last_used_at: str | None = None
    revoked: bool

    @classmethod
    def of(cls, t: Token) -> TokenPublic:
        return cls(id=t.id, name=t.name, scopes=list(t.scopes),
                   created_at=t.created_at.isoformat(),
                   last_used_at=t.last_used_at.isoformat() if t.last_used_at else None,
                   revoked=t.revoked)


class TokenCreated(TokenPublic):
    token: str = Field(description="The secret. It is shown only in this answer.")

    @classmethod
    def created(cls, t: Token, secret: str) -> TokenCreated:
        return cls(**TokenPublic.of(t).model_dump(), token=secret)


# --- photo comparison (service/routes/viewer.py) -----------------------------------------

class ShotCamera(BaseModel):
    """A registered camera, at the size its photo is served. Rig frame (metres), the mesh's
    frame; OpenCV axes (x right, y down, z forward); ``K`` in the COLMAP convention (pixel
    (r, c) spans [c, c+1] × [r, r+1], its centre at +0.5), so a point X projects to
    u = (K (R X + t))₀ / (K (R X + t))₂ on [0, width]."""

    width: int
    height: int
    K: list[list[float]]
    cam_from_world: list[list[float]]
    distortion: list[float]
    eye: list[float]
    reduction: int
    sensor: str


class ShotPublic(BaseModel):
    id: int
    view: str
    light: str
    file: str
    heldout: bool
    light_position: list[float]
    intensity: list[float]
    camera: ShotCamera
    photo_url: str


class ShotsPublic(BaseModel):
    items: list[ShotPublic]
    heldout: list[int]
    photo_format: str


class TexelSamplesPublic(BaseModel):
    """One texel's measured samples from the capture's sample store (the texel inspector):
    directions in the texel's local frame (normal +z, tangent +x), ``value`` = cos θi · ρ,
    linear RGB (``L · d² / I``), as the fit saw them. At most ``limit`` of the texel's
    ``n_samples``, evenly spaced in the store's order (by image) when there are more."""

    texel: int
    n_samples: int
    returned: int
    wi: list[list[float]]
    wo: list[list[float]]
    value: list[list[float]]
    weight: list[float]
    holdout: list[bool]
    image: list[int]
