"""Resource estimates from stored metadata (both databases), and the runner's accounting."""

from __future__ import annotations

from typing import Any

from sqlalchemy import update

from service.executor import WorkerSlot
from service.jobs import resources as jobres
from service.jobs.resources import CaptureFacts, GiB, Limits, MiB, Resources
from service.runner import Admission
from storage import captures as caprepo
from storage import jobs as jobrepo
from storage.db import Database
from storage.models import Job

W, H = 4000, 3000  # the rig's sensor: 12 Mpx


def _capture(db: Database) -> str:
    calib = {"id": "dome1", "kind": "dome",
             "sensors": [{"id": "cam", "model": "PINHOLE", "width": W, "height": H,
                          "params": [1, 1, 1, 1]}],
             "views": [{"id": f"v{v}", "sensor": "cam"} for v in range(3)]}
    images = [{"file": f"v{v}_l{li}.exr", "view": f"v{v}", "light": f"l{li}"}
              for v in range(3) for li in range(4)]
    manifest = {"rig": {"kind": "dome", "calibration": {"id": "dome1", "version": 1}},
                "images": images, "files": []}
    with db.session() as s:
        caprepo.add_rig_version(s, "dome1", "dome", calib)
        return caprepo.create_capture(s, name="c", rig_kind="dome", manifest=manifest, files=[],
                                      rig_id="dome1", rig_version=1).id


def _job(db: Database, kind: str, cap: str, parents: tuple[str, ...] = (),
         result: dict[str, Any] | None = None, **params: Any) -> str:
    with db.session() as s:
        jid = jobrepo.create_job(s, kind, capture_id=cap, params=params, parents=parents).id
        if result is not None:
            s.execute(update(Job).where(Job.id == jid).values(state="succeeded", result=result))
        return jid


def test_estimates_come_from_the_manifest_the_rig_and_the_parents_results(db: Database) -> None:
    cap = _capture(db)
    reg = _job(db, "register", cap, result={"texels": 1_000_000}, threads=2)
    ext = _job(db, "extract", cap, (reg,), result={"n_samples": 50_000_000, "n_texels": 1_000_000})
    jobs = {"validate": _job(db, "validate", cap),
            "extract": _job(db, "extract", cap, (reg,)),
            "ssf": _job(db, "fit", cap, (ext,), model="ssf", params={"components": 4}),
            "microfacet": _job(db, "fit", cap, (ext,), model="microfacet"),
            "tucker": _job(db, "fit", cap, (ext,), model="tucker",
                           params={"ranks": [3, 4, 16, 3]}),
            "tucker_full": _job(db, "fit", cap, (ext,), model="em",
                                params={"inner": "tucker", "inner_params": {"ratio": None}}),
            "em_tucker": _job(db, "fit", cap, (ext,), model="em-tucker",
                              params={"inner_params": {"ranks": [3, 4, 16, 3]}}),
            "register": reg}
    facts = jobres.facts_of(db, jobs.values())
    assert facts[jobs["validate"]].capture == CaptureFacts(
        images=12, views=3, lights=4, max_pixels=W * H, total_pixels=12 * W * H)
    est = {k: jobres.estimate(facts[j], Limits()) for k, j in jobs.items()}
    assert est["validate"] == Resources(128 * MiB + 32 * W * H, 1, est["validate"].basis)
    assert "12000000 pixels" in est["validate"].basis
    assert est["register"].threads == 2  # its params, not the default
    assert est["extract"].memory == (384 * MiB + 64 * 8 * W * H + 256 * 1_000_000
                                     + 2 * 48 * (1 << 21))
    # microfacet holds every sample: 50 M × 48 B × 4 ≈ 8.9 GiB; ssf only chunks
    assert est["microfacet"].memory == 256 * MiB + 4 * 48 * 50_000_000 + 512 * 1_000_000
    assert est["microfacet"].threads is None
    assert est["ssf"].memory < 2 * GiB < est["microfacet"].memory
    # a dense model: the job's 5 B an entry of the views × lights × texels × RGB tensor
    # (float32 and two masks per (view, light, texel)), the model's own estimate
    # (fitting.registry.estimate): inside EM (the tensor has gaps), Tucker's input and five
    # float64 copies, EM's four, and the factors of its ranks; and two of its packages
    E = 3 * 4 * 1_000_000 * 3
    dense = 256 * MiB + jobres.DENSE_JOB_BYTES * E
    assert dense + (9 + 40 + 34) * E < est["tucker"].memory < dense + 100 * E + 64 * MiB
    assert "3×4×1000000×3 entries" in est["tucker"].basis and "ranks [3, 4, 16, 3]" in \
        est["tucker"].basis
    assert est["tucker_full"].memory > 2 * 8 * 1_000_000**2  # np.eye(texels), float64
    assert est["em_tucker"].memory == est["tucker"].memory  # its ranks are in inner_params


def test_malformed_metadata_estimates_without_failing() -> None:
    facts = CaptureFacts.from_manifest({"images": [{"view": "x"}, "junk"], "sensors": "no"})
    assert facts == CaptureFacts(images=1, views=1, lights=1)
    assert jobres.estimate(jobres.JobFacts("fit"), Limits()).memory > 0
    assert jobres.estimate(jobres.JobFacts("no.such.kind"), Limits()) == jobres.DEFAULT


