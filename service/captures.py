"""Capture ingest: manifests in, files streamed to the blob store, validated, committed.

Every declared file is checked as soon as its last byte arrives (size, sha256,
and for images: decodable, size matches its sensor, no NaN/Inf), so ``commit``
only gathers what is already known and answers quickly even for big captures.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
from pathlib import Path, PurePosixPath
from typing import Any, TypedDict

from sqlalchemy.orm import Session

from acquisition.manifest import (
    CaptureManifest,
    Problem,
    RigCalibration,
    manifest_problems,
    parse_manifest,
)
from acquisition.rig import kinds_where, names, profile
from acquisition.validate import ImageCheck, check_image, image_checks
from service.errors import ProblemError
from service.schemas import CommitOptions, FitRequest
from service.services import Services
from storage import captures as caprepo
from storage import jobs as jobrepo
from storage.errors import NotFound
from storage.models import Capture, CaptureFile, CaptureState, FileState, Job, JobState

log = logging.getLogger("matacq")


class ProblemRecord(TypedDict):
    """A :class:`Problem` as a file row stores it and an answer lists it."""

    file: str | None
    field: str
    reason: str


def _record(p: Problem) -> ProblemRecord:
    return {"file": p.file, "field": p.field, "reason": p.reason}


def load_rig(services: Services, manifest: CaptureManifest) -> RigCalibration | None:
    ref = manifest.rig.calibration
    if ref is None:
        return None
    with services.db.session() as s:
        try:
            rv = caprepo.get_rig_version(s, ref.id, ref.version)
        except caprepo.NotFound:
            return None
        return RigCalibration.model_validate(rv.calibration)


def file_roles(manifest: CaptureManifest) -> dict[str, str]:
    roles: dict[str, str] = {f.path: f.role or "other" for f in manifest.files}
    for im in manifest.images:
        roles[im.file] = "image"
    for r in manifest.registration_images:
        roles[r.file] = "registration"
    if manifest.geometry is not None:
        roles[manifest.geometry.file] = "geometry"
    for p in manifest.colmap_sparse or []:
        roles[p] = "colmap"
    if manifest.colour.response_curve:
        roles[manifest.colour.response_curve] = "response_curve"
    return roles


def parse_and_check(services: Services, body: bytes) -> tuple[CaptureManifest, RigCalibration | None]:
    manifest, problems = parse_manifest(body)
    if manifest is None:
        raise ProblemError(422, "invalid capture manifest", problems)
    rig = load_rig(services, manifest)
    problems = manifest_problems(manifest, rig)
    if problems:
        raise ProblemError(422, "invalid capture manifest", problems)
    limit = services.settings.max_upload_bytes
    big = [Problem(file=f.path, field=f"files[{i}].size",
                   reason=f"{f.size} bytes is over the limit of {limit} bytes per file")
           for i, f in enumerate(manifest.files) if f.size > limit]
    total = sum(f.size for f in manifest.files)
    if total > services.settings.max_capture_bytes:
        big.append(Problem(field="files", reason=f"capture totals {total} bytes, over the limit of "
                           f"{services.settings.max_capture_bytes}"))
    if big:
        raise ProblemError(413, "capture too large", big)
    return manifest, rig


def create_capture(services: Services, body: bytes) -> Capture:
    manifest, rig = parse_and_check(services, body)
    roles = file_roles(manifest)
    files = [{"path": f.path, "size": f.size, "sha256": f.sha256, "role": roles[f.path]}
             for f in manifest.files]
    with services.db.session() as s:
        cap = caprepo.create_capture(
            s, name=manifest.name or "", rig_kind=manifest.rig.kind.value,
            manifest=manifest.model_dump(mode="json", exclude_none=True), files=files,
            rig_id=rig.id if rig else None, rig_version=rig.version if rig else None)
        cap_id = cap.id
    # content already stored (another capture uploaded the same bytes) needs no upload;
    # one look at the blob store per distinct digest, rows loaded only where one exists
    # (touched: the garbage collector's grace period then covers the new reference)
    stored = {d for d in {f["sha256"] for f in files} if services.blobs.touch(str(d))}
    if stored:
        checks = image_checks(manifest, rig)
        with services.db.session() as s:
            cap = caprepo.get_capture(s, cap_id)
            for row in cap.files:
                if row.sha256 in stored and services.blobs.size(row.sha256) == row.size:
                    probs = _inspect_blob(services, row, checks.get(row.path))
                    caprepo.complete_file(s, row.id, probs)
    with services.db.session() as s:
        cap = caprepo.get_capture(s, cap_id)
        _ = cap.files
        return cap


def _inspect_path(path: Path, check: ImageCheck | None) -> list[ProblemRecord]:
    return [] if check is None else [_record(p) for p in check_image(path, check)]


def _inspect_blob(services: Services, row: CaptureFile,
                  check: ImageCheck | None) -> list[ProblemRecord]:
    if check is None:
        return []
    # the decoders pick the format by suffix: look at the blob through a named link
    d = upload_dir(services, row.capture_id)
    link = d / f"inspect-{row.id}{PurePosixPath(row.path).suffix.lower()}"
    with contextlib.suppress(FileNotFoundError):
        link.unlink()
    os.symlink(services.blobs.local_path(row.sha256), link)
    try:
        return _inspect_path(link, check)
    finally:
        link.unlink()


def upload_dir(services: Services, capture_id: str) -> Path:
    d = services.settings.upload_dir / capture_id
    d.mkdir(parents=True, exist_ok=True)
    return d


def manifest_of(cap: Capture) -> CaptureManifest:
    return CaptureManifest.model_validate(cap.manifest)


def finish_file(services: Services, capture_id: str, file_id: int, local: Path,
                digest: str) -> list[ProblemRecord]:
    """A file's bytes are all in ``local`` with sha256 ``digest``: verify, inspect, store."""
    with services.db.session() as s:
        row = caprepo.get_file(s, capture_id, file_id)
        cap = caprepo.get_capture(s, capture_id)
        manifest = manifest_of(cap)
    if digest != row.sha256:
        local.unlink(missing_ok=True)
        with services.db.session() as s:
            caprepo.set_received(s, file_id, 0)
        raise ProblemError(460, "sha256 of the uploaded bytes does not match the manifest; "
                           "the upload was reset to offset 0",
                           [Problem(file=row.path, field="sha256",
                                    reason=f"declared {row.sha256}, received {digest}")])
    checks = image_checks(manifest, load_rig(services, manifest))
    problems = _inspect_path(local, checks.get(row.path))
    services.blobs.adopt(local, digest)
    with services.db.session() as s:
        caprepo.complete_file(s, file_id, problems)
    return problems


