"""What each job kind needs to run: threads, memory estimated from its inputs, and its priority.

The runner estimates a job before it submits it (:func:`estimate`), from metadata only:
the job's params, its capture's manifest (images, views, lights, sensor sizes) and its
parents' results (the texels of a registration, the samples of an extract). Nothing is
loaded. It admits the job on a worker only where the estimate fits beside the jobs already
admitted there (``service/runner.py``; docs/jobs.md, *Resources and admission*).

Estimates are upper bounds of the peak resident memory of the attempt itself, not of the
worker process around it (its libraries and Dask). They are built from the arrays each stage
holds at its peak, with the bytes per element written next to each term; they are
deliberately generous (a job admitted too eagerly is killed by the kernel, one admitted too
late only waits).

A job kind of another module declares its own with :func:`declare`; a kind without a
declaration gets :data:`DEFAULT`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from storage import captures as caprepo
from storage import jobs as jobrepo
from storage.db import Database

MiB = 1 << 20
GiB = 1 << 30

#: Priorities (lower starts first): what a person waits for, the pipeline, then fits.
INTERACTIVE, PIPELINE, LONG = 0, 1, 2


@dataclass(frozen=True)
class Resources:
    """What one attempt of a job holds while it runs.

    ``threads``: the worker threads it keeps busy (None: all of its worker's, for jobs whose
    BLAS or kernels use ``ctx.threads``); on a worker with fewer threads it takes them all.
    ``memory``: bytes, its estimated peak. ``basis``: how ``memory`` was reckoned (shown in
    the error of a job too big for every worker)."""

    memory: int
    threads: int | None = 1
    basis: str = ""

    def threads_on(self, nthreads: int) -> int:
        return nthreads if self.threads is None else max(1, min(self.threads, nthreads))


@dataclass(frozen=True)
class CaptureFacts:
    """A capture's size, read from its manifest (and its rig calibration's sensors/views)."""

    images: int = 0
    registration_images: int = 0
    views: int = 0
    lights: int = 0
    max_pixels: int = 0
    total_pixels: int = 0

    @classmethod
    def from_manifest(cls, manifest: Mapping[str, Any],
                      calibration: Mapping[str, Any] | None = None) -> CaptureFacts:
        """Tolerant of anything malformed (the job itself reports bad input)."""

        def items(key: str) -> list[Mapping[str, Any]]:
            out: list[Mapping[str, Any]] = []
            for src in (calibration or {}, manifest):
                v = src.get(key)
                out.extend(x for x in (v if isinstance(v, list) else []) if isinstance(x, dict))
            return out

        sensors = {s.get("id"): _int(s.get("width")) * _int(s.get("height"))
                   for s in items("sensors")}
        view_px = {v.get("id"): sensors.get(v.get("sensor"), 0) for v in items("views")}
        images = [im for im in manifest.get("images") or [] if isinstance(im, dict)]
        reg = [im for im in manifest.get("registration_images") or [] if isinstance(im, dict)]
        px = [view_px.get(im.get("view"), 0) for im in images + reg]
        return cls(images=len(images), registration_images=len(reg),
                   views=len({im.get("view") for im in images}),
                   lights=len({im.get("light") for im in images}),
                   max_pixels=max(px, default=0), total_pixels=sum(px))


def _int(v: Any) -> int:
    return v if isinstance(v, int) and v > 0 else 0


@dataclass(frozen=True)
class JobFacts:
    """What an estimate may look at: the job's kind and params, its capture's size, and the
    kinds, params and results of its parents (all succeeded: the job is runnable)."""

    kind: str
    params: Mapping[str, Any] = field(default_factory=dict)
    capture: CaptureFacts | None = None
    parents: tuple[tuple[str, Mapping[str, Any], Mapping[str, Any]], ...] = ()

    def parent_result(self, kind: str) -> Mapping[str, Any]:
        """The result of the nearest parent of ``kind`` (empty if none)."""
        return next((r for k, _p, r in self.parents if k == kind), {})

    def parent_params(self, kind: str) -> Mapping[str, Any]:
        return next((p for k, p, _r in self.parents if k == kind), {})


@dataclass(frozen=True)
class Limits:
    """The settings an estimate depends on (threads a stage is configured to use)."""

    colmap_threads: int = 2
    ssf_threads: int = 0


Estimator = Callable[[JobFacts, Limits], Resources]

#: A kind nobody declared: one thread, 256 MiB.
DEFAULT = Resources(256 * MiB, 1, "default for undeclared kinds")

_ESTIMATORS: dict[str, Estimator] = {}
_PRIORITIES: dict[str, int] = {}


def declare(kind: str, *, priority: int = PIPELINE,
            estimate: Estimator | None = None) -> None:
    """Declare a kind's priority and how to estimate its resources."""
    _PRIORITIES[kind] = priority
    if estimate is not None:
        _ESTIMATORS[kind] = estimate


def priorities() -> dict[str, int]:
    """``{kind: priority}`` for the claim query (undeclared kinds: :data:`PIPELINE`)."""
    return dict(_PRIORITIES)


