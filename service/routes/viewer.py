"""What the web viewer needs besides a material's package: the registered mesh and texel map
the fit descends from (docs/material-format.md, "Texel ↔ UV"), by material id or share link.

The fit's package holds per-texel arrays only; which atlas pixel a texel is, and its normal,
live in the ``texels.zarr`` of the nearest ``register`` ancestor of the fit job. The texel
endpoint sends those arrays (``ij``, ``normal``, ``tangent``) in the package container, so the
viewer lays the parameters out on the atlas itself (T-sized downloads, not H×W ones).
"""

from __future__ import annotations

import io
import math
import struct
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
from fastapi import APIRouter, FastAPI, HTTPException, Query, Request, Response
from fastapi import Path as FastApiPath
from fastapi.responses import FileResponse

from service.auth import ReadToken
from service.deps import INT32_MAX, ServicesDep
from service.errors import ProblemError
from service.http_cache import CACHED_RESPONSES, derived_etag, immutable_response
from service.inputs import StrictRoute
from service.routes.common import refusal
from service.routes.materials import MESH, TEXELS, _get, _shared, registration_of, texel_map_of
from service.schemas import ShotsPublic, TexelSamplesPublic
from service.services import Services
from storage import jobs as jobrepo
from storage.blobs import artifact_tree
from storage.errors import NotFound
from storage.package import write_package

if TYPE_CHECKING:
    from acquisition.texels import TexelMap

router = APIRouter(prefix="/v1/materials", tags=["materials"], route_class=StrictRoute)
shared = APIRouter(prefix="/v1/shared", tags=["materials"], route_class=StrictRoute)

TEXEL_MAP_MEDIA = "application/vnd.matacq.material"
_RESPONSES = {
    **refusal(404, "no such material (or share link)"),
    **refusal(409, "the material's fit descends from no registration (mesh and texel map)"),
    **CACHED_RESPONSES,
}
#: Bumped when what a derived download holds changes (its ETag is over this and its inputs).
TEXELS_ETAG = "texel-map/1"


def _mesh(request: Request, services: Services, job_id: str, public: bool) -> Response:
    arts = registration_of(services, job_id)
    sha = arts[MESH]["sha256"]
    return immutable_response(request, services.blobs.local_path(sha), etag=sha,
                              media_type="application/x-ply", public=public,
                              filename=f"{job_id}.ply")


def texel_map_bytes(tm: TexelMap) -> bytes:
    """The texel map's atlas rows/columns, normals and tangents in the package container."""
    buf = io.BytesIO()
    write_package(buf, model="texel-map", arrays={"ij": tm.ij.astype("<i4"),
                                                  "normal": tm.normal.astype("<f4"),
                                                  "tangent": tm.tangent.astype("<f4")},
                  meta={"resolution": [int(tm.resolution[0]), int(tm.resolution[1])],
                        "n_texels": len(tm)})
    return buf.getvalue()


def _texels(request: Request, services: Services, job_id: str, public: bool) -> Response:
    arts = registration_of(services, job_id)

    def body() -> bytes:
        try:
            return texel_map_bytes(texel_map_of(services, arts))
        except (OSError, ValueError, KeyError) as exc:
            raise ProblemError(409, f"the texel map of material {job_id} cannot be read: {exc}") \
                from None

    return immutable_response(request, body, etag=derived_etag(TEXELS_ETAG, arts[TEXELS]["sha256"]),
                              media_type=TEXEL_MAP_MEDIA, public=public)


@router.get("/{job_id}/mesh.ply", summary="The registered mesh the material is mapped on (PLY "
            "with per-face UVs)", response_class=Response, responses=_RESPONSES)
def material_mesh(job_id: str, request: Request, services: ServicesDep, _: ReadToken) -> Response:
    _get(services, job_id)
    return _mesh(request, services, job_id, public=False)


