"""docs/material-format.md states the microfacet package schema that the fit job writes."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from acquisition.jsonable import jsonable
from fitting.microfacet import Microfacet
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
