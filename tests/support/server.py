"""Run ``matacq serve`` as a real subprocess (for memory and throughput measurements)."""

from __future__ import annotations

import hashlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import psutil

ADMIN = "bench-admin-secret"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServeProcess:
    def __init__(self, data_dir: Path, **env: str) -> None:
        self.port = free_port()
        self.env = {**os.environ, "MATACQ_DATA_DIR": str(data_dir), "MATACQ_PORT": str(self.port),
                    "MATACQ_ADMIN_TOKEN": ADMIN, "MATACQ_DASK_WORKERS": "1",
                    "MATACQ_LOG_LEVEL": "warning", **env}
        self.log = open(data_dir.parent / f"serve-{self.port}.log", "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve"], env=self.env,
                                     stdout=self.log, stderr=self.log)
        self.url = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"matacq serve exited with {self.proc.returncode}")
            try:
                if httpx.get(self.url + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        else:
            raise RuntimeError("matacq serve did not become healthy")
        self.ps = psutil.Process(self.proc.pid)

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers={"Authorization": f"Bearer {ADMIN}"},
                            timeout=600)

    def rss(self) -> int:
        """Resident memory of the API process itself (not the Dask worker children)."""
        return int(self.ps.memory_info().rss)

    def tree_rss(self) -> int:
        """Resident memory of the API process and all its descendants (the Dask workers)."""
        total = 0
        for p in [self.ps, *self.ps.children(recursive=True)]:
            try:
                total += p.memory_info().rss
            except psutil.Error:  # a child that ended between listing and reading
                pass
        return total

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


class PeakSampler:
    """Samples a callable every ``interval`` seconds in a thread: the maximum (``peak``) and
    the timestamped samples, for the peak within a time window (``peak_between``)."""

    def __init__(self, fn: Callable[[], int], interval: float = 0.02) -> None:
        self.fn = fn
        self.interval = interval
        self.peak = 0
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            value = self.fn()
            self.samples.append((time.time(), value))
            self.peak = max(self.peak, value)
            self._stop.wait(self.interval)

    def peak_between(self, t0: float, t1: float) -> int:
        return max((v for t, v in self.samples if t0 <= t <= t1), default=0)

    def __enter__(self) -> PeakSampler:
        self._t.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._t.join()


def pattern(size: int, block: int = 1 << 20, seed: int = 0) -> Iterator[bytes]:
    """``size`` pseudo-random bytes as 1 MiB blocks, reproducible and cheap to regenerate."""
    base = hashlib.sha256(str(seed).encode()).digest() * (block // 32)
    i = 0
    sent = 0
    while sent < size:
        n = min(block, size - sent)
        blk = i.to_bytes(8, "little") + base[8:n] if n > 8 else base[:n]
        yield blk[:n]
        sent += n
        i += 1


def pattern_digest(size: int, seed: int = 0) -> str:
    h = hashlib.sha256()
    for b in pattern(size, seed=seed):
        h.update(b)
    return h.hexdigest()