@router.get("/{job_id}/texels", summary="The material's texel map: atlas row/column and normal "
            "per texel (package container, docs/material-format.md)", response_class=Response,
            responses={200: {"content": {TEXEL_MAP_MEDIA: {}}}, **_RESPONSES})
def material_texels(job_id: str, request: Request, services: ServicesDep, _: ReadToken
                    ) -> Response:
    _get(services, job_id)
    return _texels(request, services, job_id, public=False)


@shared.get("/{secret}/mesh.ply", summary="A shared material's mesh", response_class=Response,
            responses=_RESPONSES)
def shared_mesh(secret: str, request: Request, services: ServicesDep) -> Response:
    job, _art = _shared(services, secret)
    return _mesh(request, services, job.id, public=True)


@shared.get("/{secret}/texels", summary="A shared material's texel map", response_class=Response,
            responses={200: {"content": {TEXEL_MAP_MEDIA: {}}}, **_RESPONSES})
def shared_texels(secret: str, request: Request, services: ServicesDep) -> Response:
    job, _art = _shared(services, secret)
    return _texels(request, services, job.id, public=True)


# ============================================================================ photo comparison
# The shots a material can be compared with: the registered views × lights of the capture it
# was fitted to, as the fit's held-out report relights them (acquisition/relight_report.py):
# the registration's poses and refined lenses, the photo as linear radiance (per second, the
# extraction's HDR merge and vignetting correction), reduced by block means when large.

CAMERAS = "cameras.json"
SAMPLES = "samples.zarr"
EXTRACT_REPORT = "report.json"
PHOTO_MEDIA = "application/vnd.matacq.image"
#: ``MTQI``, version, width, height, channels (little-endian uint32), then float32 LE pixels
#: (rows top to bottom, channels interleaved): linear radiance of the reduced photo.
PHOTO_MAGIC = b"MTQI"
PHOTO_HEADER = struct.Struct("<4sIIII")
PHOTO_ETAG = "photo/2"  # 2: undistorted to the pinhole camera
#: A shot's id: its image's index in the manifest.
ShotId = Annotated[int, FastApiPath(ge=0, le=INT32_MAX, description="the shot's image index in "
                                    "the manifest")]
#: Photos larger than this are served (and their cameras listed) at an integer reduction.
PHOTO_MAX_PIXELS = 512 * 512
_NO_CAMERAS = refusal(409, "the material's fit descends from no registration with cameras, "
                      "or its capture cannot be read back (missing files, invalid manifest)")
_LIST_RESPONSES = {404: _RESPONSES[404], **_NO_CAMERAS}
_SHOT_RESPONSES = {**_RESPONSES, **_NO_CAMERAS}


@dataclass
class _Comparison:
    capture: Any  # ResolvedCapture with the registered poses and lenses
    shots: dict[int, Any]  # shot id → Shot (registered views only)
    heldout: list[int]
    options: Any  # ExtractOptions
    files: dict[str, str]  # capture path → sha256
    cameras_sha: str
    options_sha: str


