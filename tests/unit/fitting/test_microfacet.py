"""The per-texel microfacet base (``fitting.microfacet``).

Ground truths come from outside the model's own code: the GGX lobe of
``acquisition.synthetic.evaluate_brdf`` (its own D, Smith G2 and Schlick
Fresnel) with per-texel parameters, the renderer's ``plastic`` and ``matte``
materials, and its anisotropic ``brushed_metal`` (outside the model family).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.optimize import nnls

from acquisition.synthetic import MATERIALS, evaluate_brdf
from fitting import metrics
from fitting.microfacet import Microfacet, nnls3
from fitting.samples import COLUMNS, Samples

F64 = NDArray[np.float64]
MAT = {m["name"]: m for m in MATERIALS}


def hemisphere(rng: np.random.Generator, n: int, min_z: float = 0.08) -> F64:
    z = min_z + (1 - min_z) * rng.random(n)
    phi = 2 * np.pi * rng.random(n)
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def directions(rng: np.random.Generator, n: int, specular: float = 0.5) -> tuple[F64, F64]:
    """Light and camera directions; a share ``specular`` near the mirror direction."""
    wi = hemisphere(rng, n)
    wo = hemisphere(rng, n)
    near = rng.random(n) < specular
    mirror = wi * np.array([-1.0, -1.0, 1.0]) + 0.25 * rng.standard_normal((n, 3))
    mirror[:, 2] = np.abs(mirror[:, 2]) + 0.05
    mirror /= np.linalg.norm(mirror, axis=1, keepdims=True)
    wo[near] = mirror[near]
    return wi, wo


def lobe_unit_fresnel(wi: F64, wo: F64, alpha: F64) -> F64:
    """D·G2/(4 cos θi cos θo) by the renderer's GGX (albedo 0, F0 = 1): one α per pair."""
    out = np.empty(wi.shape[0])
    for a in np.unique(alpha):
        sel = alpha == a
        mat = [{"name": "x", "kind": "ggx", "kd": 0.0, "alpha_x": a, "alpha_y": a, "f0": [1.0] * 3}]
        out[sel] = evaluate_brdf(
            np.zeros((sel.sum(), 3)), np.ones((sel.sum(), 1)), wi[sel], wo[sel], mat
        )[:, 0]
    return out


def schlick_weight(wi: F64, wo: F64) -> F64:
    h = wi + wo
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    return np.asarray((1.0 - np.clip((wi * h).sum(1), 0.0, 1.0)) ** 5)


class Truth:
    """Per-texel (a, F0, F90, r) on 8 roughness levels; BRDF by the renderer's GGX."""

    def __init__(self, rng: np.random.Generator, n_texels: int) -> None:
        levels = np.array([0.12, 0.18, 0.25, 0.33, 0.42, 0.5, 0.6, 0.75])
        self.roughness = levels[rng.integers(0, levels.size, n_texels)]
        self.diffuse = rng.uniform(0.05, 0.8, (n_texels, 3))
        self.specular = rng.uniform(0.03, 0.9, (n_texels, 3))
        self.edge = rng.uniform(0.85, 1.0, (n_texels, 3))

    def brdf(self, texel: NDArray[np.int64], wi: F64, wo: F64) -> F64:
        spec = lobe_unit_fresnel(wi, wo, self.roughness[texel] ** 2)[:, None]
        s = schlick_weight(wi, wo)[:, None]
        fres = self.specular[texel] * (1 - s) + self.edge[texel] * s
        return np.asarray(self.diffuse[texel] / math.pi + spec * fres)


def capture(
    rng: np.random.Generator, brdf: Any, n_texels: int, per_texel: int, noise: float = 0.01
) -> tuple[Samples, F64]:
    """Samples sorted by texel, multiplicative noise; also the clean values."""
    texel = np.repeat(np.arange(n_texels), per_texel)
    wi, wo = directions(rng, texel.size)
    clean = brdf(texel, wi, wo) * wi[:, 2:3]
    noisy = clean * (1.0 + noise * rng.standard_normal(clean.shape))
    return Samples.from_arrays(texel, wi, wo, noisy), clean


def rel_rms(a: F64, b: F64) -> float:
    return float(np.sqrt(((a - b) ** 2).sum() / (b**2).sum()))


# ============================================================================ NNLS


