"""docs/material-format.md states the package schemas (microfacet, ssf) that the fit job writes,
and its formulas are the models' predictions."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from acquisition.jsonable import jsonable
from fitting.microfacet import Microfacet
from fitting.ssf import SSF, make_axes
from fitting.ssf.schema import META_KEYS, package_schema
from storage.package import package_bytes, read_package, split_model_arrays

DOC = Path(__file__).resolve().parents[2] / "docs" / "material-format.md"
DTYPES = {"float32": "<f4", "float16": "<f2", "int32": "<i4"}


def _table(name: str) -> list[list[str]]:
    """Rows (cells) of the table between ``<!-- name -->`` and ``<!-- /name -->``."""
    text = DOC.read_text()
    m = re.search(rf"<!-- {re.escape(name)} -->\n(.*?)<!-- /{re.escape(name)} -->", text, re.S)
    assert m, f"no {name} table in {DOC.name}"
    rows = [[c.strip() for c in line.strip().strip("|").split("|")]
            for line in m.group(1).strip().splitlines()]
    return rows[2:]  # header and rule


def _shape(text: str, t: int) -> list[int]:
    inner = text.strip("()").replace(" ", "")
    return [t if d == "T" else int(d) for d in inner.split(",") if d]


def _model(t: int) -> Microfacet:
    rng = np.random.default_rng(1)
    m = Microfacet()
    arrays: dict[str, Any] = {
        "diffuse": rng.uniform(0, 1, (t, 3)), "specular": rng.uniform(0, 0.2, (t, 3)),
        "edge": rng.uniform(0.8, 1, (t, 3)), "roughness": rng.uniform(0.1, 1, t),
        "meta": {"format": "matacq.microfacet", "version": 1, "params": m.get_params()}}
    return Microfacet.from_arrays(arrays)


def test_microfacet_arrays_match_the_documented_schema() -> None:
    t = 7
    arrays, meta = split_model_arrays(_model(t).to_arrays())
    doc = {r[0].strip("`"): (_shape(r[1], t), r[2]) for r in _table("schema:microfacet")}
    assert set(arrays) == set(doc)
    for name, a in arrays.items():
        assert list(a.shape) == doc[name][0], name
    # as the fit job's _publish writes it (float32 unless asked otherwise)
    header, _ = read_package(package_bytes(model="microfacet", arrays=arrays,
                                           meta=jsonable(meta)))
    assert header["format"] == "matacq.material" and header["model"] == "microfacet"
    for e in header["arrays"]:
        assert e["dtype"] == DTYPES[doc[e["name"]][1]], e["name"]
        assert e["offset"] % 16 == 0
    documented_meta = {r[0].strip("`") for r in _table("meta:microfacet")}
    assert set(header["meta"]) == {"meta"}
    assert set(header["meta"]["meta"]) == documented_meta
    assert header["meta"]["meta"]["n_texels"] == t


def test_microfacet_normal_array_is_documented() -> None:
    """A material with refined normals adds exactly the documented ``normal`` array and is
    written as version 2 (documented in the meta table)."""
    t = 6
    arrays = _model(t).to_arrays()
    arrays["normal"] = np.tile([0.1, 0.0, 0.995], (t, 1))
    arrays["meta"]["version"] = 2
    model = Microfacet.from_arrays(arrays)
    out, _ = split_model_arrays(model.to_arrays())
    plain = {r[0].strip("`") for r in _table("schema:microfacet")}
    extra = {r[0].strip("`"): (_shape(r[1], t), r[2]) for r in _table("schema:microfacet-normal")}
    assert set(out) == plain | set(extra)
    assert list(out["normal"].shape) == extra["normal"][0]
    assert model.to_arrays()["meta"]["version"] == 2


def test_documented_formula_is_predict_brdf() -> None:
    """The formula on the page, written out in numpy, is the model's predict_brdf."""
    m = _model(5)
    rng = np.random.default_rng(2)
    wi = rng.normal(size=(200, 3))
    wo = rng.normal(size=(200, 3))
    wi[:, 2] = np.abs(wi[:, 2])
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    tex = rng.integers(0, 5, 200)
    h = wi + wo
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    ci, co, ch = wi[:, 2], wo[:, 2], h[:, 2]
    a2 = (m.roughness_[tex] ** 2)[:, None] ** 2
    d = a2 / (np.pi * (ch[:, None] ** 2 * (a2 - 1) + 1) ** 2)

    def lam(c: Any) -> Any:
        tan2 = np.maximum(1 - c**2, 0) / np.maximum(c**2, 1e-30)
        return (np.sqrt(1 + a2 * tan2[:, None]) - 1) / 2

    g2 = 1 / (1 + lam(ci) + lam(co))
    s = ((1 - np.clip(np.sum(wi * h, axis=1), 0, 1)) ** 5)[:, None]
    rho = m.diffuse_[tex] / np.pi + d * g2 / (4 * ci * co)[:, None] * (
        m.specular_[tex] * (1 - s) + m.edge_[tex] * s)
    rho = np.where(((ci > 0) & (co > 0))[:, None], rho, 0.0)
    np.testing.assert_allclose(m.predict_brdf(tex, wi, wo), rho, rtol=1e-9, atol=1e-12)


