"""The most texels a capture's queued fits can hold: the register job's cap on the
automatic texel count (:mod:`acquisition.registration.texel_size`, *Memory cap*).

A commit queues its fits with the chain (``service/captures.py``), so when the register job
runs, the fits that will read its texels are known: the queued ``fit`` children of its
``extract`` children. Each one's memory is what admission will estimate for it
(:func:`service.jobs.resources.estimate`, one source for both), evaluated on the texel and
sample counts a texel count ``t`` gives (``t`` texels, ``t × mean samples per texel``
samples). Estimates grow with ``t``, so the largest ``t`` within the memory a fit may use
(``WorkerConfig.fit_memory_bytes``: ``MATACQ_FIT_MAX_MEMORY_BYTES``, else the admission
fraction of the largest worker's memory limit, as the runner reckons it) is found by
bisection; the cap is the smallest over the fits. Nothing here names a model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from acquisition.registration.texel_size import TexelCap, TexelCapFn
from service.jobs import resources as jobres
from storage import jobs as jobrepo
from storage.db import Database
from storage.models import JobState

#: The largest texel count a cap is searched up to (an atlas of 4096² texels).
MAX_TEXELS = 4096 * 4096


def queued_fits(db: Database, register_id: str) -> list[str]:
    """The ids of the queued fit jobs downstream of register job ``register_id``."""
    with db.session() as s:
        return [f.id for ex in jobrepo.children_of_kind(s, register_id, "extract")
                for f in jobrepo.children_of_kind(s, ex.id, "fit")
                if f.state == JobState.QUEUED]


def _memory(facts: jobres.JobFacts, limits: jobres.Limits, texels: int, spt: float) -> int:
    """The fit's estimated memory on ``texels`` texels of ``spt`` samples each on average."""
    extract = ("extract", facts.parent_params("extract"),
               {"n_texels": texels, "n_samples": int(round(spt * texels))})
    others = tuple(p for p in facts.parents if p[0] != "extract")
    return jobres.estimate(replace(facts, parents=(extract, *others)), limits).memory


def cap_of(facts: Sequence[jobres.JobFacts], limits: jobres.Limits, memory: int,
           spt: float) -> TexelCap | None:
    """The smallest, over the fits of ``facts``, of the most texels each can hold within
    ``memory`` bytes; None when every fit holds :data:`MAX_TEXELS` (or no memory limit)."""
    if memory <= 0:
        return None
    best: TexelCap | None = None
    for f in facts:
        if _memory(f, limits, MAX_TEXELS, spt) <= memory:
            continue
        lo, hi = 0, MAX_TEXELS  # _memory(lo) <= memory < _memory(hi), or lo = 0: not even one
        if _memory(f, limits, 1, spt) > memory:
            hi = 1
        while hi - lo > max(1, lo // 200):  # to 0.5 %
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if _memory(f, limits, mid, spt) <= memory else (lo, mid)
        if best is None or lo < best.texels:
            name = str(f.params.get("model", "?"))
            best = TexelCap(lo, f"fit {name!r} within {jobres.gib(memory)}: "
                                f"{jobres.gib(_memory(f, limits, max(lo, 1), spt))} at "
                                f"{lo} texels of {spt:.1f} samples")
    return best


def texel_cap(db: Database, register_id: str, limits: jobres.Limits, memory: int
              ) -> TexelCapFn | None:
    """The cap function the registration calls with its expected mean samples per texel,
    for the fits queued downstream of ``register_id`` (None: no fit queued or no limit)."""
    if memory <= 0:
        return None
    ids = queued_fits(db, register_id)
    facts = list(jobres.facts_of(db, ids).values())
    if not facts:
        return None
    return lambda spt: cap_of(facts, limits, memory, spt)
