"""fitting.tensor.directional: a dense model's (B, C) terms are the model, and the angular
refit recovers a smooth reflectance between the captured directions on curved geometry."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from acquisition.jsonable import jsonable
from fitting.ssf.angles import half_difference
from fitting.tensor import CP, EM, KCTA, PCA, Tucker, WeightedCP, WeightedTucker
from fitting.tensor import directional as d
from storage.package import package_bytes, read_package, split_model_arrays

from ._synth import low_rank_tucker


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _dirs(n: int, rng: np.random.Generator) -> np.ndarray:
    el, az = np.radians(rng.uniform(15, 80, n)), rng.uniform(0, 2 * np.pi, n)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)


def curved_capture(T: int, V: int, L: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Local directions (wo (V, T, 3), wi (L, T, 3)) of fixed world views and lights seen
    by texels on a sphere cap (normals up to 35° off +z): every texel's angles differ."""
    rng = np.random.default_rng(seed)
    a, b = np.radians(rng.uniform(0, 35, T)), rng.uniform(0, 2 * np.pi, T)
    n = np.stack([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)], 1)
    tg = _unit(np.cross([0.3, 1.0, 0.1], n))
    R = np.stack([tg, np.cross(n, tg), n], 1)  # local = R @ world
    return np.einsum("tij,vj->vti", R, _dirs(V, rng)), np.einsum("tij,lj->lti", R, _dirs(L, rng))


def _g(th: np.ndarray, td: np.ndarray, pd: np.ndarray) -> np.ndarray:
    """Three smooth angular functions: constant, a highlight in θh, a θd/φd falloff."""
    return np.stack([np.ones_like(th), np.exp(-th**2 / 0.15),
                     np.cos(td) ** 2 * (1 + 0.3 * np.cos(2 * pd))], 1)


def _truth(wi: np.ndarray, wo: np.ndarray, tex: np.ndarray, S: np.ndarray) -> np.ndarray:
    th, td, pd, ci = half_difference(wi, wo, False)
    return ci[:, None] * np.einsum("nk,nkc->nc", _g(th, td, pd), S[tex])


