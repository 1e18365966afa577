"""A job's view of its capture: manifest, rig calibration, and files by their capture path."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING

from pydantic import ValidationError

from acquisition.manifest import CaptureManifest, RigCalibration, validation_problems
from service.jobs.errors import JobInputError
from storage import captures as caprepo
from storage.models import Capture

if TYPE_CHECKING:
    from service.jobs.context import JobContext


def load_capture(ctx: JobContext) -> tuple[Capture, CaptureManifest, RigCalibration | None]:
    if ctx.capture_id is None:
        raise JobInputError("this job needs a capture")
    with ctx.db.session() as s:
        try:
            cap = caprepo.get_capture(s, ctx.capture_id)
        except caprepo.NotFound:
            raise JobInputError(f"capture {ctx.capture_id} no longer exists") from None
        _ = cap.files
        calibration = (None if cap.rig_id is None else
                       caprepo.get_rig_version(s, cap.rig_id, cap.rig_version).calibration)
    # stored before a rule tightened (e.g. a lens model now refused): bad input, not a crash
    try:
        rig = None if calibration is None else RigCalibration.model_validate(calibration)
        manifest = CaptureManifest.model_validate(cap.manifest)
    except ValidationError as err:
        raise JobInputError("the stored manifest or rig calibration is no longer valid: " +
                            "; ".join(f"{p.field}: {p.reason}" for p in validation_problems(err))
                            ) from None
    return cap, manifest, rig


class CaptureFiles:
    """Capture files as local paths. Blobs have no suffix, and decoders pick formats by
    suffix, so each file is exposed through a link named like the original."""

    def __init__(self, ctx: JobContext, cap: Capture) -> None:
        self.ctx = ctx
        self.by_path = {f.path: f.sha256 for f in cap.files}
        self.dir = Path(tempfile.mkdtemp(prefix=f"job-{ctx.job_id}-", dir=ctx.data_dir / "tmp"
                                         if (ctx.data_dir / "tmp").exists() else None))

    def local(self, rel: str) -> Path:
        sha = self.by_path.get(rel)
        if sha is None:
            raise JobInputError(f"file {rel!r} is not part of the capture")
        target = self.ctx.blobs.local_path(sha)
        if not target.exists():
            raise JobInputError(f"file {rel!r} (blob {sha[:12]}…) is missing from the blob store")
        link = self.dir / (sha[:16] + PurePosixPath(rel).suffix.lower())
        if not link.exists():
            os.symlink(target, link)
        return link

    def cleanup(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def capture_files(ctx: JobContext, cap: Capture) -> CaptureFiles:
    return CaptureFiles(ctx, cap)
