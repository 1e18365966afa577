"""Map a fit's per-chunk kernels over the Dask cluster (the scale-out of the SSF seam).

Chunk ``i`` always goes to the same worker (``i mod n``, other workers allowed
if that one is busy or gone), and every worker keeps the chunks it loaded in a
bounded cache, so after the first pass each pass reads its samples where they
already live. Only the kernel's small result (normal equations, per-texel
systems) travels back.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from fitting.samples import Samples

R = TypeVar("R")
CACHE_BYTES = 2 << 30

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


def _apply(fn: Callable[[Samples], R], loader: Callable[[Any], Samples], handle: Any) -> R:
    return fn(_cached(loader, handle))


class DaskChunkMapper:
    """A ``ChunkMapper`` over a Dask client. ``loader(handle) -> Samples`` must be
    picklable (a module-level function or a small class) and hashable."""

    def __init__(self, client: Any, loader: Callable[[Any], Samples]) -> None:
        self.client = client
        self.loader = loader
        self.passes = 0

    def __call__(self, fn: Callable[[Samples], R], chunks: Sequence[Any], /) -> list[R]:
        workers = sorted(self.client.scheduler_info(n_workers=-1)["workers"])
        futures = []
        for i, handle in enumerate(chunks):
            hint = {"workers": [workers[i % len(workers)]], "allow_other_workers": True} if workers else {}
            futures.append(self.client.submit(_apply, fn, self.loader, handle, pure=False, **hint))
        self.passes += 1
        return list(self.client.gather(futures))