def test_nnls3_is_exact_against_scipy() -> None:
    rng = np.random.default_rng(0)
    t = 300
    X = rng.standard_normal((t, 8, 3)) * rng.uniform(0.01, 3.0, (t, 1, 3))
    X[:50, :, 2] = X[:50, :, 1] * 2.0  # exactly rank deficient
    X[50:80, :, 0] = 0.0  # a basis that is identically 0
    y = rng.standard_normal((t, 8, 3)) + X @ rng.uniform(-1, 1, (t, 3, 3))
    AtA = np.einsum("tni,tnj->tij", X, X)
    A = AtA[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    b = np.einsum("tni,tnk->tik", X, y)
    const = (y**2).sum(1)
    theta, obj = nnls3(A, b, const)
    assert np.all(theta >= 0)
    for i in range(t):
        for k in range(3):
            ref, res = nnls(X[i], y[i, :, k])
            assert obj[i, k] == pytest.approx(res**2, rel=1e-7, abs=1e-9)
            got = ((X[i] @ theta[i, :, k] - y[i, :, k]) ** 2).sum()
            assert got == pytest.approx(res**2, rel=1e-7, abs=1e-9)


# ============================================================================ recovery


@pytest.fixture(scope="module")
def recovery() -> dict[str, Any]:
    rng = np.random.default_rng(1)
    truth = Truth(rng, 300)
    train, _ = capture(rng, truth.brdf, 300, 80, noise=0.01)
    model = Microfacet().fit(train, 300)
    return {"truth": truth, "train": train, "model": model, "rng": rng}


def test_recovers_parameters_from_the_renderers_ggx(recovery: dict[str, Any]) -> None:
    truth, model = recovery["truth"], recovery["model"]
    r_err = np.abs(model.roughness_ - truth.roughness) / truth.roughness
    assert np.median(r_err) < 0.005 and np.percentile(r_err, 95) < 0.02
    # medians at 1 % noise; the 95th percentiles are texels with a faint diffuse
    # under a strong lobe, and F90, which only grazing θd sees
    tols = (("diffuse", 0.015, 0.10), ("specular", 0.015, 0.06), ("edge", 0.03, 0.2))
    for name, tol50, tol95 in tols:
        est = getattr(model, f"{name}_")
        ref = getattr(truth, name)
        err = np.abs(est - ref) / ref
        assert np.median(err) < tol50, name
        assert np.percentile(err, 95) < tol95, name
    assert np.allclose(model.alpha_, model.roughness_**2)


def test_predicts_held_out_directions(recovery: dict[str, Any]) -> None:
    truth, model = recovery["truth"], recovery["model"]
    rng = np.random.default_rng(2)
    texel = np.repeat(np.arange(300), 20)
    wi, wo = directions(rng, texel.size)
    ref = truth.brdf(texel, wi, wo)
    pred = model.predict_brdf(texel, wi, wo)
    rel = np.linalg.norm(pred - ref, axis=1) / np.linalg.norm(ref, axis=1)
    assert np.median(rel) < 0.01 and np.percentile(rel, 95) < 0.05
    # the RMS is dominated by grazing mirror pairs (ρ ~ 1000, θd ~ 80°: F90)
    assert rel_rms(model.predict(texel, wi, wo), ref * wi[:, 2:3]) < 0.08


def test_refinement_beats_the_grid(recovery: dict[str, Any]) -> None:
    train = recovery["train"]
    coarse = Microfacet(refine=False, roughness_grid=12).fit(train, 300)
    fine = Microfacet(roughness_grid=12).fit(train, 300)
    assert fine.n_iter_ > 0
    assert fine.history_[-1]["ser"] < 0.5 * coarse.history_[-1]["ser"]
    r_err = np.abs(fine.roughness_ - recovery["truth"].roughness) / recovery["truth"].roughness
    assert np.median(r_err) < 0.01


def test_edge_weight_keeps_f90_physical_where_grazing_is_rare() -> None:
    rng = np.random.default_rng(9)
    truth = Truth(rng, 300)
    train, _ = capture(rng, truth.brdf, 300, 15, noise=0.01)
    free = Microfacet(max_reflectance=None).fit(train, 300)
    held = Microfacet(edge_weight=1.0).fit(train, 300)
    boxed = Microfacet().fit(train, 300)  # the default box: F90 ≤ 1
    assert boxed.edge_.max() <= 1.0 + 1e-12 and boxed.specular_.max() <= 1.0 + 1e-12
    err_free = np.abs(free.edge_ - truth.edge) / truth.edge
    err_held = np.abs(held.edge_ - truth.edge) / truth.edge
    assert err_free.max() > 1.0  # F90 seen by a few grazing samples only
    assert err_held.max() < 0.3 and np.percentile(err_held, 95) < 0.2
    assert held.get_params()["edge_weight"] == 1.0


# ============================================================================ the renderer's materials


def renderer_scene(rng: np.random.Generator, n_texels: int, names: tuple[str, ...]) -> Any:
    albedo = rng.uniform(0.1, 0.9, (n_texels, 3))
    label = rng.integers(0, len(names), n_texels)
    index = [next(i for i, m in enumerate(MATERIALS) if m["name"] == n) for n in names]
    weights = np.zeros((n_texels, len(MATERIALS)))
    weights[np.arange(n_texels), np.asarray(index)[label]] = 1.0

    def brdf(texel: NDArray[np.int64], wi: F64, wo: F64) -> F64:
        return evaluate_brdf(albedo[texel], weights[texel], wi, wo)

    return brdf, label, albedo


def test_renderer_plastic_and_matte_at_held_out_directions() -> None:
    rng = np.random.default_rng(3)
    t = 200
    brdf, label, albedo = renderer_scene(rng, t, ("matte", "plastic"))
    train, _ = capture(rng, brdf, t, 60, noise=0.01)
    model = Microfacet().fit(train, t)
    texel = np.repeat(np.arange(t), 30)
    wi, wo = directions(rng, texel.size)
    ref = brdf(texel, wi, wo)
    pred = model.predict_brdf(texel, wi, wo)
    assert rel_rms(pred, ref) < 0.02
    assert rel_rms(model.predict(texel, wi, wo), ref * wi[:, 2:3]) < 0.02
    rel = np.linalg.norm(pred - ref, axis=1) / np.linalg.norm(ref, axis=1)
    assert np.median(rel) < 0.005 and np.percentile(rel, 99) < 0.03
    plastic = label == 1
    kd = MAT["plastic"]["kd"]
    assert np.allclose(model.roughness_[plastic], math.sqrt(MAT["plastic"]["alpha_x"]), rtol=0.03)
    # F0 within 10 % (+0.004) on all but a few texels, whose F90 noise the box (F90 ≤ 1)
    # clips and whose F0 then takes up the rest
    f0_ok = np.isclose(model.specular_[plastic], MAT["plastic"]["f0"][0], rtol=0.1, atol=0.004)
    assert f0_ok.all(axis=1).mean() > 0.97
    assert np.median(np.abs(model.specular_[plastic] - 0.04)) < 0.002
    ratio = model.diffuse_[plastic] / (kd * albedo[plastic])
    assert np.median(np.abs(ratio - 1)) < 0.01 and np.abs(ratio - 1).max() < 0.1
    assert np.allclose(model.diffuse_[~plastic], albedo[~plastic], rtol=0.02)
    # matte: the lobe selection leaves no lobe (a noise-fitted spike otherwise)
    assert np.array_equal(model.lobeless_, ~plastic)
    assert np.all(model.specular_[~plastic] == 0) and np.all(model.edge_[~plastic] == 0)
    lobe_max = model.predict_brdf(
        np.flatnonzero(~plastic),
        np.tile([0.0, 0.0, 1.0], ((~plastic).sum(), 1)),
        np.tile([0.0, 0.0, 1.0], ((~plastic).sum(), 1)),
    )
    assert np.allclose(lobe_max, albedo[~plastic] / math.pi, rtol=0.05)


def test_residual_ssf_lowers_the_error_on_brushed_metal() -> None:
    rng = np.random.default_rng(4)
    t = 64
    brdf, _, _ = renderer_scene(rng, t, ("brushed_metal", "plastic"))
    train, _ = capture(rng, brdf, t, 200, noise=0.01)
    base = Microfacet().fit(train, t)
    params = {"anisotropic": True, "knots": [12, 6, 6, 12], "max_iter": 8}
    both = Microfacet(residual_components=2, residual_params=params).fit(train, t)
    # the base of the residual variant is the same fit
    np.testing.assert_array_equal(both.roughness_, base.roughness_)
    e_base = base.history_[-1]["ser"]
    e_both = both.history_[-1]["ser"]
    assert both.history_[-1]["stage"] == "residual"
    assert e_both < 0.5 * e_base
    pred = both.predict(train.texel, train.wi, train.wo)
    err = ((pred - train.value) ** 2).sum() / (train.value.astype(np.float64) ** 2).sum()
    assert err < 0.6 * e_base


def mitsuba_principled(params: dict[str, Any]) -> Any:
    """``value(texel, wi, wo)`` of Mitsuba's own ``principled`` BSDF (``bsdf.eval``), as ρ."""
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    bsdf = mi.load_dict({"type": "principled", **params})
    ctx = mi.BSDFContext()

    def brdf(texel: NDArray[np.int64], wi: F64, wo: F64) -> F64:
        # Mitsuba: si.wi towards the camera, eval's wo towards the light; returns ρ·cos
        si = mi.SurfaceInteraction3f()
        si.sh_frame = mi.Frame3f(mi.Vector3f(0.0, 0.0, 1.0))
        out = np.empty((wi.shape[0], 3))
        for n in range(wi.shape[0]):
            si.wi = mi.Vector3f(*wo[n])
            v = bsdf.eval(ctx, si, mi.Vector3f(*wi[n]))
            out[n] = [v[0], v[1], v[2]]
        return out / np.maximum(wi[:, 2:3], 1e-12)

    return brdf


def test_mitsuba_principled_gold_is_recovered() -> None:
    """An independent renderer's metal: F0 = base colour, Mitsuba's α = roughness²."""
    gold = [1.0, 0.78, 0.34]
    brdf = mitsuba_principled(
        {"base_color": {"type": "rgb", "value": gold}, "metallic": 1.0, "roughness": 0.3}
    )
    rng = np.random.default_rng(11)
    t = 10
    train, _ = capture(rng, brdf, t, 100, noise=0.01)
    model = Microfacet().fit(train, t)
    np.testing.assert_allclose(model.roughness_, 0.3, rtol=0.02)
    np.testing.assert_allclose(model.specular_, np.tile(gold, (t, 1)), rtol=0.05)
    assert np.all(model.diffuse_ < 0.05)  # vs F0 0.34–1: the noise has to go somewhere
    texel = np.repeat(np.arange(t), 30)
    wi, wo = directions(rng, texel.size)
    ref = brdf(texel, wi, wo)
    pred = model.predict_brdf(texel, wi, wo)
    rel = np.linalg.norm(pred - ref, axis=1) / np.linalg.norm(ref, axis=1)
    assert np.median(rel) < 0.02
    assert rel_rms(pred * wi[:, 2:3], ref * wi[:, 2:3]) < 0.04


# ============================================================================ properties


@pytest.fixture(scope="module")
def sparse() -> dict[str, Any]:
    """Renderer materials; texels 0–9 with 0–3 samples; a residual variant too."""
    rng = np.random.default_rng(5)
    t = 120
    brdf, label, albedo = renderer_scene(rng, t, ("matte", "plastic"))
    train, _ = capture(rng, brdf, t, 40, noise=0.01)
    keep = np.ones(len(train), dtype=bool)
    for tex in range(10):
        rows = np.flatnonzero(train.texel == tex)
        keep[rows[tex % 4 :]] = False
    train = train.take(keep)
    model = Microfacet(residual_components=1, residual_params={"max_iter": 3}).fit(train, t)
    base = Microfacet().fit(train, t)
    return {"train": train, "model": model, "base": base, "label": label, "n_texels": t}


def test_few_sample_texels_borrow_plausible_parameters(sparse: dict[str, Any]) -> None:
    base = sparse["base"]
    few = np.arange(10)
    assert base.borrowed_[few].all()
    assert base.borrowed_.sum() <= 12
    for arr in (base.diffuse_, base.specular_, base.edge_, base.roughness_):
        assert np.all(np.isfinite(arr))
    lo, hi = base.roughness_[10:].min(), base.roughness_[10:].max()
    assert np.all((base.roughness_[few] >= lo * 0.9) & (base.roughness_[few] <= hi * 1.1))
    # 1–3 samples against a prior worth one: physically plausible, not exact
    assert np.all(base.diffuse_[few] <= 1.0) and np.all(base.specular_[few] <= 1.0)
    assert np.all(base.edge_[few] <= 1.5 * base.edge_[10:].max(axis=0))
    # texels without samples (0, 4, 8) take the prior: the median of real texels
    empty = np.array([0, 4, 8])
    for arr in (base.diffuse_, base.specular_, base.edge_, base.roughness_):
        assert np.all(arr[empty] == arr[0])
    assert np.all((base.diffuse_[0] > 0.2) & (base.diffuse_[0] < 0.8))


def test_borrowing_texels_take_their_look_alikes_parameters() -> None:
    """Red matte and blue plastic regions: 2-sample texels borrow from their own kind."""
    rng = np.random.default_rng(8)
    t = 160
    plastic = np.arange(t) % 2 == 1
    tint = rng.uniform(0.8, 1.2, (t, 1))
    albedo = np.where(plastic[:, None], [0.1, 0.2, 0.7], [0.7, 0.25, 0.1]) * tint
    weights = np.zeros((t, len(MATERIALS)))
    weights[np.arange(t), np.where(plastic, 1, 0)] = 1.0

    def brdf(texel: NDArray[np.int64], wi: F64, wo: F64) -> F64:
        return evaluate_brdf(albedo[texel], weights[texel], wi, wo)

    train, _ = capture(rng, brdf, t, 40, noise=0.01)
    few = np.arange(16)
    keep = ~np.isin(train.texel, few) | (np.arange(len(train)) % 40 < 2)
    model = Microfacet().fit(train.take(keep), t)
    assert model.borrowed_[few].all() and not model.borrowed_[16:].any()
    r_plastic = math.sqrt(MAT["plastic"]["alpha_x"])
    fp, fm = few[plastic[few]], few[~plastic[few]]
    # the prior is worth one sample against their two: near, not at, the look-alikes
    np.testing.assert_allclose(model.roughness_[fp], r_plastic, rtol=0.12)
    np.testing.assert_allclose(model.specular_[fp], 0.04, atol=0.01)
    assert np.all(model.specular_[fm] < 0.01) and np.all(model.edge_[fm] < 0.05)
    np.testing.assert_allclose(model.diffuse_[fm], albedo[fm], rtol=0.1)


def test_predict_brdf_is_non_negative_everywhere(sparse: dict[str, Any]) -> None:
    rng = np.random.default_rng(6)
    n = 20000
    texel = rng.integers(0, sparse["n_texels"], n)
    wi = rng.standard_normal((n, 3))
    wo = rng.standard_normal((n, 3))
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    for model in (sparse["model"], sparse["base"]):
        rho = model.predict_brdf(texel, wi, wo)
        assert rho.shape == (n, 3) and rho.dtype == np.float64
        assert np.all(rho >= 0) and np.all(np.isfinite(rho))
        v = model.predict(texel, wi, wo)
        assert v.shape == (n, 3) and np.all(v >= 0)
        below = (wi[:, 2] <= 0) | (wo[:, 2] <= 0)
        assert np.all(rho[below] == 0)


def test_round_trip_and_determinism(sparse: dict[str, Any]) -> None:
    rng = np.random.default_rng(7)
    texel = rng.integers(0, sparse["n_texels"], 500)
    wi, wo = directions(rng, 500)
    for model in (sparse["model"], sparse["base"]):
        arrays = model.to_arrays()
        assert arrays["meta"]["format"] == "matacq.microfacet"
        back = Microfacet.from_arrays(arrays)
        np.testing.assert_array_equal(back.predict(texel, wi, wo), model.predict(texel, wi, wo))
        np.testing.assert_array_equal(
            back.predict_brdf(texel, wi, wo), model.predict_brdf(texel, wi, wo)
        )
        assert back.get_params() == model.get_params()
        assert back.nbytes == model.nbytes > 0
    assert sparse["model"].nbytes > sparse["base"].nbytes
    again = Microfacet(residual_components=1, residual_params={"max_iter": 3}).fit(
        sparse["train"], sparse["n_texels"]
    )
    for name in ("diffuse_", "specular_", "edge_", "roughness_"):
        np.testing.assert_array_equal(getattr(again, name), getattr(sparse["model"], name))
    np.testing.assert_array_equal(
        again.predict(texel, wi, wo), sparse["model"].predict(texel, wi, wo)
    )


def test_zero_weights_are_ignored_and_order_does_not_matter(sparse: dict[str, Any]) -> None:
    train, t, base = sparse["train"], sparse["n_texels"], sparse["base"]
    rng = np.random.default_rng(10)
    n = 500
    junk = Samples.from_arrays(
        rng.integers(0, t, n), *directions(rng, n), rng.uniform(0, 50, (n, 3)), np.zeros(n)
    )
    cat = {c: np.concatenate([getattr(train, c), getattr(junk, c)]) for c in COLUMNS}
    both = Samples.from_arrays(**cat)
    both.value[len(train)] = np.nan  # a masked sample may hold anything
    shuffled = both.take(rng.permutation(len(both)))
    model = Microfacet().fit(shuffled, t)
    for name in ("diffuse_", "specular_", "edge_", "roughness_"):
        np.testing.assert_allclose(getattr(model, name), getattr(base, name), rtol=1e-6, atol=1e-9)


def test_callback_reports_every_stage_and_can_stop(sparse: dict[str, Any]) -> None:
    train, t = sparse["train"], sparse["n_texels"]
    held = train.take(np.arange(0, len(train), 7))
    seen: list[tuple[int, dict[str, Any]]] = []
    model = Microfacet(
        roughness_grid=10, residual_components=1, residual_params={"max_iter": 2}
    ).fit(train, t, callback=lambda i, info: seen.append((i, info)), eval_set=held)
    stages = [info["stage"] for _, info in seen]
    assert stages[:10] == ["grid"] * 10
    assert {"grid-prior", "refine", "base", "residual"} <= set(stages)
    assert [i for i, _ in seen] == list(range(1, len(seen) + 1))
    for _, info in seen:
        assert {"ser", "rms", "eval_ser", "eval_rms", "seconds"} <= set(info)
    assert len(model.history_) == len(seen)
    grid = [info["ser"] for _, info in seen if info["stage"] == "grid"]
    assert all(b <= a + 1e-15 for a, b in zip(grid, grid[1:], strict=False))
    stopped = Microfacet(roughness_grid=10).fit(train, t, callback=lambda i, info: i >= 3)
    assert stopped.stopped_ and stopped.n_iter_ == 0
    assert np.all(np.isfinite(stopped.roughness_))


def test_a_stop_during_the_refinement_keeps_the_final_stages(sparse: dict[str, Any]) -> None:
    """A caller's stop at the first α refinement step (a job's early stopping) ends the
    search, not the fit's last stages: the material is the one a fit limited to that one
    step makes, with its lobe test and widening applied."""
    train, t = sparse["train"], sparse["n_texels"]

    def first_refine(_: int, info: dict[str, Any]) -> bool:
        return bool(info["stage"] == "refine")

    stopped = Microfacet().fit(train, t, callback=first_refine)
    one = Microfacet(max_iter=1).fit(train, t)
    assert stopped.stopped_ and stopped.n_iter_ == 1
    np.testing.assert_array_equal(stopped.lobeless_, one.lobeless_)
    np.testing.assert_array_equal(stopped.widened_, one.widened_)
    rng = np.random.default_rng(0)
    wi, wo = directions(rng, 500)
    texel = rng.integers(0, t, 500)
    np.testing.assert_array_equal(stopped.predict(texel, wi, wo), one.predict(texel, wi, wo))


def test_rejects_bad_input(sparse: dict[str, Any]) -> None:
    train = sparse["train"]
    with pytest.raises(ValueError, match="out of range"):
        Microfacet().fit(train, 5)
    with pytest.raises(ValueError, match="roughness_range"):
        Microfacet(roughness_range=(0.5, 0.1)).fit(train, sparse["n_texels"])
    with pytest.raises(ValueError, match="out of range"):
        sparse["base"].predict([10_000], [[0, 0, 1]], [[0, 0, 1]])
    with pytest.raises(RuntimeError, match="not fitted"):
        Microfacet().predict([0], [[0, 0, 1]], [[0, 0, 1]])
    with pytest.raises(ValueError, match="lengths differ"):
        sparse["base"].predict([0, 1], [[0, 0, 1]], [[0, 0, 1]])


def test_snapshots_are_the_iterates_the_callback_judged(sparse: dict[str, Any]) -> None:
    """``info["snapshot"]`` rebuilds (``from_arrays``) the very state whose held-out error
    the callback was given, in the refinement and the residual sweeps; a grid value's
    state is not an iterate and has none."""
    train, t = sparse["train"], sparse["n_texels"]
    held = train.take(np.arange(0, len(train), 7))
    seen: list[tuple[str, float, dict[str, Any] | None]] = []

    def callback(_: int, info: dict[str, Any]) -> bool:
        snap = info["snapshot"]() if "snapshot" in info else None
        seen.append((info["stage"], float(info["eval_ser"]), snap))
        return False

    Microfacet(roughness_grid=6, residual_components=1, residual_params={"max_iter": 2}
               ).fit(train, t, callback=callback, eval_set=held)
    assert all(snap is None for stage, _, snap in seen if stage.startswith("grid"))
    kept = [(stage, err, snap) for stage, err, snap in seen if snap is not None]
    assert {"refine", "base", "residual"} <= {stage for stage, _, _ in kept}
    for stage, err, snap in kept:
        model = Microfacet.from_arrays(snap)
        pred = model.predict(held.texel, held.wi, held.wo)
        got = metrics.ser(pred, held.value, held.weight[:, None])
        if stage == "residual":  # the residual's eval_ser is rescaled from its own power
            assert got == pytest.approx(err, rel=1e-6), stage
        else:
            assert got == pytest.approx(err, rel=1e-9), stage


# ============================================================================ normals


def tilted(brdf: Any, normal: F64) -> Any:
    """``brdf`` of a surface whose true normal is ``normal[texel]`` (unit, in the samples'
    local frame): the directions are taken into a frame around the true normal (built by
    Rodrigues' rotation here, not the model's own construction); 0 below its horizon."""
    z = np.array([0.0, 0.0, 1.0])
    rot = np.empty((normal.shape[0], 3, 3))
    for t, n in enumerate(normal):
        v, c = np.cross(n, z), float(n @ z)
        s = float(np.linalg.norm(v))
        k = v / s if s > 1e-12 else z
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rot[t] = np.eye(3) + s * K + (1 - c) * K @ K  # takes n to +z

    def value(texel: NDArray[np.int64], wi: F64, wo: F64) -> F64:
        gi = np.einsum("nij,nj->ni", rot[texel], wi)
        go = np.einsum("nij,nj->ni", rot[texel], wo)
        out = np.zeros((wi.shape[0], 3))
        up = (gi[:, 2] > 1e-6) & (go[:, 2] > 1e-6)
        out[up] = brdf(texel[up], gi[up], go[up]) * (gi[up, 2:3] / np.maximum(wi[up, 2:3], 1e-12))
        return out  # so that value · wi_z = ρ(true frame) · cos θi(true)

    return value


def random_tilts(rng: np.random.Generator, n: int, max_deg: float) -> F64:
    tilt = np.radians(rng.uniform(0.0, max_deg, n))
    phi = rng.uniform(0.0, 2 * np.pi, n)
    return np.stack([np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi), np.cos(tilt)], 1)