def _comparison(services: Services, job: Any) -> _Comparison:
    """The capture, registration and extraction options of a material's fit; 409 saying what
    is missing."""
    import json

    from acquisition.extract import ExtractOptions, group_shots
    from acquisition.manifest import CaptureManifest, RigCalibration, resolve
    from acquisition.registration.outputs import read_cameras
    from service.jobs.pipeline import registered_capture
    from storage import captures as caprepo

    with services.db.session() as s:
        reg = jobrepo.nearest_ancestor_artifacts(s, job.id, (MESH, TEXELS, CAMERAS))
        ext = jobrepo.nearest_ancestor_artifacts(s, job.id, (SAMPLES,)) or {}
        cap = None
        if job.capture_id is not None:
            try:
                cap = caprepo.get_capture(s, job.capture_id)
            except caprepo.NotFound:
                cap = None
        if cap is not None:
            files = {f.path: f.sha256 for f in cap.files}
            manifest, rig_id, rig_version = cap.manifest, cap.rig_id, cap.rig_version
            calibration = (None if rig_id is None else
                           caprepo.get_rig_version(s, rig_id, rig_version).calibration)
    if reg is None:
        raise ProblemError(409, f"material {job.id} descends from no registration with cameras: "
                           "there are no registered shots to compare it with")
    if cap is None:
        raise ProblemError(409, f"material {job.id} has no capture to compare it with")
    heldout: list[int] = []
    opts = ExtractOptions.from_params({})
    options_sha = ""
    if EXTRACT_REPORT in ext:
        options_sha = ext[EXTRACT_REPORT]["sha256"]
        try:
            rep = json.loads(services.blobs.local_path(options_sha).read_bytes())
            opts = ExtractOptions.from_params(rep.get("options") or {})
            heldout = sorted(int(i) for i in rep.get("holdout_images") or [])
        except (OSError, ValueError, TypeError) as exc:
            raise ProblemError(409, f"the extraction report of material {job.id} cannot be "
                               f"read: {exc}") from None
    try:
        cameras = read_cameras(services.blobs.local_path(reg[CAMERAS]["sha256"]))
        from acquisition.registration.outputs import Registered, read_ply

        registered = Registered(cameras=cameras, mesh=read_ply(services.blobs.local_path(
            reg[MESH]["sha256"])), texels=texel_map_of(services, reg))
        rig = None if calibration is None else RigCalibration.model_validate(calibration)
        capture = registered_capture(resolve(CaptureManifest.model_validate(manifest), rig),
                                     registered)
    except Exception as exc:  # manifest, registration or files no longer readable: say so
        raise ProblemError(409, f"the capture of material {job.id} cannot be read back for "
                           f"comparison: {type(exc).__name__}: {exc}") from None
    shots = {s.id: s for s in group_shots(capture, opts.prefer)}
    return _Comparison(capture, shots, heldout, opts, files, reg[CAMERAS]["sha256"], options_sha)


def _reduction(w: int, h: int) -> int:
    return max(1, math.ceil(math.sqrt(w * h / PHOTO_MAX_PIXELS)))


def _served_camera(sensor: Any, cam_from_world: Any = None) -> tuple[Any, int]:
    """The pinhole camera a shot's photo is served at (the sensor's ``K`` reduced by the
    photo's block-mean factor, the lens's distortion kept for listing) and that factor."""
    from dataclasses import replace

    from acquisition.camera import Camera
    from acquisition.relight import reduce_camera

    cam = Camera.from_sensor(sensor.model, sensor.params, sensor.width, sensor.height,
                             cam_from_world)
    factor = _reduction(cam.width, cam.height)
    red = reduce_camera({"K": cam.K, "width": cam.width, "height": cam.height}, factor)
    return replace(cam, K=np.asarray(red["K"], dtype=np.float64), width=int(red["width"]),
                   height=int(red["height"])), factor


def _shot_public(cmp: _Comparison, shot: Any, url: str) -> dict[str, Any] | None:
    """A shot's listing entry (None when its light has no position: not relightable)."""
    im = shot.images[0]
    lpos = cmp.capture.light_position(im)
    if lpos is None:
        return None
    view = cmp.capture.views[shot.view]
    cam, factor = _served_camera(cmp.capture.sensor_of(shot.view), view.cam_from_world)
    return {"id": shot.id, "view": shot.view, "light": shot.light, "file": im.file,
            "heldout": shot.id in cmp.heldout,
            "light_position": np.asarray(lpos, dtype=float).tolist(),
            "intensity": np.asarray(cmp.capture.lights[shot.light].intensity,
                                    dtype=float).tolist(),
            "camera": {"width": cam.width, "height": cam.height,
                       "K": np.asarray(cam.K, dtype=float).tolist(),
                       "cam_from_world": cam.cam_from_world.tolist(),
                       "distortion": cam.dist.tolist(), "eye": cam.centre.tolist(),
                       "reduction": factor, "sensor": view.sensor},
            "photo_url": f"{url}/shots/{shot.id}/photo"}