# --- commit and delete -------------------------------------------------------------------


def commit_problems(cap: Capture, manifest: CaptureManifest,
                    rig: RigCalibration | None) -> list[ProblemRecord]:
    problems = [_record(p) for p in manifest_problems(manifest, rig)]
    if cap.rig_id and rig is None:
        problems.append({"file": None, "field": "rig.calibration",
                         "reason": f"rig {cap.rig_id} version {cap.rig_version} no longer exists"})
    index = {f.path: i for i, f in enumerate(manifest.files)}
    for row in cap.files:
        if row.state != FileState.COMPLETE:
            problems.append({"file": row.path, "field": f"files[{index.get(row.path, '?')}]",
                             "reason": f"not uploaded (received {row.received} of {row.size} bytes)"})
        problems.extend(row.problems or [])
    return problems


def commit(services: Services, capture_id: str, options: CommitOptions | None = None
           ) -> tuple[Capture, list[str]]:
    """Check everything, then queue validate → register → extract (→ fits).

    The capture's change to ``committed`` and its whole job chain are written in one
    database transaction: whatever happens to the process, the capture is either still
    ``uploading`` with none of the chain's jobs (commit it again) or ``committed`` with all
    of them. ``options`` were checked when they were parsed (stages, every register and
    extract option); the fits' models and params are checked here. Without ``fits`` the
    fits are the defaults of the capture's rig (``CommitOptions.fit_requests``)."""
    opts = options if options is not None else CommitOptions.model_validate({})
    with services.db.session() as s:
        cap = caprepo.get_capture(s, capture_id)
        if cap.state != CaptureState.UPLOADING:
            raise ProblemError(409, f"capture is already {cap.state}")
        manifest = manifest_of(cap)
        problems = commit_problems(cap, manifest, load_rig(services, manifest))
    fits = opts.fit_requests(profile(manifest.rig.kind))
    for i, f in enumerate(fits):
        f.check(f"fits[{i}]")
    refused = [{"file": None, "field": f"fits[{i}]", "reason": why}
               for i, f in enumerate(fits)
               if (why := fit_rig_problem(f.model, manifest.rig.kind)) is not None]
    if refused:
        raise ProblemError(422, "invalid fit request", refused)
    from service.fit_budget import check_commit_fits  # memory and package limits

    check_commit_fits(services, capture_id, opts.params_of("register"), fits)
    if problems:
        raise ProblemError(422, f"capture has {len(problems)} problem(s); nothing was committed",
                           problems)
    with services.db.session() as s:
        try:
            caprepo.set_state(s, capture_id, CaptureState.COMMITTED, expect=CaptureState.UPLOADING)
        except caprepo.Conflict:
            raise ProblemError(409, "capture was committed concurrently") from None
        jobs = _create_chain(s, services, capture_id, opts, fits)
    if services.runner is not None:
        services.runner.wake()
    shutil.rmtree(services.settings.upload_dir / capture_id, ignore_errors=True)
    with services.db.session() as s:
        cap = caprepo.get_capture(s, capture_id)
        _ = cap.files
        return cap, jobs