def test_documented_refined_frame_is_the_models() -> None:
    """With ``normal``, the page's frame (x axis made orthogonal to n', y where |n'_x| > 0.9)
    applied by hand, then the plain formula, is the version-2 model's predict."""
    t = 5
    plain = _model(t)
    arrays = plain.to_arrays()
    n = np.array([[0.0, 0, 1], [0.3, 0.1, 0.95], [-0.2, 0.4, 0.9], [0.95, 0.0, 0.31],
                  [0.0, -0.5, 0.87]])
    arrays["normal"] = n / np.linalg.norm(n, axis=1, keepdims=True)
    arrays["meta"]["version"] = 2
    refined = Microfacet.from_arrays(arrays)
    rng = np.random.default_rng(4)
    wi, wo = rng.normal(size=(300, 3)), rng.normal(size=(300, 3))
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    tex = rng.integers(0, t, 300)
    nn = arrays["normal"][tex]
    axis = np.where((np.abs(nn[:, 0]) > 0.9)[:, None], [0.0, 1, 0], [1.0, 0, 0])
    tt = axis - np.sum(axis * nn, axis=1, keepdims=True) * nn
    tt /= np.linalg.norm(tt, axis=1, keepdims=True)
    bb = np.cross(nn, tt)

    def local(w: Any) -> Any:
        return np.stack([np.sum(tt * w, 1), np.sum(bb * w, 1), np.sum(nn * w, 1)], 1)

    np.testing.assert_allclose(refined.predict(tex, wi, wo),
                               plain.predict(tex, local(wi), local(wo)), rtol=1e-6, atol=1e-9)


# ------------------------------------------------------------------ ssf

def _ssf(t: int, anisotropic: bool = False, components: int = 3) -> SSF:
    """An SSF with random factors and coefficients (the format, not a fit, is under test)."""
    rng = np.random.default_rng(4)
    axes = make_axes((7, 5, 6, 8)[: 4 if anisotropic else 3], anisotropic)
    arrays: dict[str, Any] = {
        "coefficients": rng.uniform(0, 1, (t, components, 3)),
        "meta": {"format": "matacq.ssf", "version": 1,
                 "params": SSF(components=components, knots=tuple(a.knots for a in axes),
                               anisotropic=anisotropic).get_params(),
                 "axes": [{"name": a.name, "warp": a.warp, "range": [0.0, a.hi],
                           "knots": a.knots} for a in axes], "n_iter": 3, "converged": True}}
    for a in axes:
        arrays[f"factor_{a.name}"] = rng.uniform(0.2, 1.5, (components, a.knots))
    return SSF.from_arrays(arrays)


def _symbolic_shape(text: str) -> tuple[str | int, ...]:
    inner = text.strip("()").replace(" ", "")
    return tuple(int(d) if d.isdigit() else d for d in inner.split(",") if d)


@pytest.mark.parametrize("anisotropic", [False, True])
def test_ssf_arrays_match_the_declared_and_documented_schema(anisotropic: bool) -> None:
    t, c = 6, 3
    model = _ssf(t, anisotropic, c)
    schema = package_schema(anisotropic)
    doc = {r[0].strip("`"): (_symbolic_shape(r[1]), r[2]) for r in _table("schema:ssf")}
    if not anisotropic:
        doc = {k: v for k, v in doc.items() if not k.endswith("phi_h")}
    # the page and the declaration agree: names, shapes, dtypes
    assert {k: (s.shape, s.dtype) for k, s in schema.items()} == doc
    schema = package_schema(anisotropic, c)  # coefficients/<c> for c = 0 … C−1
    arrays, meta = split_model_arrays(model.to_arrays())
    assert list(arrays) == list(schema)  # the declared order is the written order
    assert list(schema)[:c] == [f"coefficients/{k}" for k in range(c)]
    sizes: dict[str | int, int] = {"T": t, "C": c}
    sizes.update({f"K_{a.name}": a.knots for a in model.axes_})
    for name, a in arrays.items():
        assert a.shape == tuple(sizes.get(d, d) for d in schema[name].shape), name
    header, back = read_package(package_bytes(model="ssf", arrays=arrays, meta=jsonable(meta)))
    assert header["model"] == "ssf" and set(header["meta"]) == {"meta"}
    for e in header["arrays"]:
        assert e["dtype"] == DTYPES[schema[e["name"]].dtype] and e["offset"] % 16 == 0
    m = header["meta"]["meta"]
    assert set(m) == set(META_KEYS) == {r[0].strip("`") for r in _table("meta:ssf")}
    assert m["n_texels"] == t and m["components"] == c
    assert [a["name"] for a in m["axes"]] == [a.name for a in model.axes_]
    # the knot positions in the package are the documented formulas
    for ax in m["axes"]:
        k, hi, j = ax["knots"], ax["range"][1], np.arange(ax["knots"])
        want = {"sqrt": hi * (j / (k - 1)) ** 2, "linear": hi * j / (k - 1),
                "periodic": hi * j / k}[ax["warp"]]
        np.testing.assert_allclose(back[f"knots_{ax['name']}"], want, rtol=1e-6, atol=1e-7)