def _shots(services: Services, job: Any, url: str) -> ShotsPublic:
    cmp = _comparison(services, job)
    items = [e for s in cmp.shots.values() if (e := _shot_public(cmp, s, url)) is not None]
    items.sort(key=lambda e: (not e["heldout"], e["id"]))
    return ShotsPublic.model_validate({
        "items": items, "heldout": cmp.heldout,
        "photo_format": "MTQI: 4-byte magic, uint32 version (1), width, height, channels (3), "
        "little-endian; then float32 LE linear radiance per second, rows top to bottom"})


def photo_bytes(image: np.ndarray) -> bytes:
    """An (H, W, 3) linear image in the ``MTQI`` container (:data:`PHOTO_HEADER`)."""
    h, w, c = image.shape
    return PHOTO_HEADER.pack(PHOTO_MAGIC, 1, w, h, c) + np.ascontiguousarray(
        image, dtype="<f4").tobytes()


def read_photo(data: bytes) -> np.ndarray:
    """The (H, W, 3) float32 image of :func:`photo_bytes`."""
    magic, version, w, h, c = PHOTO_HEADER.unpack_from(data, 0)
    if magic != PHOTO_MAGIC or version != 1:
        raise ValueError("not an MTQI/1 image")
    return np.frombuffer(data, dtype="<f4", count=w * h * c,
                         offset=PHOTO_HEADER.size).reshape(h, w, c)


def _photo(request: Request, services: Services, job: Any, shot_id: int, public: bool
           ) -> Response:
    from acquisition.extract import ImageSource
    from acquisition.relight import reduce_image
    from service.jobs.files import CaptureFiles

    cmp = _comparison(services, job)
    shot = cmp.shots.get(shot_id)
    if shot is None:
        raise NotFound("shot", str(shot_id), f"material {job.id} has no registered shot {shot_id}")
    sensor = cmp.capture.sensor_of(shot.view)
    pinhole, factor = _served_camera(sensor)
    vig = (cmp.options.vignetting or {}).get(sensor.id)
    digests = [cmp.files.get(im.file, im.file) for im in shot.images]
    if vig:
        digests.append(cmp.files.get(vig, vig))

    def body() -> bytes:
        # the capture's files as suffixed links (what the decoders need), as a job sees them:
        # CaptureFiles reads only the blob store, data_dir and job id of its context
        ctx = SimpleNamespace(blobs=services.blobs, data_dir=services.settings.data_dir,
                              job_id=job.id)
        files = CaptureFiles(ctx, SimpleNamespace(  # type: ignore[arg-type]
            files=[SimpleNamespace(path=p, sha256=h) for p, h in cmp.files.items()]))
        warnings: list[str] = []
        try:
            source = ImageSource(cmp.capture, files.local, cmp.options, warnings)
            photo = source.read(shot).radiance.astype(np.float64)
            if photo.shape[:2] != (sensor.height, sensor.width):
                raise ValueError(f"it is {photo.shape[1]}×{photo.shape[0]}, its camera "
                                 f"{sensor.width}×{sensor.height}")
            gain = source.vignetting(SimpleNamespace(width=sensor.width,  # type: ignore[arg-type]
                                                     height=sensor.height), sensor.id)
            if gain is not None:
                photo = np.nan_to_num(photo / gain, nan=0.0, posinf=0.0)
            small = reduce_image(photo, factor)[..., :3]
            # the viewer draws a pinhole camera: the photo as that camera would see it
            return photo_bytes(pinhole.undistort_image(small))
        except Exception as exc:  # a file gone or unreadable: the capture's problem, say so
            raise ProblemError(409, f"the photo of shot {shot_id} of material {job.id} cannot "
                               f"be read: {type(exc).__name__}: {exc}") from None
        finally:
            files.cleanup()

    etag = derived_etag(PHOTO_ETAG, cmp.cameras_sha, cmp.options_sha, str(factor), *digests)
    return immutable_response(request, body, etag=etag, media_type=PHOTO_MEDIA, public=public)


