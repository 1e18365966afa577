"""A dense fit is refused before it is queued when it would not fit its limits.

From the tensor's shape ``(views, lights, texels, 3)`` each dense model estimates its peak
memory and its package (``fitting.registry.estimate``; the job's own share and the whole
figure admission uses come from ``service.jobs.resources.dense_fit``, one source for both).
A fit whose memory exceeds ``MATACQ_FIT_MAX_MEMORY_BYTES`` (0: what admission allows on the
largest worker) or whose package exceeds ``MATACQ_FIT_MAX_PACKAGE_BYTES`` is answered 422,
the reason stating the estimate, the limit and the setting.

Where the shape comes from:

- ``POST /v1/captures/{id}/fits``: views and lights from the manifest (as admission counts
  them), texels from the extraction's result, else the registration's, else the register
  job's explicit ``atlas_resolution``² (an upper bound); with none of them (an automatic
  atlas not registered yet) the check is skipped and admission alone guards memory.
- commit ``fits``: the explicit ``register.atlas_resolution``² (an upper bound on the
  texels); with an automatic atlas the texels cannot be known before registration, and the
  fit is not checked at commit (admission still refuses one too big for every worker).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from service.errors import ProblemError
from service.jobs.resources import CaptureFacts, GiB, dense_fit
from service.services import Services
from storage import captures as caprepo
from storage import jobs as jobrepo


@dataclass(frozen=True)
class TensorShape:
    """A capture's dense tensor shape and where its texel count came from."""

    shape: tuple[int, int, int, int]
    source: str


def _size(n: float) -> str:
    for unit, k in (("TiB", 1 << 40), ("GiB", GiB), ("MiB", 1 << 20)):
        if n >= k:
            return f"{n / k:.3g} {unit}"
    return f"{int(n)} B"


def memory_limit(services: Services) -> tuple[int, str]:
    """The memory a fit may need and where the figure comes from."""
    s = services.settings
    if s.fit_max_memory_bytes:
        return s.fit_max_memory_bytes, "MATACQ_FIT_MAX_MEMORY_BYTES"
    limit = _worker_memory(services)
    if limit is None:
        return 0, "no worker memory limit"
    allowed = int(s.admission_memory_fraction * limit)
    return allowed, (f"MATACQ_FIT_MAX_MEMORY_BYTES unset: {s.admission_memory_fraction:.0%} "
                     f"(MATACQ_ADMISSION_MEMORY_FRACTION) of the largest worker's "
                     f"{_size(limit)} memory limit")