def _documented_ssf_value(header: dict[str, Any], arrays: dict[str, Any], tex: Any, wi: Any,
                          wo: Any) -> Any:
    """The page's angles, factor lookup and sum, in numpy, from the package alone."""
    h = wi + wo
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    st = np.hypot(h[:, 0], h[:, 1])
    flat = st < 1e-6
    cp = np.where(flat, 1.0, h[:, 0] / np.where(flat, 1, st))
    sp = np.where(flat, 0.0, h[:, 1] / np.where(flat, 1, st))
    ang = {"theta_h": np.arccos(np.clip(h[:, 2], -1, 1)),
           "theta_d": np.arccos(np.clip(np.sum(wi * h, axis=1), -1, 1)),
           "phi_h": np.mod(np.arctan2(sp, cp), 2 * np.pi)}
    dx = h[:, 2] * (cp * wi[:, 0] + sp * wi[:, 1]) - st * wi[:, 2]
    dy = cp * wi[:, 1] - sp * wi[:, 0]
    ang["phi_d"] = np.mod(np.arctan2(dy, dx), np.pi)
    meta = header["meta"]["meta"]
    prod = np.ones((len(tex), meta["components"]))
    for ax in meta["axes"]:
        k, hi, a = ax["knots"], ax["range"][1], ang[ax["name"]]
        if ax["warp"] == "periodic":
            x = k * a / hi
        else:
            u = np.clip(a, 0, hi) / hi
            x = (k - 1) * (np.sqrt(u) if ax["warp"] == "sqrt" else u)
        lo = np.floor(x).astype(int)
        al = x - lo
        if ax["warp"] == "periodic":
            lo, hi_i = lo % k, (lo + 1) % k
        else:
            top = lo > k - 2
            lo[top], al[top] = k - 2, 1.0
            hi_i = lo + 1
        f = np.asarray(arrays[f"factor_{ax['name']}"], dtype=np.float64)
        prod *= (1 - al)[:, None] * f[:, lo].T + al[:, None] * f[:, hi_i].T
    s = np.stack([np.asarray(arrays[f"coefficients/{c}"], np.float64)
                  for c in range(meta["components"])], 1)  # (T, C, 3)
    rho = np.einsum("nc,nck->nk", prod, s[tex])
    return np.maximum(wi[:, 2], 0)[:, None] * rho


@pytest.mark.parametrize("anisotropic", [False, True])
def test_documented_ssf_value_is_predict(anisotropic: bool) -> None:
    model = _ssf(9, anisotropic)
    arrays, meta = split_model_arrays(model.to_arrays())
    header, back = read_package(package_bytes(model="ssf", arrays=arrays, meta=jsonable(meta)))
    rng = np.random.default_rng(5)
    wi = rng.normal(size=(500, 3))
    wo = rng.normal(size=(500, 3))
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]), np.abs(wo[:, 2])
    wi[:20] = wo[:20] = [0.0, 0.0, 1.0]  # θh = 0: the φh convention
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    tex = rng.integers(0, 9, 500)
    got = _documented_ssf_value(header, back, tex, wi, wo)
    # float32 package arrays against the float64 model
    np.testing.assert_allclose(got, model.predict(tex, wi, wo), rtol=1e-5, atol=1e-7)
    # the package read back is the model (float32 coefficients and factors)
    back_model = SSF.from_arrays({**back, **header["meta"]})
    np.testing.assert_allclose(back_model.predict(tex, wi, wo), model.predict(tex, wi, wo),
                               rtol=1e-5, atol=1e-7)
    assert [e["name"] for e in header["arrays"]][-3:] == [f"coefficients/{c}" for c in range(3)]