@router.get("/{job_id}/shots", response_model=ShotsPublic, summary="The registered shots "
            "(camera × light) the material can be compared with, held-out ones first",
            description="Each shot's camera at the size its photo is served (``camera``: rig "
            "frame, OpenCV axes, COLMAP ``K``; see ShotCamera), its light (position in the rig "
            "frame, RGB intensity: a photo's radiance is value · intensity / d²) and whether "
            "the fit held it out. The viewer snaps to one with a pinhole projection; the "
            "photo is served undistorted to that pinhole camera (``distortion`` lists the "
            "lens's).", responses=_LIST_RESPONSES)
def material_shots(job_id: str, services: ServicesDep, _: ReadToken) -> ShotsPublic:
    job, _art = _get(services, job_id)
    return _shots(services, job, f"/v1/materials/{job_id}")


@router.get("/{job_id}/shots/{shot_id}/photo", summary="A shot's photo as linear radiance "
            "(MTQI float32 container), reduced by block means when over 512² pixels and "
            "undistorted to the pinhole camera of its listing",
            response_class=Response, description="Header: `MTQI`, then version (1), width, "
            "height, channels (3) as little-endian uint32; then float32 little-endian RGB "
            "radiance per second (the extraction's HDR merge, vignetting removed), rows top to "
            "bottom. Same ETag/Range/304 caching as the other material downloads.",
            responses={200: {"content": {PHOTO_MEDIA: {}}}, **_SHOT_RESPONSES,
                       404: {"description": "no such material, or no such registered shot"}})
def material_shot_photo(job_id: str, shot_id: ShotId, request: Request, services: ServicesDep,
                        _: ReadToken) -> Response:
    job, _art = _get(services, job_id)
    return _photo(request, services, job, shot_id, public=False)


@shared.get("/{secret}/shots", response_model=ShotsPublic, summary="A shared material's "
            "comparison shots", responses=_LIST_RESPONSES)
def shared_shots(secret: str, services: ServicesDep) -> ShotsPublic:
    job, _art = _shared(services, secret)
    return _shots(services, job, f"/v1/shared/{secret}")


@shared.get("/{secret}/shots/{shot_id}/photo", summary="A shared material's shot photo "
            "(MTQI float32)", response_class=Response,
            responses={200: {"content": {PHOTO_MEDIA: {}}}, **_SHOT_RESPONSES,
                       404: {"description": "no such share link, or no such registered shot"}})
def shared_shot_photo(secret: str, shot_id: ShotId, request: Request, services: ServicesDep
                      ) -> Response:
    job, _art = _shared(services, secret)
    return _photo(request, services, job, shot_id, public=True)


# ============================================================================ texel inspector
#: A texel's index in the texel map (and every per-texel array of the package).
TexelId = Annotated[int, FastApiPath(ge=0, le=INT32_MAX, description="the texel's index")]
#: At most this many samples per answer (``limit``, default 2 000).
MAX_TEXEL_SAMPLES = 20_000
SampleLimit = Annotated[int, Query(ge=1, le=MAX_TEXEL_SAMPLES, description="at most this many "
                                   "samples, evenly spaced, when the texel has more")]
_SAMPLE_RESPONSES = {
    404: {"description": "no such material (or share link), or no such texel"},
    **refusal(409, "the material's fit descends from no extraction (sample store), or the "
              "store cannot be read"),
}


