"""The capture manifest: the wire format in which a rig describes an upload.

A manifest lists every file of a capture (path, size, sha256), the sensors (COLMAP camera
models), views (camera poses, ``cam_from_world`` 3×4, COLMAP/OpenCV convention), lights
(point lights in the rig frame, or coaxial lights as an offset in the camera frame) and
the images (file × view × light × exposure). Calibration either comes inline or from a
versioned rig calibration referenced by ``{id, version}``.

Three layers of checking:

* pydantic field validation (types, shapes, counts, unsafe paths) — use
  :func:`parse_manifest` to turn malformed JSON or a ``ValidationError`` into problems;
* :func:`manifest_problems` — semantic cross-references (unknown ids, duplicates,
  negative intensities, rig-kind rules, missing exposures);
* :func:`resolve` — merges a rig calibration in and returns a :class:`ResolvedCapture`
  with numpy arrays, in metres, so downstream code never cares where calibration came from.

Every problem is a :class:`Problem` ``{file, field, reason}`` where ``field`` is a JSON
path such as ``images[3].light``.
"""

from __future__ import annotations

import json
import re
import unicodedata
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import PurePosixPath
from typing import Annotated, Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from acquisition import strictjson
from acquisition.camera import (  # the lens tables live with the camera; re-exported
    CAMERA_MODELS,
    OPENCV_DISTORTION,
    camera_model_problem,
    intrinsics,
    opencv_distortion,
)
from acquisition.rig import RigKind, RigProfile, kinds_where, names, profile

FORMAT_VERSION: Literal["1.0"] = "1.0"
SCHEMA_ID = "https://matacq.example/schemas/capture/1.0"

IMAGE_SUFFIXES = {".exr": "image/x-exr", ".png": "image/png", ".jpg": "image/jpeg",
                  ".jpeg": "image/jpeg", ".tif": "image/tiff", ".tiff": "image/tiff"}
LDR_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff"}
LENGTH_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
INT32_MAX = 2**31 - 1  # rig versions are 32-bit database columns

Id = Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.:\-]+$")]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# ----------------------------------------------------------------------------- problems


class Problem(BaseModel):
    """One thing wrong with a capture: which file (if any), where (JSON path), and why."""

    model_config = ConfigDict(frozen=True)

    file: str | None = None
    field: str
    reason: str


