"""The glTF GGX lobe fitted to a model's predictions (fitting/ggx_approx.py): it recovers a
GGX material with F90 = 1 (the family it can represent) to within stated tolerances, pins
F90 to 1 where the source has another, and reports how far a source outside the family is
(an SSF fitted to the truth) from any lobe, against the ground truth at unseen directions."""

from __future__ import annotations

import numpy as np

from fitting.ggx_approx import fit_ggx, fixed_pairs, hemisphere
from fitting.metrics import per_group_errors
from fitting.microfacet import Microfacet
from fitting.samples import Samples
from fitting.ssf import SSF

T = 120


def _truth(edge: float | np.ndarray = 1.0, seed: int = 0) -> Microfacet:
    rng = np.random.default_rng(seed)
    return Microfacet.from_arrays({
        "diffuse": rng.uniform(0.05, 0.8, (T, 3)), "specular": rng.uniform(0.02, 0.6, (T, 3)),
        "edge": np.broadcast_to(edge, (T, 3)).copy(), "roughness": rng.uniform(0.15, 0.9, T),
        "meta": {"format": "matacq.microfacet", "version": 1,
                 "params": Microfacet().get_params()}})


def test_hemisphere_and_pairs() -> None:
    d = hemisphere(50)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert d[:, 2].min() >= np.cos(np.radians(80)) - 1e-12 and d[:, 2].max() < 1.0
    tex, wi, wo = fixed_pairs(3, 4)
    assert tex.shape == (48,) and wi.shape == wo.shape == (48, 3)
    np.testing.assert_array_equal(np.bincount(tex), [16, 16, 16])


def test_recovers_a_ggx_material_with_f90_one() -> None:
    truth = _truth()
    tex, wi, wo = fixed_pairs(T, 10)
    lobe, err = fit_ggx(truth.predict, T, tex, wi, wo)
    assert err < 1e-4
    np.testing.assert_allclose(lobe.diffuse_, truth.diffuse_, atol=1e-3)
    np.testing.assert_allclose(lobe.specular_, truth.specular_, atol=1e-3)
    np.testing.assert_allclose(lobe.roughness_, truth.roughness_, atol=1e-3)
    np.testing.assert_allclose(lobe.edge_, 1.0, atol=1e-3)


def test_f90_is_pinned_to_one_and_the_error_is_reported() -> None:
    truth = _truth(edge=0.6)
    tex, wi, wo = fixed_pairs(T, 10)
    lobe, err = fit_ggx(truth.predict, T, tex, wi, wo)
    np.testing.assert_allclose(lobe.edge_, 1.0, atol=5e-3)  # glTF has no F90
    approx = lobe.predict(tex, wi, wo)
    ref = truth.predict(tex, wi, wo)
    assert abs(err - np.sqrt(np.mean((approx - ref) ** 2)) / np.sqrt(np.mean(ref**2))) < 1e-9
    assert 1e-4 < err < 0.1


def test_an_ssf_becomes_a_lobe_about_as_close_to_the_truth() -> None:
    truth = _truth(seed=1)
    rng = np.random.default_rng(2)
    n = 150
    tex = np.repeat(np.arange(T), n)

    def dirs(k: int) -> np.ndarray:
        w = rng.normal(size=(k, 3))
        w[:, 2] = np.abs(w[:, 2]) + 0.2
        return w / np.linalg.norm(w, axis=1, keepdims=True)

    wi, wo = dirs(T * n), dirs(T * n)
    ssf = SSF(components=3, knots=(12, 6, 6), max_iter=10).fit(
        Samples.from_arrays(tex, wi, wo, truth.predict(tex, wi, wo)), n_texels=T,
        backend="numpy")
    lobe, err = fit_ggx(ssf.predict, T, tex, wi, wo)
    # unseen directions: the lobe's error against the truth is the SSF's, give or take
    t2 = np.repeat(np.arange(T), 40)
    wi2, wo2 = dirs(T * 40), dirs(T * 40)
    ref = truth.predict(t2, wi2, wo2)
    ours = per_group_errors(lobe.predict(t2, wi2, wo2), ref, t2)["rel_rms_median"]
    theirs = per_group_errors(ssf.predict(t2, wi2, wo2), ref, t2)["rel_rms_median"]
    print(f"rel RMS vs truth at unseen directions: lobe {ours:.4f}, ssf {theirs:.4f}; "
          f"lobe vs ssf where fitted {err:.4f}")
    # measured: lobe 0.150, SSF 0.255 (a 3-component SSF on 150 pairs per texel; the lobe,
    # of the truth's own family, smooths its errors between the sampled directions)
    assert ours < theirs + 0.02
    assert 0 < err < 0.2
