"""Job kinds for the job-system tests, loaded through MATACQ_JOB_MODULES.

They do what real kinds do (progress, cancellation checks, artifacts, side
effects) with controllable timing, so the tests can kill workers mid-job.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from service.jobs import JobContext, JobInputError, RetryableError, job_kind
from service.jobs.resources import INTERACTIVE, LONG, JobFacts, Limits, Resources, declare


@job_kind("test.sleep")
def sleep_job(ctx: JobContext) -> dict[str, Any]:
    steps = int(ctx.params.get("steps", 5))
    delay = float(ctx.params.get("delay", 0.1))
    for i in range(steps):
        ctx.progress(i / steps, f"step {i + 1}/{steps}", force=bool(ctx.params.get("force")))
        time.sleep(delay)
    return {"steps": steps, "attempt": ctx.attempt, "worker": ctx.worker}


@job_kind("test.report")
def report_job(ctx: JobContext) -> dict[str, Any]:
    """Publishes ``params["result"]`` as its result (what a fit reports), for the dashboard."""
    ctx.progress(0.5, "reporting", force=True)
    return dict(ctx.params.get("result") or {})


@job_kind("test.record")
def record_job(ctx: JobContext) -> dict[str, Any]:
    """Appends one line per execution to a log, then publishes an artifact."""
    log = Path(ctx.params["log"])
    with open(log, "a") as f:
        f.write(json.dumps({"job": ctx.job_id, "attempt": ctx.attempt, "pid": os.getpid()}) + "\n")
    delay = float(ctx.params.get("delay", 0.0))
    t0 = time.monotonic()
    while time.monotonic() - t0 < delay:
        ctx.progress((time.monotonic() - t0) / delay, "working")
        time.sleep(0.05)
    ctx.put_artifact("out.json", json.dumps({"job": ctx.job_id}).encode(), media_type="application/json")
    return {"pid": os.getpid(), "attempt": ctx.attempt}


@job_kind("test.fail")
def fail_job(ctx: JobContext) -> dict[str, Any]:
    def inner() -> None:
        raise ValueError(f"boom in {ctx.job_id}")

    inner()
    return {}


@job_kind("test.bad_input")
def bad_input_job(ctx: JobContext) -> dict[str, Any]:
    raise JobInputError("image 3 has no exposure time")


@job_kind("test.flaky")
def flaky_job(ctx: JobContext) -> dict[str, Any]:
    if ctx.attempt <= int(ctx.params.get("fail_times", 1)):
        raise RetryableError(f"transient failure on attempt {ctx.attempt}")
    return {"attempt": ctx.attempt}


@job_kind("test.checkpoint")
def checkpoint_job(ctx: JobContext) -> dict[str, Any]:
    import numpy as np

    state = ctx.load_checkpoint() or {"i": np.array(0)}
    start = int(state["i"])
    for i in range(start, int(ctx.params.get("n", 4))):
        ctx.save_checkpoint({"i": np.array(i + 1)})
        if ctx.attempt == 1 and i == 1:
            raise RetryableError("simulated crash after checkpoint 2")
    return {"resumed_from": start, "attempt": ctx.attempt}


def _hold_gil(seconds: float) -> None:
    """Block in C for ``seconds`` without releasing the GIL (``ctypes.PyDLL`` keeps it held
    through the call, as Open3D's Poisson reconstruction did for 26 s)."""
    import ctypes

    libc = ctypes.PyDLL(None)
    libc.poll.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_int]
    libc.poll(None, 0, int(seconds * 1000))


@job_kind("test.hold_gil")
def hold_gil_job(ctx: JobContext) -> dict[str, Any]:
    """Holds the GIL in one C call for ``seconds`` (on attempts ≤ ``hold_attempts``) and
    measures, with a probe thread, how long every other Python thread was blocked."""
    import threading

    seconds = float(ctx.params.get("seconds", 3.0))
    held = ctx.attempt <= int(ctx.params.get("hold_attempts", 99))
    if "log" in ctx.params:
        with open(ctx.params["log"], "a") as f:
            f.write(json.dumps({"attempt": ctx.attempt, "pid": os.getpid(), "holding": held,
                                "t": time.time()}) + "\n")
    ctx.progress(0.1, "holding the GIL" if held else "not holding the GIL", force=True)
    gaps = [0.0]
    stop = threading.Event()

    def probe() -> None:
        last = time.monotonic()
        while not stop.wait(0.02):
            now = time.monotonic()
            gaps[0] = max(gaps[0], now - last)
            last = now

    t = threading.Thread(target=probe, daemon=True)
    t.start()
    time.sleep(0.1)
    if held:
        _hold_gil(seconds)
    time.sleep(0.1)
    stop.set()
    t.join()
    ctx.progress(0.9, "released the GIL")
    return {"attempt": ctx.attempt, "held": held, "probe_max_gap_s": gaps[0]}