def json_path(loc: Iterable[str | int]) -> str:
    """``("images", 3, "light") -> "images[3].light"``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


class ManifestError(ValueError):
    """Raised by :func:`resolve` when the manifest has problems; carries them."""

    def __init__(self, problems: Sequence[Problem]):
        self.problems = list(problems)
        lines = "; ".join(f"{p.field}: {p.reason}" for p in self.problems[:5])
        more = f" (+{len(self.problems) - 5} more)" if len(self.problems) > 5 else ""
        super().__init__(f"{len(self.problems)} problem(s) in capture manifest: {lines}{more}")


# ----------------------------------------------------------------------------- pieces


def check_relative_path(path: str) -> str:
    """Validate a capture-relative POSIX path; returns it unchanged or raises ValueError."""
    if path == "":
        raise ValueError("path is empty")
    if "\\" in path:
        raise ValueError("path contains a backslash; use '/' as the separator")
    if "\x00" in path or any(ord(c) < 32 for c in path):
        raise ValueError("path contains a control character")
    if path.startswith("/") or re.match(r"^[A-Za-z]:", path):
        raise ValueError("path is absolute; paths are relative to the capture root")
    parts = path.split("/")
    if any(p == ".." for p in parts):
        raise ValueError("path contains '..'; paths must stay inside the capture")
    if any(p in ("", ".") for p in parts):
        raise ValueError("path has an empty or '.' component; write it in normal form")
    if len(path) > 1024:
        raise ValueError("path is longer than 1024 characters")
    return path


def nfc(path: str) -> str:
    """File names are compared in Unicode NFC: ``café`` typed (NFC) and ``café`` from a
    macOS file system (NFD) are one file."""
    return unicodedata.normalize("NFC", path)


#: A reference to a declared file (compared with ``files[].path`` after NFC).
FileRef = Annotated[str, AfterValidator(nfc)]


class Sensor(_Model):
    """A camera sensor with COLMAP intrinsics (COLMAP pixel convention: centres at +0.5)."""

    id: Id
    model: Annotated[str, Field(json_schema_extra={"enum": list(OPENCV_DISTORTION)})]
    width: int = Field(gt=0, le=65536)
    height: int = Field(gt=0, le=65536)
    params: list[float]

    @field_validator("model")
    @classmethod
    def _supported_model(cls, model: str, info: ValidationInfo) -> str:
        problem = camera_model_problem(model)
        if problem is not None:
            who = info.data.get("id")
            raise ValueError(f"sensor {who!r}: {problem}" if who else problem)
        return model

    @model_validator(mode="after")
    def _param_count(self) -> Sensor:
        names = CAMERA_MODELS[self.model]
        if len(self.params) != len(names):
            raise ValueError(
                f"camera model {self.model} takes {len(names)} params "
                f"({', '.join(names)}), got {len(self.params)}"
            )
        focal = [v for n, v in zip(names, self.params, strict=True) if n.startswith("f")]
        if any(f <= 0 for f in focal):
            raise ValueError("focal lengths must be > 0")
        return self


PoseKind = Literal["known", "approximate", "unknown"]


class View(_Model):
    """A camera position. ``cam_from_world`` is [R|t] mapping rig-frame points to the camera."""

    id: Id
    sensor: Id
    cam_from_world: list[list[float]] | None = None
    pose: PoseKind = "unknown"

    @field_validator("cam_from_world")
    @classmethod
    def _rigid(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        if value is None:
            return value
        if len(value) != 3 or any(len(row) != 4 for row in value):
            raise ValueError("cam_from_world must be a 3x4 matrix [R|t] (3 rows of 4 numbers)")
        m = np.asarray(value, dtype=np.float64)
        rot = m[:, :3]
        err = float(np.abs(rot.T @ rot - np.eye(3)).max())
        if err > 1e-4:
            raise ValueError(f"rotation part of cam_from_world is not orthonormal (max |RᵀR − I| = {err:.2g})")
        if np.linalg.det(rot) < 0:
            raise ValueError("rotation part of cam_from_world is a reflection (det < 0)")
        return value


class Light(_Model):
    """A point light. Dome/planar: ``position`` in the rig frame. Coaxial: ``offset`` in the
    camera frame (x right, y down, z forward) of whichever view shoots the image.
    ``intensity``: RGB radiant intensity (W/sr or any consistent unit), each ≥ 0."""

    id: Id
    position: Vec3 | None = None
    offset: Vec3 | None = None
    intensity: Vec3


class RigRef(_Model):
    """A reference to a stored, versioned rig calibration."""

    id: Id
    version: int = Field(ge=1, le=INT32_MAX)


class Rig(_Model):
    kind: RigKind
    calibration: RigRef | None = None


class Units(_Model):
    length: Literal["m", "cm", "mm"] = "m"


class RigCalibration(_Model):
    """A versioned rig calibration (``POST /v1/rigs``): what a fixed rig knows about itself."""

    format_version: str = FORMAT_VERSION
    id: Id
    version: int | None = Field(default=None, ge=1, le=INT32_MAX)
    kind: RigKind
    units: Units | None = None
    sensors: list[Sensor] = Field(default_factory=list)
    views: list[View] = Field(default_factory=list)
    lights: list[Light] = Field(default_factory=list)
    notes: str | None = None


FileRole = Literal[
    "image", "registration", "geometry", "colmap", "response_curve", "mask", "other",
]


class FileEntry(_Model):
    """One uploaded file: every byte of a capture is declared here before upload."""

    path: str = Field(min_length=1, max_length=1024)
    size: int = Field(ge=0)
    sha256: str
    media_type: str | None = None
    role: FileRole | None = None

    @field_validator("path")
    @classmethod
    def _path(cls, value: str) -> str:
        return nfc(check_relative_path(value))

    @field_validator("sha256")
    @classmethod
    def _digest(cls, value: str) -> str:
        if not _HEX64.match(value):
            raise ValueError("sha256 must be 64 lowercase hexadecimal digits")
        return value


class Image(_Model):
    """One exposure: a file shot from ``view`` with ``light`` on."""

    file: FileRef
    view: Id
    light: Id
    exposure_s: float | None = Field(default=None, gt=0)
    bracket: str | None = Field(default=None, min_length=1, max_length=128)


class RegistrationImage(_Model):
    """An image for geometry registration (e.g. all lights on); ``lights`` None = all."""

    file: FileRef
    view: Id
    lights: list[Id] | None = None
    exposure_s: float | None = Field(default=None, gt=0)


class Geometry(_Model):
    """An uploaded scan. ``frame='rig'``: already in the rig frame; ``'unknown'``: align it."""

    file: FileRef
    format: Literal["ply", "obj"]
    frame: Literal["rig", "unknown"] = "unknown"


class ColourEncoding(_Model):
    """How LDR pixel codes relate to linear values. EXR files are always linear.

    ``response_curve``: a file (CSV, one row per code value 0..2^bits−1, three columns R,G,B)
    giving the linear value of each code, on the same scale for every exposure."""

    encoding: Literal["linear", "srgb", "response_curve"] = "linear"
    response_curve: FileRef | None = None

    @model_validator(mode="after")
    def _curve(self) -> ColourEncoding:
        if self.encoding == "response_curve" and not self.response_curve:
            raise ValueError("encoding 'response_curve' needs the response_curve file")
        if self.encoding != "response_curve" and self.response_curve:
            raise ValueError("response_curve given but encoding is not 'response_curve'")
        return self


class BaselineReference(_Model):
    """A known distance between the centres of two views."""

    kind: Literal["baseline"] = "baseline"
    view_a: Id
    view_b: Id
    distance: float = Field(gt=0)


class BoardReference(_Model):
    """An ArUco grid or ChArUco board visible in the images (OpenCV dictionary names)."""

    kind: Literal["aruco", "charuco"]
    dictionary: str = Field(pattern=r"^DICT_[A-Z0-9_]+$")
    squares_x: int = Field(gt=0)
    squares_y: int = Field(gt=0)
    square_length: float = Field(gt=0)
    marker_length: float = Field(gt=0)

    @model_validator(mode="after")
    def _lengths(self) -> BoardReference:
        if self.marker_length >= self.square_length and self.kind == "charuco":
            raise ValueError("ChArUco marker_length must be smaller than square_length")
        return self


ScaleReference = Annotated[BaselineReference | BoardReference, Field(discriminator="kind")]


class CaptureManifest(_Model):
    """The capture manifest (``POST /v1/captures`` body). Lengths in ``units.length``."""

    format_version: Literal["1.0"] = FORMAT_VERSION
    name: str | None = Field(default=None, max_length=200)
    rig: Rig
    units: Units = Field(default_factory=Units)
    sensors: list[Sensor] = Field(default_factory=list)
    views: list[View] = Field(default_factory=list)
    lights: list[Light] = Field(default_factory=list)
    files: list[FileEntry]
    images: list[Image] = Field(min_length=1)
    registration_images: list[RegistrationImage] = Field(default_factory=list)
    geometry: Geometry | None = None
    colmap_sparse: list[FileRef] | None = None
    colour: ColourEncoding = Field(default_factory=ColourEncoding)
    scale_reference: ScaleReference | None = None
    metadata: dict[str, Any] = Field(default_factory=dict)


def capture_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of :class:`CaptureManifest`."""
    schema = CaptureManifest.model_json_schema()
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": SCHEMA_ID,
            **schema}


