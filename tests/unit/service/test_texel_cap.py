"""The register job's texel cap: the most texels the fits queued downstream of it can hold,
from the same estimates admission uses (service/jobs/texel_cap.py), on both databases."""

from __future__ import annotations

from dataclasses import replace

import pytest
from sqlalchemy import update

from service.jobs import resources as jobres
from service.jobs.resources import GiB, Limits
from service.jobs.texel_cap import MAX_TEXELS, cap_of, queued_fits, texel_cap
from storage.db import Database
from storage.models import Job
from tests.unit.service.test_resources import _capture, _job

SPT = 124.0  # the medium dome's mean samples per texel


def _memory_at(db: Database, job_id: str, texels: int, spt: float = SPT) -> int:
    facts = jobres.facts_of(db, [job_id])[job_id]
    ex = ("extract", {}, {"n_texels": texels, "n_samples": round(spt * texels)})
    return jobres.estimate(replace(facts, parents=(ex,)), Limits()).memory


def _chain(db: Database, *fits: dict) -> tuple[str, list[str]]:
    cap = _capture(db)  # 3 views × 4 lights
    reg = _job(db, "register", cap)
    ext = _job(db, "extract", cap, (reg,))
    return reg, [_job(db, "fit", cap, (ext,), **f) for f in fits]


def test_the_cap_is_the_largest_texel_count_every_queued_fit_holds(db: Database) -> None:
    reg, (micro, pca, ssf) = _chain(db, {"model": "microfacet"}, {"model": "pca"},
                                    {"model": "ssf"})
    assert sorted(queued_fits(db, reg)) == sorted([micro, pca, ssf])
    memory = 4 * GiB
    fn = texel_cap(db, reg, Limits(), memory)
    assert fn is not None
    cap = fn(SPT)
    assert cap is not None
    # each fit's own largest count; the cap is the smallest, named in the reason
    own = {}
    for jid in (micro, pca):
        got = cap_of(list(jobres.facts_of(db, [jid]).values()), Limits(), memory, SPT)
        assert got is not None
        assert _memory_at(db, jid, got.texels) <= memory < _memory_at(db, jid,
                                                                      int(got.texels * 1.01) + 1)
        own[jid] = got.texels
    assert cap.texels == min(own.values())
    which = "microfacet" if own[micro] < own[pca] else "pca"
    assert f"fit {which!r} within 4.00 GiB" in cap.reason
    # the chunked SSF holds samples a chunk at a time: many more texels than the others
    chunked = cap_of(list(jobres.facts_of(db, [ssf]).values()), Limits(), memory, SPT)
    assert chunked is None or chunked.texels > 10 * cap.texels
    assert chunked is None or chunked.texels < MAX_TEXELS
    # more samples per texel: fewer texels for the samples' fit
    fewer = cap_of(list(jobres.facts_of(db, [micro]).values()), Limits(), memory, 4 * SPT)
    assert fewer is not None and fewer.texels < own[micro]


def test_no_cap_without_queued_fits_or_a_memory_limit(db: Database) -> None:
    reg, _ = _chain(db)
    assert texel_cap(db, reg, Limits(), 4 * GiB) is None
    reg, (fit,) = _chain(db, {"model": "microfacet"})
    assert texel_cap(db, reg, Limits(), 0) is None
    # a fit that ran already (or was cancelled) is not one the registration feeds
    with db.session() as s:
        s.execute(update(Job).where(Job.id == fit).values(state="cancelled"))
    assert queued_fits(db, reg) == [] and texel_cap(db, reg, Limits(), 4 * GiB) is None
    # a fit too big for the memory at a single texel: cap 0 (the registration ignores caps
    # below its floor and warns; admission refuses the fit with its estimate)
    reg, (fit,) = _chain(db, {"model": "microfacet"})
    tiny = cap_of(list(jobres.facts_of(db, [fit]).values()), Limits(), 1 << 20, SPT)
    assert tiny is not None and tiny.texels == 0


@pytest.mark.parametrize("memory_gib", [1, 8, 64])
def test_the_bisection_is_tight(db: Database, memory_gib: int) -> None:
    reg, (fit,) = _chain(db, {"model": "microfacet"})
    got = cap_of(list(jobres.facts_of(db, [fit]).values()), Limits(), memory_gib * GiB, SPT)
    assert got is not None
    assert _memory_at(db, fit, got.texels) <= memory_gib * GiB
    assert _memory_at(db, fit, int(got.texels * 1.006) + 2) > memory_gib * GiB