@job_kind("test.spin")
def spin_job(ctx: JobContext) -> dict[str, Any]:
    """A long inner loop that never reports progress but polls ``ctx.cancelled()``."""
    ctx.progress(0.0, "spinning", force=True)
    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < float(ctx.params.get("seconds", 30.0)):
        if ctx.cancelled():
            ctx.check()
        sum(range(2000))
        n += 1
    return {"iterations": n}


def _inner(x: int) -> int:
    return x + 1


@job_kind("test.secede")
def secede_job(ctx: JobContext) -> dict[str, Any]:
    """Runs an inner Dask task from the job (as the SSF fit does), then works ``delay`` s."""
    with ctx.dask_client() as client:
        inner = client.submit(_inner, 1, pure=False).result() if client is not None else None
        ctx.progress(0.5, "seceded", force=True)
        time.sleep(float(ctx.params.get("delay", 2.0)))
    return {"inner": inner}


@job_kind("test.threads")
def threads_job(ctx: JobContext) -> dict[str, Any]:
    """The BLAS/OpenMP thread limits a job sees, beside the threads its worker has."""
    import numpy as np
    from threadpoolctl import threadpool_info

    np.linalg.eigh(np.eye(64))  # BLAS is loaded and used
    from distributed import get_worker

    pools = {f"{p['user_api']}:{p['internal_api']}": p["num_threads"] for p in threadpool_info()}
    return {"pools": pools, "worker_threads": get_worker().state.nthreads, "ctx_threads": ctx.threads}


@job_kind("test.outputs")
def outputs_job(ctx: JobContext) -> dict[str, Any]:
    """Writes what the pipeline's jobs write: a work dir (as COLMAP's) and a folder it
    publishes (as the texel map) under its attempt folder, and a blob of its own (random:
    each attempt's is another). Appends ``{attempt, blob}`` to ``log``; fails retryably on
    attempts ≤ ``fail_times``; before publishing, waits while the file ``hold`` exists."""
    work = ctx.attempt_dir("work")
    (work / "scratch.bin").write_bytes(os.urandom(int(ctx.params.get("work_bytes", 65536))))
    tree = ctx.attempt_dir("tree")
    (tree / "part0.bin").write_bytes(os.urandom(4096))
    spec = ctx.put_artifact("out.bin", os.urandom(8192))
    with open(ctx.params["log"], "a") as f:
        f.write(json.dumps({"job": ctx.job_id, "attempt": ctx.attempt, "blob": spec.sha256}) + "\n")
    if ctx.attempt <= int(ctx.params.get("fail_times", 0)):
        raise RetryableError(f"attempt {ctx.attempt} fails on purpose")
    hold = ctx.params.get("hold")
    while hold and Path(hold).exists():
        ctx.progress(0.5, "holding", force=True)
        time.sleep(0.05)
    ctx.put_tree("tree", tree)
    return {"attempt": ctx.attempt}


# --- admission and priorities: kinds whose declared resources come from their params ----

def _declared(facts: JobFacts, limits: Limits) -> Resources:
    return Resources(int(facts.params.get("memory", 64 << 20)), facts.params.get("threads", 1),
                     "the job's params.memory")


@job_kind("test.hold")
@job_kind("test.hold_long")
@job_kind("test.hold_quick")
def hold_job(ctx: JobContext) -> dict[str, Any]:
    """Holds its declared resources for ``seconds``; with ``secede`` it leaves the worker's
    thread pool first, as the SSF fit does through ``ctx.dask_client()``."""
    seconds = float(ctx.params.get("seconds", 1.0))
    start = time.time()
    if ctx.params.get("secede"):
        with ctx.dask_client():
            time.sleep(seconds)
    else:
        time.sleep(seconds)
    return {"start": start, "end": time.time(), "worker": ctx.worker}


declare("test.hold", estimate=_declared)
declare("test.hold_long", priority=LONG, estimate=_declared)
declare("test.hold_quick", priority=INTERACTIVE, estimate=_declared)


def _kill_own_worker() -> None:
    import signal

    os.kill(os.getpid(), signal.SIGKILL)


@job_kind("test.inner_worker_dies")
def inner_worker_dies_job(ctx: JobContext) -> dict[str, Any]:
    """On attempt 1, an inner Dask task (as the SSF fit submits) kills the *other* worker's
    process, so the job itself lives on and sees the inner future fail; later attempts
    run the inner task normally."""
    from distributed import get_worker

    me = get_worker().address
    with ctx.dask_client() as client:
        assert client is not None
        others = sorted(w for w in client.scheduler_info(n_workers=-1)["workers"] if w != me)
        if ctx.attempt == 1:
            fut = client.submit(_kill_own_worker, workers=others, allow_other_workers=False,
                                pure=False)
        else:
            fut = client.submit(_inner, ctx.attempt, pure=False)
        inner = fut.result()
    return {"attempt": ctx.attempt, "inner": inner, "killed": others[:1]}
