"""examples/read_package.py (numpy only) agrees with the project's own evaluation."""

from __future__ import annotations

import ast
import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np

from acquisition.jsonable import jsonable
from fitting.microfacet import Microfacet
from fitting.registry import load_model
from storage.package import package_bytes, read_package, split_model_arrays

ROOT = Path(__file__).parents[2]
EXAMPLE = ROOT / "examples" / "read_package.py"


def _example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("read_package_example", EXAMPLE)
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_example_imports_no_project_code() -> None:
    tree = ast.parse(EXAMPLE.read_text())
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
             for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree)
              if isinstance(n, ast.ImportFrom) and n.module}
    assert names <= {"__future__", "json", "struct", "sys", "typing", "numpy"}, names


def _microfacet_package(rng: np.random.Generator, t: int, normal: np.ndarray | None = None
                        ) -> tuple[bytes, Microfacet]:
    """A random microfacet material (with refined normals: version 2) as package bytes, and
    the model the project reads back from them."""
    arrays: dict[str, object] = {
        "diffuse": rng.uniform(0, 0.9, (t, 3)), "specular": rng.uniform(0.02, 0.9, (t, 3)),
        "edge": rng.uniform(0.5, 1.0, (t, 3)), "roughness": rng.uniform(0.08, 1.0, t),
        "meta": {"format": "matacq.microfacet", "version": 1 if normal is None else 2,
                 "params": Microfacet().get_params()}}
    if normal is not None:
        arrays["normal"] = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    out, meta = split_model_arrays(Microfacet.from_arrays(arrays).to_arrays())
    data = package_bytes(model="microfacet", arrays=out, meta=jsonable(meta))
    header, stored = read_package(data)
    return data, load_model("microfacet", {**stored, **header["meta"]}, {})


def test_numpy_reader_matches_the_model_at_random_points() -> None:
    rng = np.random.default_rng(7)
    t = 300
    data, ours = _microfacet_package(rng, t)
    n = 1000
    texel = rng.integers(0, t, n)
    wi, wo = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    wi[:900, 2], wo[:900, 2] = np.abs(wi[:900, 2]), np.abs(wo[:900, 2])  # 10 % may be below
    want = ours.predict(texel, wi, wo)
    ex = _example()
    hdr, arr = ex.read_package(data)
    assert hdr == read_package(data)[0]
    got = ex.microfacet_value(arr, texel, wi, wo)
    assert (want > 0).any(axis=1).sum() > 800 and (want == 0).all(axis=1).sum() > 20
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-12)


def test_numpy_reader_applies_refined_normals() -> None:
    """A microfacet version-2 package (a refined normal per texel) evaluates as the model."""
    rng = np.random.default_rng(9)
    t = 200
    n = rng.normal(size=(t, 3)) * [0.3, 0.3, 0.0] + [0.0, 0.0, 1.0]
    n[:5] = [0.95, 0.05, 0.3]  # the y-axis branch of the frame
    data, ours = _microfacet_package(rng, t, n)
    m = 1000
    texel = rng.integers(0, t, m)
    wi, wo = rng.normal(size=(m, 3)), rng.normal(size=(m, 3))
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]), np.abs(wo[:, 2])
    want = ours.predict(texel, wi, wo)
    _, arr = _example().read_package(data)
    got = _example().microfacet_value(arr, texel, wi, wo)
    assert (want > 0).any(axis=1).sum() > 700
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-12)


def test_numpy_reader_evaluates_an_ssf_of_either_layout() -> None:
    """ssf arrays v2 (``coefficients/<c>``, today's writer) and v1 (the stored fixture's
    texel-major ``coefficients``) against ``SSF.predict`` of the package read back."""
    ex = _example()
    rng = np.random.default_rng(8)
    n = 1000
    wi, wo = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]) + 0.02, np.abs(wo[:, 2]) + 0.02
    wi[:10] = wo[:10] = [0.0, 0.0, 1.0]  # θh = 0
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)  # SSF.predict takes unit directions
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    fixture = (ROOT / "tests" / "fixtures" / "packages" / "ssf-v1.mtqm").read_bytes()
    header, arrays = read_package(fixture)
    old = load_model("ssf", {**arrays, **header["meta"]}, {})
    new, meta = split_model_arrays(old.to_arrays())
    for data, version in ((fixture, 1), (package_bytes(model="ssf", arrays=new,
                                                       meta=jsonable(meta)), 2)):
        hdr, arr = ex.read_package(data)
        assert hdr["meta"]["meta"]["version"] == version
        assert ("coefficients" in arr) == (version == 1)
        ours = load_model("ssf", {**read_package(data)[1], **hdr["meta"]}, {})
        texel = rng.integers(0, hdr["meta"]["meta"]["n_texels"], n)
        want = ours.predict(texel, wi, wo)
        assert np.abs(want).max() > 1e-2
        got = ex.ssf_value(hdr, arr, texel, wi, wo)
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9)


def test_command_line_on_the_stored_fixture() -> None:
    fixture = ROOT / "tests" / "fixtures" / "packages" / "microfacet-v1.mtqm"
    header, arrays = read_package(fixture.read_bytes())
    want = load_model("microfacet", {**arrays, **header["meta"]}, {}).predict(
        [5], [[0.2, 0.1, 0.9]], [[-0.3, 0.2, 0.8]])[0]
    out = subprocess.run([sys.executable, str(EXAMPLE), str(fixture), "5", "0.2", "0.1", "0.9",
                          "-0.3", "0.2", "0.8"], capture_output=True, text=True, check=True)
    np.testing.assert_allclose([float(x) for x in out.stdout.split()], want, rtol=1e-6)
    fixture = ROOT / "tests" / "fixtures" / "packages" / "ssf-v1.mtqm"  # ssf arrays v1
    header, arrays = read_package(fixture.read_bytes())
    wi, wo = np.array([[0.2, 0.1, 0.9]]), np.array([[-0.3, 0.2, 0.8]])
    want = load_model("ssf", {**arrays, **header["meta"]}, {}).predict(  # unit directions
        [5], wi / np.linalg.norm(wi), wo / np.linalg.norm(wo))[0]
    out = subprocess.run([sys.executable, str(EXAMPLE), str(fixture), "5", "0.2", "0.1", "0.9",
                          "-0.3", "0.2", "0.8"], capture_output=True, text=True, check=True)
    np.testing.assert_allclose([float(x) for x in out.stdout.split()], want, rtol=1e-6)