def test_priorities_put_interactive_first_and_fits_last() -> None:
    p = jobres.priorities()
    assert p["validate"] < p["register"] == p["extract"] < p["fit"]


def slots(*specs: tuple[int, int | None]) -> dict[str, WorkerSlot]:
    return {f"w{i}": WorkerSlot(f"w{i}", t, m) for i, (t, m) in enumerate(specs)}


def test_admission_fits_threads_and_memory_best_fit_first() -> None:
    adm = Admission(slots((2, 10 * GiB), (2, 5 * GiB)), 0.8)  # admits 8 and 4 GiB
    small = Resources(3 * GiB, 1)
    assert adm.place(small) == "w1"  # the tighter hole; the big one stays for big jobs
    adm.reserve("w1", small)
    assert adm.place(Resources(2 * GiB, 1)) == "w0"  # w1 has 1 GiB admissible left
    assert adm.place(Resources(GiB // 2, None)) == "w0"  # all threads: w1 has one in use
    adm.reserve("w0", Resources(7 * GiB, 2))
    assert adm.place(Resources(MiB, 1)) == "w1" and adm.place(Resources(2 * GiB, 1)) is None
    assert adm.never_fits(Resources(8 * GiB, 1)) is None  # fits w0 once it is idle


def test_a_job_bigger_than_every_worker_is_named_with_the_largest() -> None:
    adm = Admission(slots((1, 4 * GiB), (1, 10 * GiB)), 0.8)
    why = adm.never_fits(Resources(9 * GiB, 1, "6 × 40000000 samples × 48 B"))
    assert why == ("needs an estimated 9.00 GiB of memory (6 × 40000000 samples × 48 B); the "
                   "largest worker, w1, admits 8.00 GiB (80% of its 10.00 GiB memory limit, "
                   "MATACQ_ADMISSION_MEMORY_FRACTION)")
    # a worker without a memory limit is bounded by threads alone
    assert Admission(slots((1, 4 * GiB), (1, None)), 0.8).never_fits(Resources(99 * GiB)) is None
    assert Admission({}, 0.8).never_fits(Resources(99 * GiB)) is None  # no worker known yet


def test_microfacet_estimate_covers_its_traced_peak() -> None:
    """The admission formula's per-sample part (``copies × 48 B``) covers what a
    ``microfacet`` fit holds per sample (tracemalloc, the samples included), with and
    without the normal search, on a sample-heavy capture (100 samples a texel), so the
    256 MiB constant is not what makes it fit."""
    import tracemalloc

    import numpy as np

    from acquisition.synthetic import MATERIALS, evaluate_brdf
    from fitting.microfacet import Microfacet
    from fitting.samples import Samples

    rng = np.random.default_rng(0)
    t, per = 2000, 100
    names = [m["name"] for m in MATERIALS]
    weights = np.zeros((t, len(MATERIALS)))
    weights[np.arange(t), rng.choice([names.index("matte"), names.index("plastic")], t)] = 1
    albedo = rng.uniform(0.1, 0.9, (t, 3))
    for refine in (False, True):
        # numba's compiler (or its cache loader) allocates through Python: not the fit's
        # (in the dtypes measured below: a kernel compiled for another signature there
        # would be counted)
        small = np.repeat(np.arange(20), 30)
        dirs = (np.tile([[0.3, 0.1, 0.95]], (small.size, 1))
                + rng.normal(0, 0.1, (small.size, 3))).astype(np.float32)
        Microfacet(refine_normals=refine).fit(Samples(
            small, dirs, dirs[:, [1, 0, 2]], np.full((small.size, 3), 0.2, np.float32),
            np.ones(small.size, np.float32)), 20)
        tracemalloc.start()
        texel = np.repeat(np.arange(t), per)
        wi = rng.normal(size=(t * per, 3))
        wo = rng.normal(size=(t * per, 3))
        wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]) + 0.05, np.abs(wo[:, 2]) + 0.05
        wi /= np.linalg.norm(wi, axis=1, keepdims=True)
        wo /= np.linalg.norm(wo, axis=1, keepdims=True)
        value = evaluate_brdf(albedo[texel], weights[texel], wi, wo) * wi[:, 2:3]
        f32 = np.float32  # as the sample store holds them
        samples = Samples(texel, wi.astype(f32), wo.astype(f32), value.astype(f32),
                          np.ones(len(texel), f32))
        del wi, wo, value
        base = tracemalloc.get_traced_memory()[0] - samples.nbytes
        tracemalloc.reset_peak()
        Microfacet(refine_normals=refine).fit(samples, t)
        peak = tracemalloc.get_traced_memory()[1] - base
        tracemalloc.stop()
        copies = 5 if refine else 4
        budget = copies * jobres.SAMPLE_BYTES * len(samples) + 512 * t
        print(f"refine_normals={refine}: {peak / len(samples):.0f} B a sample traced, "
              f"budget {budget / len(samples):.0f}")
        assert peak < budget, (refine, peak, budget)
        del samples
