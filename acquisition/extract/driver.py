"""The driver: shots in view-major order, images read one shot ahead on a worker thread,
each shot's samples streamed in batches into the sample store, the report and warnings
collected here, one :class:`~acquisition.registration.timing.Timer` for the timings."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from acquisition import extract_resume as resume
from acquisition import hdr as hdrmod
from acquisition.extract.dense import dense_tensor
from acquisition.extract.images import ImageSource
from acquisition.extract.radiometry import ShotScene, sample_shot
from acquisition.extract.report import ExtractReport
from acquisition.extract.shots import Shot, group_shots, holdout_split
from acquisition.extract.visibility import Geometry
from acquisition.extract_options import ExtractOptions
from acquisition.extract_resume import BatchCheckpoint
from acquisition.imageio import ImageReadError
from acquisition.manifest import ResolvedCapture, ResolvedSensor, ResolvedView
from acquisition.registration.timing import Timer
from acquisition.samples_store import SampleStoreWriter
from acquisition.texels import TexelMap

#: The report's ``timings_s`` (each with ``_s``), in this order, then ``total_s``.
STAGES = ("read", "read_decode", "view_geometry", "shadow", "pixels", "store_merge", "dense")
COLUMNS = ("texel", "image", "wi", "wo", "value", "weight")


def with_cameras(capture: ResolvedCapture, cam_from_world: Mapping[str, NDArray[np.floating]],
                 sensors: Mapping[str, ResolvedSensor] | None = None) -> ResolvedCapture:
    """A copy of ``capture`` with registered poses and, where given, the sensors' lenses as
    registration refined them (by sensor id). ValueError for a view or sensor the capture
    does not have, or a refined sensor of another image size."""
    views = dict(capture.views)
    for vid, pose in cam_from_world.items():
        v = views.get(vid)
        if v is None:
            raise ValueError(f"registered view {vid!r} is not a view of the capture")
        views[vid] = ResolvedView(v.id, v.sensor, "known", np.asarray(pose, dtype=np.float64))
    for sid, s in (sensors or {}).items():
        own = capture.sensors.get(sid)
        if own is None:
            raise ValueError(f"registered sensor {sid!r} is not a sensor of the capture")
        if (s.width, s.height) != (own.width, own.height):
            raise ValueError(f"registered sensor {sid!r} is {s.width}×{s.height} px, the "
                             f"capture's is {own.width}×{own.height}")
    return replace(capture, views=views, sensors={**capture.sensors, **(sensors or {})})


def extract(capture: ResolvedCapture, texels: TexelMap, mesh_vertices: NDArray[np.floating],
            mesh_triangles: NDArray[np.integer], files: Callable[[str], Path], out: Path,
            options: ExtractOptions | None = None,
            progress: Callable[[float, str], None] | None = None,
            checkpoint: BatchCheckpoint | None = None) -> ExtractReport:
    """Extract the samples of ``capture`` on ``texels`` into a sample store at ``out``.

    ``capture`` must carry the registered poses (see :func:`with_cameras`); ``files`` maps
    a capture-relative path to a local file. Returns the report (statistics, warnings).
    With ``checkpoint``, every batch of shots is saved when extracted and the batches it
    already holds are not extracted again (:mod:`acquisition.extract_resume`)."""
    opt = options or ExtractOptions()
    prog = progress or (lambda _f, _m: None)
    timer = Timer()
    out = Path(out)
    shots, warnings = usable_shots(capture, group_shots(capture, opt.prefer))
    holdout = holdout_split(shots, opt.holdout_fraction, opt.seed)
    geo = Geometry(texels, mesh_vertices, mesh_triangles, opt)
    source = ImageSource(capture, files, opt, warnings)
    report = ExtractReport(store=str(out), n_texels=geo.n,
                           n_images=sum(len(s.images) for s in shots), n_shots=len(shots),
                           holdout_images=holdout, options=opt.to_dict())
    writer = SampleStoreWriter(out, geo.n, holdout_images=holdout, chunk_texels=opt.chunk_texels,
                               chunk_samples=opt.chunk_samples)
    # batches a previous attempt saved go to the store as they were; the rest is extracted
    key = resume.fingerprint(shots, geo.n, opt.to_dict(), holdout)
    done: list[dict[str, Any]] = []
    if checkpoint is not None:
        done = checkpoint.load(key)
        for i in range(len(done)):  # one batch in memory at a time
            writer.append(**checkpoint.columns(i))
    w0, first = len(warnings), len(done) * opt.batch_images
    if done:
        methods, source._debevec = resume.restore(done, report, warnings)
        source.methods |= methods
        prog(0.9 * min(1.0, first / max(1, len(shots))),
             f"resumed after {min(first, len(shots))}/{len(shots)} images")
    # images are read (decoded, merged to HDR) one shot ahead on a worker thread, in
    # shot order, while the previous shot is extracted: at most two images in memory
    reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="extract-read")

    def read(shot: Shot) -> tuple[hdrmod.HdrImage | Exception, float]:
        t = Timer()
        try:
            return source.read(shot), t.total()
        except (ImageReadError, OSError, ValueError) as exc:
            return exc, t.total()

    ahead: Future[tuple[hdrmod.HdrImage | Exception, float]] | None = \
        reader.submit(read, shots[first]) if first < len(shots) else None
    si = first
    try:
        for b0 in range(first, len(shots), opt.batch_images):
            batch = shots[b0:b0 + opt.batch_images]
            p0 = len(report.per_image)
            cols: dict[str, list[NDArray[Any]]] = {k: [] for k in COLUMNS}
            for shot in batch:
                with timer.stage("read"):
                    assert ahead is not None
                    got, dt = ahead.result()
                    si += 1
                    ahead = reader.submit(read, shots[si]) if si < len(shots) else None
                    timer.add("read_decode", dt)
                    img: hdrmod.HdrImage | None = None
                    if isinstance(got, Exception):
                        warnings.append(f"image {shot.id} ({shot.images[0].file}): cannot be "
                                        f"read ({got}); its samples are masked")
                    else:
                        img = got
                scene = shot_scene(capture, shot, geo, timer)
                with timer.stage("pixels"):
                    res = sample_shot(shot, img, scene, source, opt)
                report.add(res, candidates=geo.n)
                warnings += res.warnings
                for k in cols:
                    cols[k].append(res.samples[k])
            batch_cols = {k: np.concatenate(v) for k, v in cols.items()}
            writer.append(**batch_cols)
            if checkpoint is not None:
                checkpoint.save(key, resume.ExtractedBatch(
                    b0 // opt.batch_images, batch_cols,
                    resume.snapshot(report, warnings, w0, p0, source.methods,
                                    source._debevec)))
            del cols, batch_cols
            prog(0.9 * min(1.0, (b0 + len(batch)) / max(1, len(shots))),
                 f"extracted {b0 + len(batch)}/{len(shots)} images")
        with timer.stage("store_merge"):
            store = writer.finish(
                attrs={"kind": capture.kind, "hdr": sorted(source.methods),
                       "images": [{"id": s.id, "view": s.view, "light": s.light,
                                   "files": [i.file for i in s.images]} for s in shots]},
                progress=lambda f: prog(0.9 + 0.07 * f, "sorting samples by texel"))
    except BaseException:
        writer.abort()
        raise
    finally:
        reader.shutdown(wait=True, cancel_futures=True)
    report.hdr = ",".join(sorted(source.methods)) or "none"
    report.stats = store.stats
    report.n_samples = store.n_samples
    report.n_weighted = int(store.stats["n_weighted"])
    with timer.stage("dense"):
        report.dense, dense_warnings = dense_tensor(capture, shots, store, geo, opt)
    warnings += dense_warnings
    report.timings_s = {f"{k}_s": timer.stages.get(k, 0.0) for k in STAGES}
    report.timings_s["total_s"] = timer.total()
    report.warnings = warnings
    prog(1.0, "done")
    return report


def usable_shots(capture: ResolvedCapture, shots: Sequence[Shot]) -> tuple[list[Shot], list[str]]:
    """The shots whose view has a pose and whose light a position, in view-major order (a
    view's geometry is computed once for all its lights), and a warning for each other."""
    out, warnings = [], []
    for s in shots:
        v = capture.views.get(s.view)
        if v is None or v.cam_from_world is None:
            warnings.append(f"image {s.id} ({s.images[0].file}): view {s.view!r} has no pose; "
                            "skipped")
            continue
        if capture.light_position(s.images[0]) is None:
            warnings.append(f"image {s.id} ({s.images[0].file}): light {s.light!r} has no "
                            "position; skipped")
            continue
        out.append(s)
    view_rank = {vid: i for i, vid in enumerate(capture.views)}
    light_rank = {lid: i for i, lid in enumerate(capture.lights)}
    out.sort(key=lambda s: (view_rank.get(s.view, 0), light_rank.get(s.light, 0), s.id))
    return out, warnings


def shot_scene(capture: ResolvedCapture, shot: Shot, geo: Geometry, timer: Timer) -> ShotScene:
    """The view geometry (stage ``view_geometry``) and lit texels (stage ``shadow``) of a
    shot of :func:`usable_shots`."""
    view = capture.views[shot.view]
    assert view.cam_from_world is not None
    sres = capture.sensor_of(shot.view)
    sensor = geo.sensor(sres)
    light_pos = capture.light_position(shot.images[0])
    assert light_pos is not None
    intensity = np.asarray(capture.lights[shot.light].intensity, dtype=np.float32)
    with timer.stage("view_geometry"):
        vg = geo.view(shot.view + view.cam_from_world.tobytes().hex()[:32],
                      view.cam_from_world, sensor)
    with timer.stage("shadow"):
        lit = geo.lit(light_pos, vg.idx)
    return ShotScene(vg, lit, light_pos, intensity, sensor, sres.id)
