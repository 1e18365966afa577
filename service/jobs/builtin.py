"""Job kinds that ship with matacq. Each stage of the pipeline registers its own here."""

from __future__ import annotations

import json

import numpy as np

from service.jobs import JobContext, JobInputError, job_kind
from service.jobs.files import capture_files, load_capture


def _view_spacing_deg(centres: list[np.ndarray]) -> list[float]:
    """Angle from each camera to its nearest neighbour, seen from the cameras' centroid."""
    if len(centres) < 2:
        return []
    c = np.asarray(centres, dtype=np.float64)
    d = c - c.mean(axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    cos = np.clip(d @ d.T, -1.0, 1.0)
    np.fill_diagonal(cos, -1.0)
    return [float(np.degrees(np.arccos(v))) for v in cos.max(axis=1)]


@job_kind("validate")
def validate(ctx: JobContext) -> dict[str, object]:
    """Per-image exposure statistics and capture-level warnings, stored as a report."""
    from acquisition.imageio import read_codes, read_image
    from acquisition.manifest import ManifestError, resolve

    cap, manifest, rig = load_capture(ctx)
    try:
        resolved = resolve(manifest, rig)
    except ManifestError as exc:
        raise JobInputError(str(exc)) from None
    files = capture_files(ctx, cap)
    warnings: list[str] = []
    stats = []
    n = len(manifest.images)
    for i, im in enumerate(manifest.images):
        ctx.progress(i / max(n, 1), f"image {i + 1}/{n}")
        path = files.local(im.file)
        if path.suffix.lower() == ".exr":
            rgb = read_image(path)
            saturated = 0.0
        else:
            codes, bits = read_codes(path)
            saturated = float((codes.max(axis=2) >= 2**bits - 1).mean())
            rgb = codes.astype(np.float32) / np.float32(2**bits - 1)
        lum = rgb @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
        dark = float((lum <= 0).mean())
        stats.append({"file": im.file, "view": im.view, "light": im.light,
                      "mean": float(lum.mean()), "p99": float(np.percentile(lum, 99)),
                      "max": float(lum.max()), "saturated_fraction": saturated,
                      "zero_fraction": dark})
        if saturated > 0.05:
            warnings.append(f"{im.file}: {saturated:.0%} of pixels saturated")
        if float(lum.max()) <= 0:
            warnings.append(f"{im.file}: the image is black")
    centres = [v.centre for v in resolved.views.values() if v.centre is not None]
    spacing = _view_spacing_deg(centres)
    if spacing and float(np.median(spacing)) > 20.0:
        warnings.append(
            f"views are sparse: median {np.median(spacing):.0f}° to the nearest neighbour; "
            "structure from motion needs about 15–20° (add views or use known poses)")
    report = {"capture": cap.id, "images": stats, "view_spacing_deg": spacing,
              "warnings": warnings, "rig_kind": manifest.rig.kind}
    ctx.put_artifact("validation.json", json.dumps(report, indent=1).encode(),
                     media_type="application/json")
    files.cleanup()
    return {"images": n, "views": len(resolved.views), "lights": len(resolved.lights),
            "warnings": warnings}