def estimate(facts: JobFacts, limits: Limits) -> Resources:
    fn = _ESTIMATORS.get(facts.kind)
    return DEFAULT if fn is None else fn(facts, limits)


def facts_of(db: Database, job_ids: Iterable[str],
             cache: dict[str, CaptureFacts] | None = None) -> dict[str, JobFacts]:
    """The facts of each job (missing ids are left out). ``cache`` keeps each capture's
    facts by id across calls: a committed capture's manifest never changes."""
    cache = {} if cache is None else cache
    out: dict[str, JobFacts] = {}
    ids = list(job_ids)
    with db.session() as s:
        parents = jobrepo.parents_of(s, ids)
        for jid in ids:
            try:
                job = jobrepo.get_job(s, jid)
            except jobrepo.NotFound:
                continue
            cap = None
            if job.capture_id is not None:
                cap = cache.get(job.capture_id)
                if cap is None:
                    cap = _capture_facts(s, job.capture_id)
                    cache[job.capture_id] = cap
            ps = []
            for pid in parents.get(jid, []):
                p = jobrepo.get_job(s, pid)
                ps.append((p.kind, dict(p.params or {}), dict(p.result or {})))
            out[jid] = JobFacts(job.kind, dict(job.params or {}), cap, tuple(ps))
    return out


def _capture_facts(s: Any, capture_id: str) -> CaptureFacts:
    try:
        cap = caprepo.get_capture(s, capture_id)
        calib = (None if cap.rig_id is None else
                 caprepo.get_rig_version(s, cap.rig_id, cap.rig_version).calibration)
    except caprepo.NotFound:
        return CaptureFacts()
    return CaptureFacts.from_manifest(cap.manifest or {}, calib)


def gib(n: float) -> str:
    return f"{n / GiB:.2f} GiB"


# --- the kinds that ship with matacq -----------------------------------------------------
#
# Bytes per element: float32 RGB 12, uint16 RGB 6, a sample (fitting.samples.Samples:
# texel int64, wi, wo, value float32×3, weight) 48.

SAMPLE_BYTES = 48


def _validate(f: JobFacts, lim: Limits) -> Resources:
    """One image at a time: its codes (uint16 RGB 6 B), linear RGB (12 B), luminance and the
    percentile's copy (8 B), the saturation mask (1 B), rounded up to 32 B a pixel."""
    px = f.capture.max_pixels if f.capture else 0
    return Resources(128 * MiB + 32 * px, 1,
                     f"128 MiB + 32 B × {px} pixels of the largest image")


def _register(f: JobFacts, lim: Limits) -> Resources:
    """pycolmap and Open3D (512 MiB), SIFT on each of its threads (a float pyramid and
    descriptors, ≈ 64 B a pixel of one image, at most ``max_image_size``²), the registration images' depth and normal
    maps in multi-view stereo (16 B a pixel of every image), and the texel atlas."""
    c = f.capture or CaptureFacts()
    threads = max(1, int(f.params.get("threads", lim.colmap_threads) or lim.colmap_threads))
    atlas = _int(f.params.get("atlas_resolution"))
    texels = atlas * atlas
    side = _int(f.params.get("max_image_size")) or 3200  # SIFT works on images this size
    sift_px = min(c.max_pixels, side * side)
    mem = 512 * MiB + 64 * sift_px * threads + 16 * c.total_pixels + 128 * texels
    return Resources(mem, threads,
                     f"512 MiB + 64 B × {sift_px} px × {threads} threads + 16 B × "
                     f"{c.total_pixels} px of all images + 128 B × {texels} texels")


def _extract(f: JobFacts, lim: Limits) -> Resources:
    """A batch of shots in float32 RGB with per-pixel depth, primitive and ray arrays
    (≈ 64 B a pixel), per-texel state (256 B a texel), and two store chunks being merged."""
    c = f.capture or CaptureFacts()
    batch = max(1, min(_int(f.params.get("batch_images")) or 8, max(c.images, 1)))
    chunk = _int(f.params.get("chunk_samples")) or (1 << 21)
    texels = _int(f.parent_result("register").get("texels"))
    mem = 384 * MiB + 64 * batch * c.max_pixels + 256 * texels + 2 * SAMPLE_BYTES * chunk
    return Resources(mem, 1,
                     f"384 MiB + 64 B × {batch} images × {c.max_pixels} px + 256 B × "
                     f"{texels} texels + 2 chunks × {chunk} samples × {SAMPLE_BYTES} B")