def angle_deg(a: F64, b: F64) -> F64:
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.asarray(np.degrees(np.arccos(np.clip((a * b).sum(1), -1.0, 1.0))))


@pytest.fixture(scope="module")
def tilted_gold() -> dict[str, Any]:
    """Mitsuba's principled gold (its own ``bsdf.eval``) on texels whose true normals are
    up to 25° off the samples' frame, 60 samples each."""
    gold = mitsuba_principled(
        {"base_color": {"type": "rgb", "value": [1.0, 0.78, 0.34]}, "metallic": 1.0,
         "roughness": 0.3})
    rng = np.random.default_rng(21)
    t = 24
    normal = random_tilts(rng, t, 25.0)
    brdf = tilted(gold, normal)
    train, _ = capture(rng, brdf, t, 60, noise=0.01)
    texel = np.repeat(np.arange(t), 40)
    wi, wo = directions(rng, texel.size)
    flat = Microfacet().fit(train, t)
    refined = Microfacet(refine_normals=True).fit(train, t)
    return {"normal": normal, "brdf": brdf, "flat": flat, "refined": refined,
            "held": (texel, wi, wo), "train": train, "n_texels": t}


def test_normal_search_recovers_tilted_metal_normals(tilted_gold: dict[str, Any]) -> None:
    """The lobe of a metal tilted up to 25° is far from the registered normal: the search
    finds the true normal to within 4° (median within 1°; measured 0.46° median, 2.5° the
    worst of 24) and the held-out relative RMS falls by more than 2.5× against the lobe
    fitted in the given frame (measured 0.79 → 0.28)."""
    d = tilted_gold
    model = d["refined"]
    assert model.normal_ is not None
    err = angle_deg(model.normal_, d["normal"])
    assert np.median(err) < 1.0 and err.max() < 4.0, err
    texel, wi, wo = d["held"]
    ref = d["brdf"](texel, wi, wo) * wi[:, 2:3]
    got = model.predict(texel, wi, wo)
    before = d["flat"].predict(texel, wi, wo)
    assert rel_rms(got, ref) < rel_rms(before, ref) / 2.5
    assert np.median(np.abs(model.roughness_ - 0.3)) < 0.03


