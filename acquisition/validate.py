"""Whole-capture validation on a folder of files: what ``commit`` checks, in one call.

The service may check blobs one at a time with :func:`acquisition.imageio.inspect_image`;
this module does the same for a capture laid out on disk (tests, the CLI, rig operators).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from acquisition.imageio import inspect_image
from acquisition.manifest import (
    CaptureManifest,
    Problem,
    RigCalibration,
    file_problems,
    manifest_problems,
    parse_manifest,
)


@dataclass(frozen=True)
class ImageCheck:
    """What an image file must be: named at ``field``, ``size`` (w, h) of ``sensor``."""

    path: str
    field: str
    size: tuple[int, int] | None
    sensor: str | None


def image_checks(manifest: CaptureManifest, rig: RigCalibration | None = None) -> dict[str, ImageCheck]:
    """Every image and registration image with the size its sensor says (first use wins)."""
    sensors = {s.id: s for s in [*(rig.sensors if rig else []), *manifest.sensors]}
    views = {v.id: v for v in [*(rig.views if rig else []), *manifest.views]}
    entries = [(f"images[{i}].file", im.file, im.view) for i, im in enumerate(manifest.images)]
    entries += [(f"registration_images[{i}].file", r.file, r.view)
                for i, r in enumerate(manifest.registration_images)]
    out: dict[str, ImageCheck] = {}
    for where, path, view_id in entries:
        view = views.get(view_id)
        sensor = sensors.get(view.sensor) if view else None
        out.setdefault(path, ImageCheck(path, where, (sensor.width, sensor.height) if sensor else None,
                                        sensor.id if sensor else None))
    return out


def check_image(path: str | Path, check: ImageCheck) -> list[Problem]:
    return inspect_image(path, check.size, file=check.path, field=check.field, sensor=check.sensor)


def image_problems(manifest: CaptureManifest, root: str | Path,
                   rig: RigCalibration | None = None) -> list[Problem]:
    """Decode every image and registration image; check its size against its sensor."""
    base = Path(root)
    return [p for c in image_checks(manifest, rig).values() for p in check_image(base / c.path, c)]


def inspect_capture(manifest: CaptureManifest | str | Path, root: str | Path | None = None,
                    rig: RigCalibration | None = None, check_digest: bool = True) -> list[Problem]:
    """All problems of a capture on disk: manifest semantics, files (presence, size,
    sha256), images (decodable, size, NaN/Inf). ``manifest`` may be the manifest path, in
    which case ``root`` defaults to its folder."""
    if not isinstance(manifest, CaptureManifest):
        mpath = Path(manifest)
        parsed, problems = parse_manifest(mpath.read_bytes())
        if parsed is None:
            return problems
        manifest, root = parsed, root if root is not None else mpath.parent
    if root is None:
        raise ValueError("root is needed when a parsed manifest is given")
    problems = manifest_problems(manifest, rig)
    problems += file_problems(manifest, root, check_digest=check_digest)
    missing = {p.file for p in problems if p.reason == "file is missing"}
    problems += [p for p in image_problems(manifest, root, rig) if p.file not in missing]
    return problems
