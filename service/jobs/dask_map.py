"""Map a fit's per-chunk kernels over the Dask cluster (the scale-out of the SSF seam).

Chunk ``i`` always goes to the same worker (``i mod n``, other workers allowed
if that one is busy or gone), and every worker keeps the chunks it loaded in a
bounded cache, so after the first pass each pass reads its samples where they
already live. Only the kernel's small result (normal equations, per-texel
systems) travels back.

Large arrays never travel through the scheduler. The kernel of a pass is a
``functools.partial`` of the fit's current state (the coefficients are
O(T·C): 20 MB at a million texels and a few components), and a task's
arguments are held by the scheduler and shipped with every task: once per
chunk and pass. The mapper pickles the kernel once per pass with its array
buffers out of band (pickle protocol 5), writes each large buffer to a file
in ``folder`` (the job's attempt folder on the shared data dir), and submits
only a :class:`SpilledCall`: the pickle's skeleton and the files' paths.
Workers memory-map the files (copy-on-write, so kernels get ordinary
writable arrays) and the OS page cache shares them between the tasks of a
worker. The files of a pass are removed once its results are gathered.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import cloudpickle
import numpy as np

from fitting.samples import Samples

R = TypeVar("R")
CACHE_BYTES = 2 << 30
#: Buffers smaller than this stay inside the pickle (a file per knot vector costs more
#: than it saves); everything larger goes to a file.
SPILL_MIN_BYTES = 64 << 10

_cache: OrderedDict[tuple[Any, Any], Samples] = OrderedDict()
_cache_bytes = 0
_lock = threading.Lock()


def _cached(loader: Callable[[Any], Samples], handle: Any) -> Samples:
    global _cache_bytes
    key = (loader, handle)
    with _lock:
        hit = _cache.get(key)
        if hit is not None:
            _cache.move_to_end(key)
            return hit
    samples = loader(handle)
    with _lock:
        _cache[key] = samples
        _cache_bytes += samples.nbytes
        while _cache_bytes > CACHE_BYTES and len(_cache) > 1:
            _, old = _cache.popitem(last=False)
            _cache_bytes -= old.nbytes
    return samples


@dataclass(frozen=True)
class SpilledCall:
    """A callable pickled with its large array buffers in files (see the module docstring).

    ``skeleton`` is the protocol-5 pickle without those buffers; ``buffers`` are the paths
    of the files holding them, in pickle order. A few KB whatever the arrays weigh."""

    skeleton: bytes
    buffers: tuple[str, ...]

    @classmethod
    def spill(cls, fn: Callable[..., Any], folder: Path) -> SpilledCall:
        """Pickle ``fn`` and write its large buffers to ``folder`` (named by content, so a
        buffer shared by two calls is written once)."""
        out: list[pickle.PickleBuffer] = []

        def keep_large(buf: pickle.PickleBuffer) -> bool:
            if buf.raw().nbytes < SPILL_MIN_BYTES:
                return True  # in band
            out.append(buf)
            return False

        skeleton = cloudpickle.dumps(fn, protocol=5, buffer_callback=keep_large)
        paths = []
        for buf in out:
            raw = buf.raw()
            path = folder / f"{hashlib.blake2b(raw, digest_size=16).hexdigest()}.buf"
            if not path.exists():
                tmp = path.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")
                with open(tmp, "wb") as f:
                    f.write(raw)
                os.replace(tmp, path)
            paths.append(str(path))
        return cls(skeleton, tuple(paths))

    def load(self) -> Callable[..., Any]:
        """The callable, its arrays backed by copy-on-write maps of the files."""
        bufs = [np.memmap(p, dtype=np.uint8, mode="c").data for p in self.buffers]
        fn: Callable[..., Any] = pickle.loads(self.skeleton, buffers=bufs)
        return fn

    @property
    def nbytes(self) -> int:
        """What the task carries: the skeleton and the paths."""
        return len(self.skeleton) + sum(len(p) for p in self.buffers)


def _apply(call: SpilledCall, loader: Callable[[Any], Samples], handle: Any) -> Any:
    from service.jobs.context import worker_threads
    from service.jobs.worker import pin_threads

    pin_threads(worker_threads())  # a worker that never ran a job attempt pins here
    return call.load()(_cached(loader, handle))


class DaskChunkMapper:
    """A ``ChunkMapper`` over a Dask client. ``loader(handle) -> Samples`` must be
    picklable (a module-level function or a small class) and hashable; ``folder`` must be
    readable by every worker (the job's attempt folder under the shared data dir)."""

    def __init__(self, client: Any, loader: Callable[[Any], Samples], folder: str | Path) -> None:
        self.client = client
        self.loader = loader
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.passes = 0
        #: the largest task payload submitted (the SpilledCall's bytes), for the tests
        self.max_task_bytes = 0

    def __call__(self, fn: Callable[[Samples], R], chunks: Sequence[Any], /) -> list[R]:
        workers = sorted(self.client.scheduler_info(n_workers=-1)["workers"])
        call = SpilledCall.spill(fn, self.folder)
        self.max_task_bytes = max(self.max_task_bytes, call.nbytes)
        try:
            futures = []
            for i, handle in enumerate(chunks):
                hint = ({"workers": [workers[i % len(workers)]], "allow_other_workers": True}
                        if workers else {})
                futures.append(self.client.submit(_apply, call, self.loader, handle, pure=False,
                                                  **hint))
            self.passes += 1
            return list(self.client.gather(futures))
        finally:  # every task of the pass is done (or failed): nobody reads its files again
            for p in call.buffers:
                Path(p).unlink(missing_ok=True)
