"""Invariances and contracts of the SSF fit (small problem, few sweeps)."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pytest

from fitting.base import param_names
from fitting.samples import Samples
from fitting.ssf import (
    SSF,
    SSFState,
    angular_normal_equations,
    chunk_summary,
    spatial_normal_equations,
    spatial_update_chunk,
    split_samples,
)
from fitting.ssf.affinity import nystrom_affinity, solve_spatial_cg
from fitting.ssf.kernels import predict_values, solve_texels
from tests.unit.fitting.ssf.conftest import Split

SUMMATION_RTOL = 1e-8  # results that differ only by floating-point summation order
EXACT_RTOL = 1e-12  # same arithmetic, e.g. a resumed fit or a round trip
SELF_FIT_RTOL = 2e-2  # refitting a model's own predictions: held-out rel. RMS

PARAMS: dict[str, Any] = {"components": 3, "knots": (10, 6, 6), "max_iter": 6, "tol": 0.0}


def fit(samples: Samples | Sequence[Any], **kw: Any) -> SSF:
    params = PARAMS | {k: v for k, v in kw.items() if k in param_names(SSF)}
    rest = {k: v for k, v in kw.items() if k not in params}
    return SSF(**params).fit(samples, **rest)


def pred(model: SSF, s: Samples) -> np.ndarray:
    return model.predict(s.texel, s.wi, s.wo)


def test_invariant_to_sample_order(small: Split) -> None:
    s = small.train.samples
    perm = np.random.default_rng(0).permutation(len(s))
    a = fit(s)
    b = fit(s.take(perm))
    np.testing.assert_allclose(pred(b, small.test.samples), pred(a, small.test.samples), rtol=SUMMATION_RTOL)


@pytest.mark.parametrize("lambda_spatial", [0.0, 1.0])
def test_invariant_to_chunking_and_mapper(small: Split, lambda_spatial: float) -> None:
    """Texel-sorted chunks (local spatial solves), unsorted chunks and a reordering mapper agree."""
    s = small.train.samples
    whole = fit(s, lambda_spatial=lambda_spatial, chunk_size=10**9, landmarks=16)
    sorted_chunks = split_samples(s, 400)
    assert len(sorted_chunks) > 3
    perm = np.random.default_rng(1).permutation(len(s))
    shuffled_chunks = split_samples(s.take(perm), 400)
    calls: list[int] = []

    def backwards(fn: Callable[[Samples], Any], chunks: Sequence[Any]) -> list[Any]:
        """Evaluate in reverse (as workers might), return in input order."""
        calls.append(len(chunks))
        return [fn(c) for c in chunks[::-1]][::-1]

    ref = pred(whole, small.test.samples)
    for chunks in (sorted_chunks, shuffled_chunks):
        m = fit(chunks, lambda_spatial=lambda_spatial, landmarks=16, map_chunks=backwards)
        np.testing.assert_allclose(pred(m, small.test.samples), ref, rtol=SUMMATION_RTOL)
    assert calls  # the mapper did the passes
    for bs in (257, 4096):
        m = fit(s, lambda_spatial=lambda_spatial, landmarks=16, block_size=bs)
        np.testing.assert_allclose(pred(m, small.test.samples), ref, rtol=SUMMATION_RTOL)


def test_c_and_f_order_inputs_agree(small: Split) -> None:
    s = small.train.samples
    f = Samples(
        texel=s.texel,
        wi=np.asfortranarray(s.wi),
        wo=np.asfortranarray(s.wo),
        value=np.asfortranarray(s.value),
        weight=s.weight,
    )
    assert not f.wi.flags.c_contiguous
    t = small.test.samples
    a, b = fit(s), fit(f)
    np.testing.assert_allclose(pred(b, t), pred(a, t), rtol=EXACT_RTOL)
    np.testing.assert_allclose(
        b.predict(t.texel, np.asfortranarray(t.wi), np.asfortranarray(t.wo)), pred(a, t), rtol=EXACT_RTOL
    )


def test_refits_its_own_predictions(small: Split) -> None:
    s, t = small.train.samples, small.test.samples
    teacher = fit(s)
    own = Samples.from_arrays(s.texel, s.wi, s.wo, pred(teacher, s))
    student = fit(own, max_iter=40, tol=1e-9, lambda_angular=1e-6)
    ref = pred(teacher, t)
    err = np.sqrt(np.mean((pred(student, t) - ref) ** 2)) / np.sqrt(np.mean(ref**2))
    print(f"self-fit: held-out rel RMS {err:.2e}")
    assert err <= SELF_FIT_RTOL


def test_round_trip_arrays(small: Split) -> None:
    m = fit(small.train.samples)
    arrays = m.to_arrays()
    json.dumps(arrays["meta"])
    c = m.get_params()["components"]
    assert {"factor_theta_h", "knots_theta_h", "knots_phi_d"} <= set(arrays)
    assert [k for k in arrays if k.startswith("coefficients")] == [
        f"coefficients/{k}" for k in range(c)]  # component by component (ssf arrays v2)
    assert arrays["meta"]["parameterisation"] == "isotropic"
    back = SSF.from_arrays(arrays)
    t = small.test.samples
    np.testing.assert_array_equal(pred(back, t), pred(m, t))
    assert back.get_params() == m.get_params() and back.nbytes == m.nbytes
    brdf = m.predict_brdf(t.texel, t.wi, t.wo)
    np.testing.assert_allclose(brdf * np.maximum(t.wi[:, 2], 0)[:, None], pred(m, t), rtol=1e-6)


def test_seeded_and_reproducible(small: Split) -> None:
    s = small.train.samples
    a = fit(s, lambda_spatial=1.0, landmarks=16, seed=3)
    b = fit(s, lambda_spatial=1.0, landmarks=16, seed=3)
    c = fit(s, lambda_spatial=1.0, landmarks=16, seed=4)
    np.testing.assert_array_equal(a.coefficients_, b.coefficients_)
    assert a.landmarks_ is not None and c.landmarks_ is not None
    assert not np.array_equal(a.landmarks_, c.landmarks_)


def test_checkpoint_resume_matches_uninterrupted(small: Split) -> None:
    s = small.train.samples
    full = fit(s, lambda_spatial=1.0, landmarks=16)
    saved: dict[str, Any] = {}

    def stop_at_3(it: int, info: dict[str, Any]) -> bool:
        saved.update(info["checkpoint"]())
        return it == 3

    first = fit(s, lambda_spatial=1.0, landmarks=16, callback=stop_at_3)
    assert first.stopped_ and first.n_iter_ == 3
    resumed = fit(s, lambda_spatial=1.0, landmarks=16, warm_start=saved)
    assert resumed.n_iter_ == full.n_iter_ == PARAMS["max_iter"]
    np.testing.assert_allclose(resumed.coefficients_, full.coefficients_, rtol=EXACT_RTOL)
    assert [h["loss"] for h in resumed.history_] == pytest.approx([h["loss"] for h in full.history_], rel=EXACT_RTOL)


def test_history_and_loss_bookkeeping(small: Split) -> None:
    """The loss from the normal equations equals the directly computed weighted error."""
    s = small.train.samples
    m = fit(s, tol=1e-12)
    direct = float((s.weight[:, None] * (pred(m, s) - s.value) ** 2).sum())
    assert m.history_[-1]["loss"] == pytest.approx(direct, rel=1e-6)
    losses = [h["loss"] for h in m.history_]
    assert all(b <= a * (1 + 1e-6) for a, b in zip(losses, losses[1:], strict=False))


def test_kernels_sum_over_chunks(small: Split) -> None:
    s = small.train.samples
    m = fit(s)
    state: SSFState = m.state_
    chunks = split_samples(s, 500)
    for d in range(3):
        a, b = angular_normal_equations(state, s, d)
        parts = [angular_normal_equations(state, c, d) for c in chunks]
        np.testing.assert_allclose(sum(p[0] for p in parts), a, rtol=1e-10, atol=1e-12 * np.abs(a).max())
        np.testing.assert_allclose(sum(p[1] for p in parts), b, rtol=1e-10, atol=1e-12 * np.abs(b).max())
    whole = spatial_normal_equations(state, s)
    local = solve_texels(whole.gram, whole.rhs)
    for c in chunks:
        block = spatial_update_chunk(state, c)
        sel = np.searchsorted(whole.texels, np.arange(block.texel_lo, block.texel_lo + len(block.coefficients)))
        np.testing.assert_allclose(block.coefficients, local[sel], rtol=1e-8, atol=1e-12)
    assert sum(chunk_summary(c).n for c in chunks) == len(s)


def test_cg_matches_dense_solve() -> None:
    rng = np.random.default_rng(5)
    t, c = 40, 3
    x = rng.standard_normal((t, c, 2 * c))
    gram = x @ x.transpose(0, 2, 1)
    gram[:5] *= 1e-3  # poorly observed texels
    rhs = rng.standard_normal((t, c, 3))
    feats = rng.standard_normal((t, 2))
    aff = nystrom_affinity(feats, 12, np.random.default_rng(0))
    sol, _ = solve_spatial_cg(gram, rhs, aff, 0.5, np.zeros_like(rhs), ridge=0.0, tol=1e-12, max_iter=500)
    lam = 0.5 * np.trace(gram, axis1=1, axis2=2).mean() / c
    lap = np.diag(aff.degree) - aff.basis @ aff.basis.T
    big = np.zeros((t * c, t * c))
    for i in range(t):
        big[i * c : (i + 1) * c, i * c : (i + 1) * c] = gram[i]
    big += lam * np.kron(lap, np.eye(c))
    ref = np.linalg.solve(big, rhs.reshape(t * c, 3)).reshape(t, c, 3)
    np.testing.assert_allclose(sol, ref, rtol=1e-6, atol=1e-9)


def test_callback_cancels_and_estimator_contract(small: Split) -> None:
    m = SSF(components=2, max_iter=50)
    assert m.get_params()["components"] == 2 and not hasattr(m, "coefficients_")
    with pytest.raises(RuntimeError, match="not fitted"):
        m.predict([0], [[0, 0, 1]], [[0, 0, 1]])
    out = m.fit(small.train.samples, callback=lambda it, info: it >= 2)
    assert out is m and m.stopped_ and m.n_iter_ == 2 and len(m.history_) == 2
    assert set(m.history_[0]) >= {"loss", "ser", "rms", "seconds"}
    with pytest.raises(ValueError, match="out of range"):
        m.predict([10**6], [[0, 0, 1]], [[0, 0, 1]])
    st = m.state_
    assert predict_values(st, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))).shape == (0, 3)