def _fit(f: JobFacts, lim: Limits) -> Resources:
    """By model. ``ssf``: the chunks it fits itself (one at a time on its worker; the Dask
    map spreads the rest) and the held-out set, and per texel its normal equations (a
    components² Gram matrix and components × RGB right-hand side, float64, four copies);
    ``microfacet``: every weighted training sample in memory once (read chunk by chunk into
    arrays of the final size, ``SampleStore.read_all(weighted=True)``) plus its per-sample
    working arrays in float64 (≈ 2× the samples; 2 M samples of 20 000 texels peaked at
    141 B a sample by tracemalloc, against 197 B when the store was read whole and then
    filtered twice; with ``refine_normals`` one more copy); a dense model: what the job holds
    beside it (:data:`DENSE_JOB_BYTES` an entry) and the model's own estimate of its peak
    from the tensor's shape (:func:`dense_fit`; a rank-[4, 4, 16, 3] Tucker fit of a
    37 MiB 8 × 8 × 50 000 × 3 tensor peaked 545 MiB above its imports)."""
    ex = f.parent_result("extract")
    n = _int(ex.get("n_samples"))
    texels = _int(ex.get("n_texels"))
    model = str(f.params.get("model", ""))
    params = f.params.get("params") if isinstance(f.params.get("params"), dict) else {}
    assert isinstance(params, dict)
    base = 256 * MiB
    from fitting.registry import MODELS  # what the model consumes, not its name

    entry = MODELS.get(model)
    if entry is not None and entry.consumes == "samples" and entry.chunked:  # the SSF
        comps = (_int(params.get("components"))
                 or _int(entry.param_defaults().get("components")) or 4)
        chunk = min(n, _int(f.parent_params("extract").get("chunk_samples")) or (1 << 21))
        held = min(n, 500_000)
        per_texel = 32 * (comps * comps + 3 * comps) + 64  # four copies of gram + rhs, float64
        mem = base + 4 * SAMPLE_BYTES * chunk + 2 * SAMPLE_BYTES * held + per_texel * texels
        return Resources(mem, lim.ssf_threads or None,
                         f"256 MiB + 4 × {chunk} samples + 2 × {held} held-out samples × "
                         f"{SAMPLE_BYTES} B + {per_texel} B × {texels} texels "
                         f"({comps} components)")
    if entry is not None and entry.consumes == "samples":  # a per-texel lobe (microfacet)
        # the normal search holds a candidate's per-sample terms beside the fit's own (1 M
        # samples of 10 000 texels: 112 → 179 B a sample above the samples, tracemalloc)
        copies = 5 if params.get("refine_normals") is True else 4
        mem = base + copies * SAMPLE_BYTES * n + 512 * texels
        return Resources(mem, None,
                         f"256 MiB + {copies} × {n} samples × {SAMPLE_BYTES} B + 512 B × "
                         f"{texels} texels")
    c = f.capture or CaptureFacts()
    return dense_fit(model, params, (c.views, c.lights, texels, 3))[0]


#: What the fit job itself holds per tensor entry besides the model's own work: the float32
#: tensor (4 B) and its training and held-out masks, one bool per (view, light, texel) each
#: (2 × 1/3 B), rounded up. Its errors are summed over slabs of texels
#: (``fits._DenseData._entries``, a bounded amount the fixed 256 MiB covers), never over a
#: reconstruction of the whole tensor. Beside it: two copies of the model's package (the
#: best iterate early stopping keeps and the snapshot being scored), :func:`dense_fit`.
DENSE_JOB_BYTES = 5


def dense_fit(model: str, params: Mapping[str, Any], shape: tuple[int, ...]
              ) -> tuple[Resources, Any]:
    """The resources of fitting dense model ``model`` to a tensor of ``shape``, and the
    model's own :class:`~fitting.tensor.budget.Estimate` (its peak and package, from
    ``fitting.registry.estimate``: one source for admission and the check before queueing,
    ``service/fit_budget.py``). The estimate is None where the params are invalid (the job
    reports them) or the shape is empty; the memory is then the tensor's alone."""
    from fitting.base import InvalidParams
    from fitting.registry import estimate as model_estimate
    from fitting.tensor.directional import refit_peak_bytes

    entries = math.prod(shape)
    mem = 256 * MiB + DENSE_JOB_BYTES * entries
    basis = (f"256 MiB + {DENSE_JOB_BYTES} B × {'×'.join(map(str, shape))} entries "
             "(the job's tensor and masks)")
    est = None
    if entries:
        try:
            est = model_estimate(model, params, shape)
        except InvalidParams:
            est = None
    if est is not None:
        # after the fit, the directional refit (what the viewer draws) works beside the
        # model: the larger of the two working sets, not their sum
        refit = refit_peak_bytes(shape) if len(shape) == 4 else 0
        mem += max(est.peak_bytes, refit) + 2 * est.package_bytes
        basis += (f" + {gib(max(est.peak_bytes, refit))}, the larger of the model's fit "
                  f"({gib(est.peak_bytes)}: {est.basis}) and the directional refit "
                  f"({gib(refit)}) + 2 × {gib(est.package_bytes)} of packages (the best "
                  "iterate and a snapshot)")
    return Resources(mem, None, basis), est


declare("validate", priority=INTERACTIVE, estimate=_validate)
declare("register", priority=PIPELINE, estimate=_register)
declare("extract", priority=PIPELINE, estimate=_extract)
declare("fit", priority=LONG, estimate=_fit)