def test_normal_search_leaves_untilted_texels_alone() -> None:
    """Truth in the given frame (the renderer's plastic and matte): the BIC test keeps
    (nearly) every normal at +z, and the held-out error is within 2 % of the flat fit's."""
    rng = np.random.default_rng(3)
    t = 200
    brdf, _, _ = renderer_scene(rng, t, ("matte", "plastic"))
    train, _ = capture(rng, brdf, t, 60, noise=0.01)
    flat = Microfacet().fit(train, t)
    refined = Microfacet(refine_normals=True).fit(train, t)
    texel = np.repeat(np.arange(t), 30)
    wi, wo = directions(rng, texel.size)
    ref = brdf(texel, wi, wo) * wi[:, 2:3]
    e_flat = rel_rms(flat.predict(texel, wi, wo), ref)
    e_ref = rel_rms(refined.predict(texel, wi, wo), ref)
    assert e_ref < 1.02 * e_flat + 1e-4, (e_ref, e_flat)
    n = refined.normal_ if refined.normal_ is not None else np.tile([0.0, 0, 1], (t, 1))
    assert np.percentile(angle_deg(n, np.tile([0.0, 0, 1], (t, 1))), 90) < 3.0


def test_normals_round_trip_and_version(tilted_gold: dict[str, Any]) -> None:
    """A refined material stores its normals (format version 2) and predicts the same after
    ``from_arrays``; one without them is still written as version 1."""
    d = tilted_gold
    arrays = d["refined"].to_arrays()
    assert arrays["meta"]["version"] == 2 and arrays["normal"].shape == (d["n_texels"], 3)
    again = Microfacet.from_arrays(arrays)
    texel, wi, wo = d["held"]
    np.testing.assert_array_equal(again.predict(texel, wi, wo), d["refined"].predict(texel, wi, wo))
    plain = d["flat"].to_arrays()
    assert plain["meta"]["version"] == 1 and "normal" not in plain
    assert d["refined"].nbytes == d["flat"].nbytes + d["n_texels"] * 3 * 8


