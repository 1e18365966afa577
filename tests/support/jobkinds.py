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


@job_kind("test.sleep")
def sleep_job(ctx: JobContext) -> dict[str, Any]:
    steps = int(ctx.params.get("steps", 5))
    delay = float(ctx.params.get("delay", 0.1))
    for i in range(steps):
        ctx.progress(i / steps, f"step {i + 1}/{steps}", force=bool(ctx.params.get("force")))
        time.sleep(delay)
    return {"steps": steps, "attempt": ctx.attempt, "worker": ctx.worker}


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