def _create_chain(s: Session, services: Services, capture_id: str, opts: CommitOptions,
                  fits: list[FitRequest]) -> list[str]:
    """The job rows of a commit, each stage the child of the one before, and ``fits``
    after the extraction, in session ``s``."""
    attempts = services.settings.job_max_attempts
    jobs: list[str] = []
    for stage in opts.stages:
        jobs.append(jobrepo.create_job(s, stage, capture_id=capture_id, parents=jobs[-1:],
                                       params=opts.params_of(stage), max_attempts=attempts).id)
    extract_id = jobs[-1]
    for f in fits:  # only with the extract stage (checked by CommitOptions)
        jobs.append(jobrepo.create_job(s, "fit", capture_id=capture_id, parents=[extract_id],
                                       params=fit_params(f.model, f.params),
                                       max_attempts=attempts).id)
    return jobs


def fit_params(model: str, params: dict[str, Any]) -> dict[str, Any]:
    """A ``fit`` job's params record."""
    return {"model": model, "params": params}


def fit_rig_problem(model: str, rig_kind: str) -> str | None:
    """Why fit ``model`` cannot run on a capture of rig kind ``rig_kind``; None if it can.

    A dense-tensor model fits the (view × light × texel) tensor, which extraction writes
    only where the rig's views and lights are fixed (``RigProfile.fixed_directions``)."""
    from fitting.registry import MODELS  # numpy/scipy models: loaded when a fit is asked for

    known = MODELS.get(model)
    if known is None or known.consumes != "dense" or profile(rig_kind).fixed_directions:
        return None
    fixed = names(kinds_where(lambda p: p.fixed_directions))
    return (f"model {model!r} needs a dense tensor, which only rigs with fixed cameras and "
            f"lights ({fixed}) give, and this capture's rig is {rig_kind}: fit 'microfacet' or "
            "'ssf' to the irregular samples instead")