def test_normal_frames_are_orthonormal_and_identity_at_up() -> None:
    from fitting.microfacet import normal_frames

    rng = np.random.default_rng(0)
    n = np.concatenate([random_tilts(rng, 500, 89.0), [[0.0, 0, 1]], [[0.999, 0, 0.0447]]])
    f = normal_frames(n)
    np.testing.assert_allclose(np.einsum("tij,tkj->tik", f, f), np.broadcast_to(np.eye(3), f.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(f), 1.0, atol=1e-12)
    np.testing.assert_allclose(f[:, 2], n / np.linalg.norm(n, axis=1, keepdims=True), atol=1e-12)
    np.testing.assert_array_equal(f[-2], np.eye(3))


def test_residual_is_fitted_in_the_refined_frames(tilted_gold: dict[str, Any]) -> None:
    """With a residual SSF the refined material predicts as well as without it (the residual
    sees the directions in the same frames the lobe does)."""
    d = tilted_gold
    model = Microfacet(refine_normals=True, residual_components=1,
                       residual_params={"max_iter": 3}).fit(d["train"], d["n_texels"])
    texel, wi, wo = d["held"]
    ref = d["brdf"](texel, wi, wo) * wi[:, 2:3]
    assert rel_rms(model.predict(texel, wi, wo), ref) < 1.2 * rel_rms(
        d["refined"].predict(texel, wi, wo), ref) + 0.01


# ============================================================================ unseen peaks


def test_a_peak_no_sample_saw_is_not_made_up() -> None:
    """Mitsuba's principled metal (roughness 0.45, its own ``bsdf.eval``) sampled only where
    the half vector is more than 30° off the normal, 10 % noise: the lobe's peak is never
    seen. Keeping the best α, the fit predicts up to 3.8× the true peak (held-out relative
    RMS at mirror pairs 1.53, measured); the roughest lobe within the slack predicts it to
    within 2× (measured 1.06×, relative RMS 0.72) for a training loss at most 1.5× the
    best fit's (measured 1.33×: the slack is 16 σ̂² on texels of about 10 samples)."""
    brdf = mitsuba_principled(
        {"base_color": {"type": "rgb", "value": [0.6, 0.5, 0.4]}, "metallic": 1.0,
         "roughness": 0.45})
    rng = np.random.default_rng(2)
    t = 40
    texel = np.repeat(np.arange(t), 20)
    wi, wo = hemisphere(rng, texel.size, 0.3), hemisphere(rng, texel.size, 0.3)
    h = wi + wo
    keep = h[:, 2] / np.linalg.norm(h, axis=1) < np.cos(np.radians(30))
    texel, wi, wo = texel[keep], wi[keep], wo[keep]
    value = brdf(texel, wi, wo) * wi[:, 2:3]
    value = np.maximum(value * (1 + 0.1 * rng.standard_normal(value.shape)), 0)
    train = Samples.from_arrays(texel, wi, wo, value)
    ht = np.repeat(np.arange(t), 10)
    hwi = hemisphere(rng, ht.size, 0.5)
    hwo = hwi * [-1.0, -1.0, 1.0]  # the mirror direction: the lobe's peak
    ref = brdf(ht, hwi, hwo) * hwi[:, 2:3]
    best = Microfacet(roughness_slack=0.0).fit(train, t)
    model = Microfacet().fit(train, t)  # the default slack
    e_best = rel_rms(best.predict(ht, hwi, hwo), ref)
    e = rel_rms(model.predict(ht, hwi, hwo), ref)
    over = (model.predict(ht, hwi, hwo).max(1) / ref.max(1)).max()
    assert e_best > 1.0 and e < 0.6 * e_best, (e, e_best)
    assert over < 2.0
    assert model.widened_.any() and not best.widened_.any()

    def loss(m: Microfacet) -> float:
        return float(((m.predict(train.texel, train.wi, train.wo) - train.value) ** 2).sum())

    assert loss(model) < 1.5 * loss(best)
