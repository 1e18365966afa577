"""BLAS/OpenMP pinning of a worker process (service.jobs.worker.pin_threads): the libraries
loaded before the pin and those loaded after it (scipy's own OpenBLAS) run the threads
the worker was given."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]

SCRIPT = """
import json, numpy
from threadpoolctl import threadpool_info
from service.jobs.worker import pin_threads
before = {p["filepath"] for p in threadpool_info()}
pin_threads(1)
pin_threads(1)  # a repeat is a no-op
import scipy.linalg  # loads scipy's OpenBLAS after the pin
pools = [(p["filepath"] in before, p["num_threads"]) for p in threadpool_info()]
print(json.dumps({"pools": pools, "env": __import__("os").environ["OPENBLAS_NUM_THREADS"]}))
"""


def test_pools_loaded_before_and_after_the_pin_use_the_given_threads() -> None:
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env["PYTHONPATH"] = str(ROOT)
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, cwd=ROOT, capture_output=True,
                         text=True, check=True, timeout=120)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["env"] == "1"
    assert any(loaded_before for loaded_before, _ in res["pools"])
    assert any(not loaded_before for loaded_before, _ in res["pools"])  # scipy's, loaded after
    assert all(n == 1 for _, n in res["pools"]), res["pools"]