def check_fit_rig(services: Services, capture_id: str, model: str) -> None:
    """422 where the rig kind of capture ``capture_id`` cannot give fit ``model`` its input
    (:func:`fit_rig_problem`); ``caprepo.NotFound`` (a 404) where there is no such capture."""
    with services.db.session() as s:
        rig_kind = caprepo.get_capture(s, capture_id).rig_kind
    why = fit_rig_problem(model, rig_kind)
    if why is not None:
        raise ProblemError(422, "invalid fit request",
                           [{"file": None, "field": "model", "reason": why}])


def queue_fit(services: Services, capture_id: str, fit: FitRequest) -> tuple[Job, str]:
    """Queue ``fit`` on the capture's newest extraction that has not failed: (the fit job,
    the extraction's id). 422 where the rig cannot give the model its input, 409 where
    there is no extraction, ``caprepo.NotFound`` where there is no capture (also one
    deleted meanwhile)."""
    from service.fit_budget import check_capture_fit  # memory and package limits

    check_fit_rig(services, capture_id, fit.model)
    check_capture_fit(services, capture_id, fit.model, fit.params)
    with services.db.session() as s:
        caprepo.get_capture(s, capture_id)
        extract = jobrepo.latest_job(s, capture_id, "extract",
                                     states=(JobState.SUCCEEDED, JobState.QUEUED, JobState.RUNNING))
    if extract is None:
        raise ProblemError(409, "the capture has no extraction (queued, running or done) to fit: "
                           "commit it first, or retry its failed jobs")
    try:
        job = services.submit("fit", capture_id=capture_id, parents=[extract.id],
                              params=fit_params(fit.model, fit.params))
    except NotFound:  # the capture (or its extraction) was deleted since the lookup
        raise NotFound("capture", capture_id) from None
    with services.db.session() as s:  # as stored (its defaults and server-side values)
        return jobrepo.get_job(s, job.id), extract.id


def delete(services: Services, capture_id: str) -> int:
    """Delete a capture, its jobs' outputs, and the blobs nothing else uses; returns how
    many blobs were removed.

    On a full disk the database may have no room for the deletion's journal: then the
    capture's files are freed first (read-only queries decide which) and the deletion is
    tried again. Should that fail too, the capture stays (with its blobs gone) and the
    DELETE can be repeated."""
    from service.errors import storage_problem

    try:
        return _delete(services, capture_id)
    except Exception as exc:
        problem = storage_problem(exc)
        if problem is None or problem[0] != 507:
            raise
        freed = _free_files_first(services, capture_id)
        log.warning("deleting capture %s on a full disk: freed %d blob(s) first", capture_id, freed)
        return freed + _delete(services, capture_id)


def _delete(services: Services, capture_id: str) -> int:
    with services.db.session() as s:
        gone = caprepo.delete_capture(s, capture_id)
        keep = caprepo.blobs_used_elsewhere(s, capture_id, gone.digests)
    try:
        removed = sum(services.blobs.delete(d) for d in gone.digests - keep)
    except OSError as exc:  # a read-only data dir: the rows are gone, the collector frees them
        log.warning("capture %s deleted; its blobs stay until the garbage collector can "
                    "remove them: %s", capture_id, exc)
        return 0
    shutil.rmtree(services.settings.upload_dir / capture_id, ignore_errors=True)
    try:  # the jobs' folders; the capture is gone whatever happens here
        services.collect_garbage(job_ids=gone.job_ids)
    except Exception:
        log.exception("collecting the folders of capture %s's jobs failed", capture_id)
    return removed


def _free_files_first(services: Services, capture_id: str) -> int:
    """Remove the capture's blobs that nothing else uses and its part files, without
    writing to the database."""
    with services.db.session() as s:
        caprepo.get_capture(s, capture_id)
        digests = caprepo.capture_digests(s, capture_id)
        keep = caprepo.blobs_used_elsewhere(s, capture_id, digests)
    removed = sum(services.blobs.delete(d) for d in digests - keep)
    shutil.rmtree(services.settings.upload_dir / capture_id, ignore_errors=True)
    return removed