def texel_samples(services: Services, job_id: str, texel: int, limit: int
                  ) -> TexelSamplesPublic:
    """Texel ``texel``'s samples in the sample store of the nearest extraction the fit
    descends from (``samples.zarr``), at most ``limit`` of them."""
    from acquisition.samples_store import SampleStore

    with services.db.session() as s:
        arts = jobrepo.nearest_ancestor_artifacts(s, job_id, (SAMPLES,))
    if arts is None:
        raise ProblemError(409, f"material {job_id} descends from no extraction: there are no "
                           "samples to inspect")
    try:
        store = SampleStore.open(artifact_tree(services.blobs, services.settings.data_dir,
                                               arts[SAMPLES]["sha256"], arts[SAMPLES]["meta"]))
        n_texels = store.n_texels
    except (OSError, ValueError, KeyError) as exc:
        raise ProblemError(409, f"the sample store of material {job_id} cannot be read: "
                           f"{exc}") from None
    if texel >= n_texels:
        raise NotFound("texel", str(texel), f"material {job_id} has {n_texels} texels; there "
                       f"is no texel {texel}")
    try:
        samples, image = store.read_texels(texel, texel + 1)
        holdout = np.isin(image, store.holdout_images)
    except (OSError, ValueError, KeyError) as exc:
        raise ProblemError(409, f"the sample store of material {job_id} cannot be read: "
                           f"{exc}") from None
    n = len(image)
    keep = np.arange(n)
    if n > limit:  # evenly spaced, both ends kept
        keep = np.round(np.linspace(0, n - 1, limit)).astype(np.int64)
    cols = {"wi": samples.wi, "wo": samples.wo, "value": samples.value,
            "weight": samples.weight, "holdout": holdout, "image": image}
    cols = {k: np.asarray(v)[keep] for k, v in cols.items()}
    return TexelSamplesPublic(
        texel=texel, n_samples=n, returned=len(keep),
        wi=cols["wi"].astype(float).tolist(), wo=cols["wo"].astype(float).tolist(),
        value=cols["value"].astype(float).tolist(), weight=cols["weight"].astype(float).tolist(),
        holdout=cols["holdout"].astype(bool).tolist(), image=cols["image"].astype(int).tolist())


@router.get("/{job_id}/texels/{texel}/samples", response_model=TexelSamplesPublic,
            summary="One texel's measured samples (the texel inspector)",
            description="From the sample store of the extraction the fit descends from: "
            "directions in the texel's local frame, cos θi · ρ per sample, weight, held-out "
            "flag and image id. The viewer plots them against the model at the same directions.",
            responses=_SAMPLE_RESPONSES)
def material_texel_samples(job_id: str, texel: TexelId, services: ServicesDep, _: ReadToken,
                           limit: SampleLimit = 2000) -> TexelSamplesPublic:
    _get(services, job_id)
    return texel_samples(services, job_id, texel, limit)


@shared.get("/{secret}/texels/{texel}/samples", response_model=TexelSamplesPublic,
            summary="A shared material's texel samples (the texel inspector)",
            responses=_SAMPLE_RESPONSES)
def shared_texel_samples(secret: str, texel: TexelId, services: ServicesDep,
                         limit: SampleLimit = 2000) -> TexelSamplesPublic:
    job, _art = _shared(services, secret)
    return texel_samples(services, job.id, texel, limit)


def mount_pages(app: FastAPI, web_root: Path) -> None:
    """``/viewer/{material_id}`` and ``/viewer/shared/{secret}``: the viewer page (it reads
    which from its address); its modules under ``/viewer/static/``."""
    from fastapi.staticfiles import StaticFiles

    page = web_root / "viewer" / "index.html"
    app.mount("/viewer/static", StaticFiles(directory=web_root / "viewer"), name="viewer")

    @app.get("/viewer/shared/{secret}", include_in_schema=False)
    def viewer_shared(secret: str) -> FileResponse:
        return FileResponse(page, media_type="text/html")

    @app.get("/viewer/{material_id}", include_in_schema=False)
    def viewer_page(material_id: str) -> FileResponse:
        if material_id == "static":
            raise HTTPException(404, "not a material")
        return FileResponse(page, media_type="text/html")