def rig_schema() -> dict[str, Any]:
    """The JSON Schema of :class:`RigCalibration`."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            **RigCalibration.model_json_schema()}


def to_json(model: BaseModel) -> str:
    """Readable JSON of a manifest or rig calibration: indent 2, number lists on one line."""
    text = json.dumps(model.model_dump(mode="json", exclude_none=True), indent=2)
    return _NUMBER_LIST.sub(lambda m: "[" + ", ".join(m.group(1).split()).replace(",,", ",")
                            + "]", text) + "\n"


_NUMBER_LIST = re.compile(r"\[\s*((?:-?[0-9][0-9.eE+-]*,?\s*)+)\]")


# ----------------------------------------------------------------------------- parsing


def _file_at(obj: Any, loc: tuple[Any, ...]) -> str | None:
    """The file a validation error is about, where the location names one."""
    try:
        if loc[0] == "files":
            path = obj["files"][loc[1]]["path"]
        elif loc[0] in ("images", "registration_images"):
            path = obj[loc[0]][loc[1]]["file"]
        elif loc[0] == "geometry":
            path = obj["geometry"]["file"]
        else:
            return None
    except (KeyError, IndexError, TypeError):
        return None
    return path if isinstance(path, str) else None


def validation_problems(err: ValidationError, obj: Any = None) -> list[Problem]:
    """A pydantic error as problems (JSON path, the message without pydantic's prefix)."""
    out = []
    for e in err.errors(include_url=False):
        msg = str(e["msg"]).removeprefix("Value error, ")
        loc = tuple(e["loc"])
        out.append(Problem(file=_file_at(obj, loc) if loc else None,
                           field=json_path(loc) or "$", reason=msg))
    return out


def _load(data: bytes | str | dict[str, Any]) -> tuple[Any, list[Problem]]:
    """JSON text through :func:`strictjson.loads` (depth, NaN, NUL, surrogates refused);
    a dict is checked for the same string problems."""
    try:
        if isinstance(data, bytes | str):
            return strictjson.loads(data), []
        strictjson.check_strings(data)
        return data, []
    except json.JSONDecodeError as exc:
        return None, [Problem(field="$", reason=f"malformed JSON at line {exc.lineno} "
                              f"column {exc.colno}: {exc.msg}")]
    except UnicodeDecodeError as exc:
        return None, [Problem(field="$", reason=f"malformed JSON: {exc}")]
    except strictjson.JSONInputError as exc:
        return None, [Problem(field=exc.field, reason=exc.reason)]


def parse_manifest(data: bytes | str | dict[str, Any]) -> tuple[CaptureManifest | None, list[Problem]]:
    """Parse JSON (bytes/str) or a dict. Returns the manifest, or None and the problems."""
    obj, problems = _load(data)
    if problems:
        return None, problems
    if not isinstance(obj, dict):
        return None, [Problem(field="$", reason="manifest must be a JSON object")]
    try:
        return CaptureManifest.model_validate(obj), []
    except ValidationError as err:
        return None, validation_problems(err, obj)


def parse_rig_calibration(data: bytes | str | dict[str, Any]) -> tuple[RigCalibration | None, list[Problem]]:
    """Like :func:`parse_manifest` for a rig calibration, including :func:`rig_problems`."""
    obj, problems = _load(data)
    if problems:
        return None, problems
    try:
        rig = RigCalibration.model_validate(obj)
    except ValidationError as err:
        return None, validation_problems(err, obj)
    problems = rig_problems(rig)
    return (rig if not problems else None), problems


# ----------------------------------------------------------------------------- semantics


def _duplicates(ids: Sequence[str]) -> set[str]:
    return {k for k, n in Counter(ids).items() if n > 1}


def _check_lights(lights: Sequence[Light], prefix: str, kind: RigKind) -> list[Problem]:
    out = []
    in_camera = profile(kind).light_frame == "camera"
    for i, light in enumerate(lights):
        where = f"{prefix}[{i}]"
        neg = [c for c, v in zip("RGB", light.intensity, strict=True) if v < 0]
        if neg:
            out.append(Problem(field=f"{where}.intensity",
                               reason=f"light {light.id!r} has negative intensity in "
                               f"channel(s) {', '.join(neg)}: {light.intensity}"))
        if in_camera:
            if light.offset is None:
                out.append(Problem(field=f"{where}.offset", reason=f"{kind} light {light.id!r} "
                                   "needs an offset in the camera frame (position is not used)"))
            if light.position is not None:
                out.append(Problem(field=f"{where}.position", reason=f"{kind} lights move with "
                                   "the camera: give offset, not position"))
        else:
            if light.position is None:
                out.append(Problem(field=f"{where}.position",
                                   reason=f"{kind} light {light.id!r} needs a position in the rig frame"))
            if light.offset is not None:
                camera_kinds = names(kinds_where(lambda p: p.light_frame == "camera"))
                out.append(Problem(field=f"{where}.offset",
                                   reason=f"offset is only for {camera_kinds} rigs; this rig is {kind}"))
    return out


def _check_views(views: Sequence[View], prefix: str, kind: RigKind,
                 sensor_ids: set[str]) -> list[Problem]:
    out = []
    needs_pose = profile(kind).needs_view_poses
    for i, view in enumerate(views):
        where = f"{prefix}[{i}]"
        if view.sensor not in sensor_ids:
            out.append(Problem(field=f"{where}.sensor",
                               reason=f"view {view.id!r} names unknown sensor {view.sensor!r}"))
        if view.pose in ("known", "approximate") and view.cam_from_world is None:
            out.append(Problem(field=f"{where}.cam_from_world",
                               reason=f"pose is {view.pose!r} but cam_from_world is missing"))
        if view.pose == "unknown" and view.cam_from_world is not None:
            out.append(Problem(field=f"{where}.pose", reason="cam_from_world is given but pose "
                               "says 'unknown'; say 'known' or 'approximate'"))
        if needs_pose and view.cam_from_world is None:
            out.append(Problem(field=f"{where}.cam_from_world",
                               reason=f"a {kind} rig needs every view's pose (known or approximate) "
                               "from the manifest or a rig calibration"))
    return out


class _HasId(Protocol):
    """A sensor, view or light: what the duplicate-id checks read."""

    @property
    def id(self) -> str: ...


def rig_problems(rig: RigCalibration) -> list[Problem]:
    """Semantic problems of a rig calibration (duplicate ids, unknown sensors, lights)."""
    out: list[Problem] = []
    groups: tuple[tuple[str, Sequence[_HasId]], ...] = (
        ("sensors", rig.sensors), ("views", rig.views), ("lights", rig.lights))
    for name, items in groups:
        dup = _duplicates([x.id for x in items])
        for i, x in enumerate(items):
            if x.id in dup:
                out.append(Problem(field=f"{name}[{i}].id", reason=f"duplicate id {x.id!r}"))
    out += _check_views(rig.views, "views", rig.kind, {s.id for s in rig.sensors})
    out += _check_lights(rig.lights, "lights", rig.kind)
    return out


def manifest_problems(manifest: CaptureManifest, rig: RigCalibration | None = None) -> list[Problem]:
    """Every semantic problem of a parsed manifest (empty list = consistent).

    ``rig`` is the stored calibration that ``manifest.rig.calibration`` references (the
    caller looks it up); a reference without a calibration is itself a problem.
    """
    out: list[Problem] = []
    kind = manifest.rig.kind
    ref = manifest.rig.calibration

    # --- the rig reference
    rig_sensors: list[Sensor] = []
    rig_views: list[View] = []
    rig_lights: list[Light] = []
    if ref is not None:
        if rig is None:
            # everything else would cascade into unknown sensors/views/lights
            return [Problem(field="rig.calibration", reason=f"rig calibration {ref.id!r} "
                            f"version {ref.version} was not found")]
        else:
            if rig.id != ref.id or (rig.version is not None and rig.version != ref.version):
                out.append(Problem(field="rig.calibration", reason=f"supplied calibration is "
                                   f"{rig.id!r} v{rig.version}, manifest references "
                                   f"{ref.id!r} v{ref.version}"))
            if rig.kind != kind:
                out.append(Problem(field="rig.kind", reason=f"manifest says '{kind}' but rig "
                                   f"calibration {rig.id!r} is '{rig.kind}'"))
            if (rig.units or Units()).length != manifest.units.length:
                out.append(Problem(field="units.length", reason="manifest and rig calibration "
                                   "use different length units"))
            rig_sensors, rig_views, rig_lights = rig.sensors, rig.views, rig.lights
    elif rig is not None:
        out.append(Problem(field="rig.calibration",
                           reason="a rig calibration was supplied but the manifest does not reference one"))

    # --- ids: manifest entries must not collide with each other or with the rig's
    pairs: tuple[tuple[str, Sequence[_HasId], Sequence[_HasId]], ...] = (
        ("sensors", manifest.sensors, rig_sensors),
        ("views", manifest.views, rig_views),
        ("lights", manifest.lights, rig_lights))
    for name, mine, theirs in pairs:
        dup = _duplicates([x.id for x in mine])
        rig_ids = {x.id for x in theirs}
        for i, x in enumerate(mine):
            if x.id in dup:
                out.append(Problem(field=f"{name}[{i}].id", reason=f"duplicate id {x.id!r}"))
            elif x.id in rig_ids:
                out.append(Problem(field=f"{name}[{i}].id", reason=f"id {x.id!r} is already "
                                   "defined by the referenced rig calibration"))

    sensors = {s.id: s for s in [*rig_sensors, *manifest.sensors]}
    views = {v.id: v for v in [*rig_views, *manifest.views]}
    lights = {x.id: x for x in [*rig_lights, *manifest.lights]}
    if not sensors:
        out.append(Problem(field="sensors", reason="no sensors: give them inline or reference a rig"))
    if not lights:
        out.append(Problem(field="lights", reason="no lights: give them inline or reference a rig"))
    out += _check_views(manifest.views, "views", kind, set(sensors))
    out += _check_lights(manifest.lights, "lights", kind)

    # --- files
    paths = [f.path for f in manifest.files]
    dup_paths = _duplicates(paths)
    folded = Counter(p.casefold() for p in paths)
    for i, f in enumerate(manifest.files):
        if f.path in dup_paths:
            out.append(Problem(file=f.path, field=f"files[{i}].path",
                               reason=f"duplicate file path {f.path!r}"))
        elif folded[f.path.casefold()] > 1:
            out.append(Problem(file=f.path, field=f"files[{i}].path",
                               reason="file paths differ only in letter case"))
    by_path = {f.path: f for f in manifest.files}
    folders: dict[str, str] = {}  # every folder some path lies in -> the first such path
    for p in paths:
        cut = p.find("/")
        while cut != -1:
            folders.setdefault(p[:cut], p)
            cut = p.find("/", cut + 1)
    for i, f in enumerate(manifest.files):
        if f.path in folders:
            out.append(Problem(file=f.path, field=f"files[{i}].path",
                               reason=f"path is also used as a folder (e.g. {folders[f.path]!r})"))

    def need_file(path: str, where: str, image: bool = False) -> None:
        if path not in by_path:
            out.append(Problem(file=path, field=where,
                               reason=f"file {path!r} is not listed in files"))
            return
        if image and PurePosixPath(path).suffix.lower() not in IMAGE_SUFFIXES:
            out.append(Problem(file=path, field=where, reason=f"{path!r} is not an image "
                               f"file (expected one of {', '.join(sorted(IMAGE_SUFFIXES))})"))

    # --- images
    used_files: dict[str, list[int]] = {}
    keys: dict[tuple[str, str, float | None, str | None], int] = {}
    for i, im in enumerate(manifest.images):
        where = f"images[{i}]"
        need_file(im.file, f"{where}.file", image=True)
        used_files.setdefault(im.file, []).append(i)
        if im.view not in views:
            out.append(Problem(file=im.file, field=f"{where}.view",
                               reason=f"unknown view {im.view!r}"))
        if im.light not in lights:
            out.append(Problem(file=im.file, field=f"{where}.light",
                               reason=f"unknown light {im.light!r}"))
        key = (im.view, im.light, im.exposure_s, im.bracket)
        if key in keys:
            out.append(Problem(file=im.file, field=where, reason=f"duplicate image: "
                               f"images[{keys[key]}] has the same view {im.view!r}, light "
                               f"{im.light!r} and exposure {im.exposure_s}"))
        else:
            keys[key] = i
        ldr = PurePosixPath(im.file).suffix.lower() in LDR_SUFFIXES
        if im.exposure_s is None:
            if im.bracket is not None:
                out.append(Problem(file=im.file, field=f"{where}.exposure_s",
                                   reason="images in a bracket group need exposure_s"))
            elif ldr and manifest.colour.encoding != "linear":
                out.append(Problem(file=im.file, field=f"{where}.exposure_s",
                                   reason="LDR images need exposure_s to be linearised"))
    for path, idx in used_files.items():
        if len(idx) > 1:
            out.append(Problem(file=path, field=f"images[{idx[1]}].file",
                               reason=f"file is used by {len(idx)} images ({idx})"))
    groups: dict[str, set[tuple[str, str]]] = {}
    for im in manifest.images:
        if im.bracket is not None:
            groups.setdefault(im.bracket, set()).add((im.view, im.light))
    for g, members in sorted(groups.items()):
        if len(members) > 1:
            out.append(Problem(field="images", reason=f"bracket group {g!r} mixes several "
                               f"view/light pairs: {sorted(members)}"))

    # --- registration images, geometry, colmap, colour
    for i, reg in enumerate(manifest.registration_images):
        where = f"registration_images[{i}]"
        need_file(reg.file, f"{where}.file", image=True)
        if reg.view not in views:
            out.append(Problem(file=reg.file, field=f"{where}.view",
                               reason=f"unknown view {reg.view!r}"))
        for j, lid in enumerate(reg.lights or []):
            if lid not in lights:
                out.append(Problem(file=reg.file, field=f"{where}.lights[{j}]",
                                   reason=f"unknown light {lid!r}"))
    if manifest.geometry is not None:
        need_file(manifest.geometry.file, "geometry.file")
        suffix = PurePosixPath(manifest.geometry.file).suffix.lower().lstrip(".")
        if suffix != manifest.geometry.format:
            out.append(Problem(file=manifest.geometry.file, field="geometry.format",
                               reason=f"format is {manifest.geometry.format!r} but the file "
                               f"ends in .{suffix}"))
    for i, p in enumerate(manifest.colmap_sparse or []):
        need_file(p, f"colmap_sparse[{i}]")
    if manifest.colmap_sparse is not None:
        names = {PurePosixPath(p).stem for p in manifest.colmap_sparse}
        missing = {"cameras", "images", "points3D"} - names
        if missing:
            out.append(Problem(field="colmap_sparse", reason="a COLMAP sparse model needs "
                               f"cameras, images and points3D; missing {sorted(missing)}"))
    if manifest.colour.response_curve:
        need_file(manifest.colour.response_curve, "colour.response_curve")

    # --- scale reference
    sr = manifest.scale_reference
    if isinstance(sr, BaselineReference):
        for name in ("view_a", "view_b"):
            vid = getattr(sr, name)
            if vid not in views:
                out.append(Problem(field=f"scale_reference.{name}", reason=f"unknown view {vid!r}"))
        if sr.view_a == sr.view_b:
            out.append(Problem(field="scale_reference.view_b",
                               reason="a baseline needs two different views"))
    if profile(kind).needs_scale_reference:
        if views and all(v.cam_from_world is None for v in views.values()) and sr is None:
            out.append(Problem(field="scale_reference", reason="no view has a pose, so metric "
                               "scale needs a scale_reference (baseline or board)"))
    return out


def file_problems(manifest: CaptureManifest, root: str | Any, check_digest: bool = True) -> list[Problem]:
    """Files of ``manifest`` on disk under ``root``: present, declared size, sha256."""
    import hashlib
    from pathlib import Path

    base = Path(root)
    out: list[Problem] = []
    for i, f in enumerate(manifest.files):
        p = base / f.path
        if not p.is_file():
            out.append(Problem(file=f.path, field=f"files[{i}]", reason="file is missing"))
            continue
        size = p.stat().st_size
        if size != f.size:
            out.append(Problem(file=f.path, field=f"files[{i}].size",
                               reason=f"declared {f.size} bytes, file has {size}"))
            continue
        if check_digest:
            h = hashlib.sha256()
            with p.open("rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(chunk)
            if h.hexdigest() != f.sha256:
                out.append(Problem(file=f.path, field=f"files[{i}].sha256",
                                   reason=f"sha256 mismatch: declared {f.sha256[:12]}…, "
                                   f"file has {h.hexdigest()[:12]}…"))
    return out


# ----------------------------------------------------------------------------- resolved


@dataclass(frozen=True)
class ResolvedSensor:
    id: str
    model: str
    width: int
    height: int
    params: NDArray[np.float64]

    @property
    def K(self) -> NDArray[np.float64]:
        """3×3 intrinsics in the COLMAP convention (pixel centres at +0.5)."""
        return intrinsics(self.model, self.params)

    @property
    def distortion(self) -> NDArray[np.float64]:
        """OpenCV distortion coefficients (k1, k2, p1, p2[, k3…]); ValueError for a model
        the OpenCV path cannot project (see :data:`OPENCV_DISTORTION`)."""
        problem = camera_model_problem(self.model)
        if problem is not None:
            raise ValueError(f"sensor {self.id!r}: {problem}")
        return opencv_distortion(self.model, self.params)


@dataclass(frozen=True)
class ResolvedView:
    id: str
    sensor: str
    pose: str
    cam_from_world: NDArray[np.float64] | None  # 3×4, translation in metres

    @property
    def centre(self) -> NDArray[np.float64] | None:
        """Camera centre in the rig frame: −Rᵀt."""
        if self.cam_from_world is None:
            return None
        r, t = self.cam_from_world[:, :3], self.cam_from_world[:, 3]
        return -r.T @ t


@dataclass(frozen=True)
class ResolvedLight:
    id: str
    intensity: NDArray[np.float64]  # (3,)
    position: NDArray[np.float64] | None  # (3,) metres, rig frame
    offset: NDArray[np.float64] | None  # (3,) metres, camera frame (coaxial)

    def position_for(self, cam_from_world: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
        """World position of this light for an image shot with ``cam_from_world``."""
        if self.position is not None:
            return self.position
        if self.offset is None or cam_from_world is None:
            return None
        r, t = cam_from_world[:, :3], cam_from_world[:, 3]
        return r.T @ (self.offset - t)


@dataclass(frozen=True)
class ResolvedImage:
    index: int
    file: str
    view: str
    light: str
    exposure_s: float  # 1.0 where the manifest gave none (linear images)
    bracket: str | None


@dataclass(frozen=True)
class ResolvedCapture:
    """A manifest with its rig calibration merged in; all lengths in metres."""

    kind: RigKind
    sensors: dict[str, ResolvedSensor]
    views: dict[str, ResolvedView]
    lights: dict[str, ResolvedLight]
    images: list[ResolvedImage]
    registration_images: list[RegistrationImage]
    files: dict[str, FileEntry]
    colour: ColourEncoding
    geometry: Geometry | None
    colmap_sparse: list[str] | None
    scale_reference: BaselineReference | BoardReference | None
    manifest: CaptureManifest = field(repr=False)

    @property
    def profile(self) -> RigProfile:
        """What the capture's rig kind means to each stage (:mod:`acquisition.rig`)."""
        return profile(self.kind)

    def light_position(self, image: ResolvedImage) -> NDArray[np.float64] | None:
        """Where the light of ``image`` was (rig frame), None if the pose is unknown."""
        return self.lights[image.light].position_for(self.views[image.view].cam_from_world)

    def sensor_of(self, view_id: str) -> ResolvedSensor:
        return self.sensors[self.views[view_id].sensor]


def resolve(manifest: CaptureManifest, rig: RigCalibration | None = None) -> ResolvedCapture:
    """Merge ``rig`` into ``manifest``; raise :class:`ManifestError` if there are problems."""
    problems = manifest_problems(manifest, rig)
    if problems:
        raise ManifestError(problems)
    scale = LENGTH_UNITS[manifest.units.length]
    sensors = [*(rig.sensors if rig else []), *manifest.sensors]
    views = [*(rig.views if rig else []), *manifest.views]
    lights = [*(rig.lights if rig else []), *manifest.lights]

    def vec(x: list[float] | None) -> NDArray[np.float64] | None:
        return None if x is None else np.asarray(x, dtype=np.float64) * scale

    def pose(m: list[list[float]] | None) -> NDArray[np.float64] | None:
        if m is None:
            return None
        a = np.asarray(m, dtype=np.float64)
        a[:, 3] *= scale
        return a

    sr = manifest.scale_reference
    if isinstance(sr, BaselineReference):
        sr = sr.model_copy(update={"distance": sr.distance * scale})
    elif isinstance(sr, BoardReference):
        sr = sr.model_copy(update={"square_length": sr.square_length * scale,
                                   "marker_length": sr.marker_length * scale})
    return ResolvedCapture(
        kind=manifest.rig.kind,
        sensors={s.id: ResolvedSensor(s.id, s.model, s.width, s.height,
                                      np.asarray(s.params, dtype=np.float64)) for s in sensors},
        views={v.id: ResolvedView(v.id, v.sensor, v.pose, pose(v.cam_from_world)) for v in views},
        lights={x.id: ResolvedLight(x.id, np.asarray(x.intensity, dtype=np.float64),
                                    vec(x.position), vec(x.offset)) for x in lights},
        images=[ResolvedImage(i, im.file, im.view, im.light,
                              im.exposure_s if im.exposure_s is not None else 1.0, im.bracket)
                for i, im in enumerate(manifest.images)],
        registration_images=list(manifest.registration_images),
        files={f.path: f for f in manifest.files},
        colour=manifest.colour,
        geometry=manifest.geometry,
        colmap_sparse=manifest.colmap_sparse,
        scale_reference=sr,
        manifest=manifest,
    )