def _worker_memory(services: Services) -> int | None:
    """The largest worker's memory limit: asked of the scheduler where this process has one,
    else from ``MATACQ_DASK_MEMORY_LIMIT`` (auto: system memory / workers, as Dask reckons)."""
    if services.executor is not None:
        try:
            limits = [w.memory_limit for w in services.executor.capacity().values()]
        except Exception:  # the scheduler is unreachable: fall back on the settings
            limits = []
        if limits:
            return None if None in limits else max(m for m in limits if m is not None)
    from dask.utils import parse_bytes
    from distributed.system import MEMORY_LIMIT

    v = services.settings.dask_memory_limit
    return int(MEMORY_LIMIT // services.settings.dask_workers) if v == "auto" else int(parse_bytes(v))


def check(services: Services, model: str, params: Mapping[str, Any], where: TensorShape,
          field: str = "model") -> None:
    """422 where fit ``model`` with ``params`` on a tensor of ``where.shape`` exceeds the
    memory or package limit; nothing for a model of the samples or invalid params (the
    registry's own check answers those)."""
    resources, est = dense_fit(model, params, where.shape)
    if est is None:
        return
    shape = "×".join(map(str, where.shape))
    mem_limit, mem_why = memory_limit(services)
    pkg_limit = services.settings.fit_max_package_bytes
    problems = []
    if mem_limit and resources.memory > mem_limit:
        problems.append(
            f"needs an estimated {resources.memory} bytes ({_size(resources.memory)}) of memory "
            f"on a {shape} tensor ({where.source}), over the limit of {mem_limit} bytes "
            f"({_size(mem_limit)}, {mem_why}); estimate: {resources.basis}")
    if est.package_bytes > pkg_limit:
        problems.append(
            f"would write an estimated {est.package_bytes} bytes ({_size(est.package_bytes)}) "
            f"of package on a {shape} tensor ({where.source}), over the limit of {pkg_limit} "
            f"bytes ({_size(pkg_limit)}, MATACQ_FIT_MAX_PACKAGE_BYTES); estimate: {est.basis}")
    if problems:
        raise ProblemError(422, f"fit {model!r} would not fit: {problems[0]}; give smaller "
                           "ranks or a smaller ratio",
                           [{"file": None, "field": field, "reason": f"model {model!r} {p}"}
                            for p in problems])


def capture_shape(services: Services, capture_id: str) -> TensorShape | None:
    """The shape of capture ``capture_id``'s dense tensor as far as it is known now."""
    with services.db.session() as s:
        facts = CaptureFacts.from_manifest(*_manifest(s, capture_id))
        jobs = {k: _latest(s, capture_id, k) for k in ("extract", "register")}
    texels, source = 0, ""
    for kind, key in (("extract", "n_texels"), ("register", "texels")):
        job = jobs[kind]
        if job is not None and job[0] == "succeeded" and _int(job[1].get(key)):
            texels, source = _int(job[1][key]), f"texels of the {kind} job"
            break
    if not texels and jobs["register"] is not None:
        atlas = _int(jobs["register"][2].get("atlas_resolution"))
        texels, source = atlas * atlas, f"at most the {atlas}² texels of the atlas"
    if not texels or not facts.views or not facts.lights:
        return None
    return TensorShape((facts.views, facts.lights, texels, 3), source)


def commit_shape(manifest: Mapping[str, Any], calibration: Mapping[str, Any] | None,
                 register: Mapping[str, Any]) -> TensorShape | None:
    """The shape a commit's fits will see, where the register options fix the atlas."""
    facts = CaptureFacts.from_manifest(manifest, calibration)
    atlas = _int(register.get("atlas_resolution"))
    if not atlas or not facts.views or not facts.lights:
        return None
    return TensorShape((facts.views, facts.lights, atlas * atlas, 3),
                       f"at most the {atlas}² texels of the atlas")


def check_capture_fit(services: Services, capture_id: str, model: str,
                      params: Mapping[str, Any]) -> None:
    """``POST …/fits``: :func:`check` on the capture's tensor shape where it is known."""
    where = capture_shape(services, capture_id)
    if where is not None:
        check(services, model, params, where)


def check_commit_fits(services: Services, capture_id: str, register: Mapping[str, Any],
                      fits: list[Any]) -> None:
    """A commit's ``fits`` (``FitRequest``s): :func:`check` each where the shape is known."""
    with services.db.session() as s:
        where = commit_shape(*_manifest(s, capture_id), register)
    if where is None:
        return
    for i, f in enumerate(fits):
        check(services, f.model, f.params, where, field=f"fits[{i}].model")


def _manifest(s: Any, capture_id: str) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """The capture's manifest and its rig calibration (None: none, or gone)."""
    cap = caprepo.get_capture(s, capture_id)
    calib = None
    if cap.rig_id is not None:
        try:
            calib = caprepo.get_rig_version(s, cap.rig_id, cap.rig_version).calibration
        except caprepo.NotFound:
            calib = None
    return dict(cap.manifest or {}), calib


def _latest(s: Any, capture_id: str, kind: str
            ) -> tuple[str, dict[str, Any], dict[str, Any]] | None:
    """State, result and params of the capture's newest job of ``kind``."""
    items, _total = jobrepo.list_jobs(s, kind=kind, capture_id=capture_id, limit=1)
    if not items:
        return None
    return items[0].state, dict(items[0].result or {}), dict(items[0].params or {})


def _int(v: Any) -> int:
    return v if isinstance(v, int) and not isinstance(v, bool) and v > 0 else 0