def _smooth_capture(T: int = 120, V: int = 9, L: int = 9
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(wo, wi, S, X): the curved capture of :func:`_truth`'s three angular functions
    with seeded per-texel weights ``S`` (T, 3, 3), the tensor X (V, L, T, 3)."""
    wo, wi = curved_capture(T, V, L)
    S = np.random.default_rng(1).uniform(0.2, 1, (T, 3, 3)) * np.array([[1], [0.5], [0.8]])
    v, li, t = (i.ravel() for i in np.meshgrid(np.arange(V), np.arange(L), np.arange(T),
                                                 indexing="ij"))
    return wo, wi, S, _truth(wi[li, t], wo[v, t], t, S).reshape(V, L, T, 3)


def test_refit_recovers_a_smooth_angular_function_between_captured_views() -> None:
    T, V, L = 120, 9, 9
    wo, wi, S, X = _smooth_capture(T, V, L)
    # view 0 is never seen: the material must interpolate it from the other 8 views
    terms, err = d.compress(d.tensor_terms(X[1:]), 16)
    # the recovery capability: 16 terms, mild smoothing, φd free (the truth depends on it)
    m = d.refit(terms, wo[1:], wi, np.ones((V - 1, L, T)), smoothness=1e-2, flat_phi_d=0.0)
    lv, tv = np.nonzero((wo[0][None, :, 2] > 0) & (wi[:, :, 2] > 0))
    pred, want = m.predict(tv, wi[lv, tv], wo[0, tv]), X[0][lv, tv]
    rel = np.sqrt(((pred - want) ** 2).sum() / (want**2).sum())
    # measured 0.025 (and 0.14 without the block-coordinate sweeps); truncation to 16
    # terms alone leaves 0.016 of the unfolding
    assert rel < 0.05, rel
    # and at random pairs over the angles the capture covers (θh < 40°): the function
    rng = np.random.default_rng(2)
    wi_r, wo_r = _unit(rng.normal(size=(2000, 3))), _unit(rng.normal(size=(2000, 3)))
    wi_r[:, 2], wo_r[:, 2] = np.abs(wi_r[:, 2]) + 0.3, np.abs(wo_r[:, 2]) + 0.3
    wi_r, wo_r = _unit(wi_r), _unit(wo_r)
    th = half_difference(wi_r, wo_r, False)[0]
    keep = th < np.radians(40)
    tr = rng.integers(0, T, 2000)[keep]
    p, w = m.predict(tr, wi_r[keep], wo_r[keep]), _truth(wi_r[keep], wo_r[keep], tr, S)
    assert np.sqrt(((p - w) ** 2).sum() / (w**2).sum()) < 0.08


def test_bounded_refit_fits_its_tables_on_a_texel_subset_and_solves_every_texel() -> None:
    """Past ``max_entries``, the tables come from a seeded subset of whole texels and every
    other texel's coefficients are solved against them chunk by chunk: the held-out view
    is predicted almost as well as by the whole refit (measured 0.026 vs 0.025 with a
    third of the texels), and the memory bound counts the capped working set."""
    T, V, L = 120, 9, 9
    wo, wi, S, X = _smooth_capture(T, V, L)
    terms, _ = d.compress(d.tensor_terms(X[1:]), 16)
    w = np.ones((V - 1, L, T))
    entries = int(((wo[1:, None, :, 2] > 0) & (wi[None, :, :, 2] > 0)).sum())
    lv, tv = np.nonzero((wo[0][None, :, 2] > 0) & (wi[:, :, 2] > 0))
    want = X[0][lv, tv]

    def rel(m: d.DirectionalMaterial) -> float:
        pred = m.predict(tv, wi[lv, tv], wo[0, tv])
        return float(np.sqrt(((pred - want) ** 2).sum() / (want**2).sum()))

    whole = d.refit(terms, wo[1:], wi, w, smoothness=1e-2, flat_phi_d=0.0)
    same = d.refit(terms, wo[1:], wi, w, smoothness=1e-2, flat_phi_d=0.0, max_entries=entries)
    np.testing.assert_array_equal(same.table, whole.table)  # under the bound: the same fit
    part = d.refit(terms, wo[1:], wi, w, smoothness=1e-2, flat_phi_d=0.0,
                   max_entries=entries // 3)
    assert part.coefficients.shape == whole.coefficients.shape
    assert not np.array_equal(part.table, whole.table)
    assert rel(part) < max(1.5 * rel(whole), 0.05), (rel(part), rel(whole))
    assert d.refit_peak_bytes((8, 8, 10**6, 3)) < 2 * d.REFIT_BYTES * d.MAX_REFIT_ENTRIES + 3e8


SHAPE = (5, 6, 40, 3)


@functools.cache
def _fitted() -> dict[str, object]:
    X = low_rank_tucker(SHAPE, (3, 3, 4, 3), seed=3) + 0.5
    mask = np.random.default_rng(4).uniform(size=SHAPE) > 0.1
    return {
        "pca": PCA(rank=4).fit(X),
        "cp": CP(rank=5, max_iter=20).fit(X),
        "tucker": Tucker(ranks=[3, 3, 4, 3]).fit(X),
        "em-pca": EM(inner="pca", inner_params={"rank": 3}, max_iter=3).fit(X, mask=mask),
        "wcp": WeightedCP(rank=3, max_iter=5).fit(X, mask=mask),
        "wtucker": WeightedTucker(ranks=[2, 2, 3, 3], max_iter=5).fit(X, mask=mask),
        "kcta": KCTA(n_clusters=2, k=1, ranks=2, max_iter=2, tucker_iter=2).fit(X),  # any other model: the SVD of its tensor
    }


@pytest.mark.parametrize("name", ["pca", "cp", "tucker", "em-pca", "wcp", "wtucker", "kcta"])
def test_terms_are_the_models_reconstruction(name: str) -> None:
    model = _fitted()[name]
    want = np.asarray(model.decompress(), np.float64)  # type: ignore[attr-defined]
    terms = d.model_terms(model)
    scale = np.abs(want).max()
    assert np.abs(terms.tensor() - want).max() < 1e-5 * scale
    # compressed to the model's own rank it is still the model; to fewer terms the
    # reported error is the error left
    small, err = d.compress(terms, 64)
    assert np.abs(small.tensor() - want).max() < 1e-5 * scale and err < 1e-5
    np.testing.assert_allclose(small.B.T @ small.B, np.eye(small.K), atol=1e-9)
    two, err2 = d.compress(terms, 2)
    assert two.K == 2
    got = np.linalg.norm(two.tensor() - want) / np.linalg.norm(want)
    assert abs(got - err2) < 1e-6 * max(err2, 1.0)


def test_model_specific_terms_are_small() -> None:
    """The factor forms, not the SVD fallback: K = 3 (R + 1), R, R_v R_l."""
    f = _fitted()
    assert d.model_terms(f["pca"]).K == 3 * 5
    assert d.model_terms(f["cp"]).K == 5
    assert d.model_terms(f["tucker"]).K == 9


def test_package_arrays_and_round_trip() -> None:
    T, V, L = 30, 4, 5
    wo, wi = curved_capture(T, V, L, seed=5)
    X = low_rank_tucker((V, L, T, 3), (2, 2, 3, 3), seed=6) + 1.0
    m = d.interpolate(Tucker(ranks=[2, 2, 3, 3]).fit(X), wo, wi, np.ones((V, L, T)),
                      sweeps=1)
    arrays = m.to_arrays()
    assert set(arrays) == set(d.PACKAGE_SCHEMA)
    K = m.K
    sym = {"T": T, "K": K, **{f"K_{ax.name}": ax.knots for ax in m.axes}}
    for name, spec in d.PACKAGE_SCHEMA.items():
        assert list(arrays[name].shape) == [sym.get(s, s) for s in spec.shape], name
        assert arrays[name].dtype == np.float32
    meta = m.meta()
    assert set(meta) == set(d.META_KEYS)
    header, back = read_package(package_bytes(
        model="tucker", arrays=arrays, meta=jsonable({"directional": meta})))
    again = d.DirectionalMaterial.from_arrays(back, header["meta"]["directional"])
    rng = np.random.default_rng(7)
    wa, wb = _unit(np.abs(rng.normal(size=(50, 3)))), _unit(np.abs(rng.normal(size=(50, 3))))
    tex = rng.integers(0, T, 50)
    np.testing.assert_allclose(again.predict(tex, wa, wb), m.predict(tex, wa, wb), rtol=1e-6,
                               atol=1e-7 * np.abs(m.predict(tex, wa, wb)).max())
    # the documented formula: trilinear in the warped coordinates, cos θi outside
    th, td, pd, ci = half_difference(wa, wb, False)
    idx, w = d.trilinear(m.axes, (th, td, pd))
    F = np.einsum("nj,knj->nk", w, m.table.reshape(K, -1)[:, idx])
    np.testing.assert_allclose(ci[:, None] * np.einsum("nk,nkc->nc", F, m.coefficients[tex]),
                               m.predict(tex, wa, wb), rtol=1e-9, atol=1e-12)
    assert split_model_arrays(arrays)[0].keys() == arrays.keys()


def test_documented_schema_is_the_declared_one() -> None:
    """docs/material-format.md's directional tables list what the code declares."""
    from tests.unit.test_material_format import _table

    doc = {r[0].strip("`"): (r[1], r[2]) for r in _table("schema:directional")}
    assert set(doc) == set(d.PACKAGE_SCHEMA)
    for name, spec in d.PACKAGE_SCHEMA.items():
        assert doc[name][0] == "(" + ", ".join(map(str, spec.shape)) + ")", name
        assert doc[name][1] == spec.dtype, name
    assert [r[0].strip("`") for r in _table("meta:directional")] == list(d.META_KEYS)


def test_pca_terms_compress_as_their_explicit_form() -> None:
    """A PCA's terms are held as its scores (``ChannelTerms``: ``C`` diagonal in the
    channel, never formed); compressing them gives what compressing the explicit ``C``
    gives, to 1e-9 of the largest value (the same products in another order)."""
    model = _fitted()["em-pca"]
    terms = d.model_terms(model)
    assert isinstance(terms, d.ChannelTerms)
    explicit = d.Terms(terms.B, terms.C, terms.shape)
    np.testing.assert_allclose(terms.gram(), explicit.gram(), rtol=0,
                               atol=1e-9 * np.abs(explicit.gram()).max())
    for k in (2, 4, 64):
        got, err = d.compress(terms, k)
        want, err_want = d.compress(explicit, k)
        assert got.K == want.K and err == pytest.approx(err_want, rel=1e-9, abs=1e-12)
        scale = np.abs(want.tensor()).max()
        np.testing.assert_allclose(got.tensor(), want.tensor(), rtol=0, atol=1e-9 * scale)
