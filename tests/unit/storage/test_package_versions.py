"""Readers dispatch by format version: a stored package written by format 1 stays readable,
and the dispatch table really selects the reader (a synthetic older and a next version)."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from acquisition.jsonable import jsonable
from fitting.registry import load_model
from storage import package as pkg
from storage.package import (
    PackageError,
    format_version,
    package_bytes,
    read_header,
    read_package,
    split_model_arrays,
)

FIXTURES = Path(__file__).parents[2] / "fixtures" / "packages"


def test_stored_v1_package_reads_and_predicts_as_when_written() -> None:
    data = (FIXTURES / "microfacet-v1.mtqm").read_bytes()
    want = json.loads((FIXTURES / "microfacet-v1.expected.json").read_text())
    assert format_version(data) == 1 == want["format_version"]
    header, arrays = read_package(data)
    assert header["model"] == "microfacet" and header["colour_space"] == "linear-srgb"
    assert sorted(arrays) == ["diffuse", "edge", "roughness", "specular"]
    assert arrays["diffuse"].shape == (24, 3) and arrays["diffuse"].dtype == np.dtype("<f4")
    model = load_model("microfacet", {**arrays, **header["meta"]}, {})
    got = model.predict(np.array(want["texel"]), np.array(want["wi"]), np.array(want["wo"]))
    np.testing.assert_allclose(got, np.array(want["value"]), rtol=1e-12, atol=0)


def test_stored_ssf_v1_package_reads_and_predicts_as_when_written() -> None:
    """ssf arrays version 1 (texel-major ``coefficients`` (T, C, 3), before the
    component-by-component layout): still read, the same predictions to the last bit."""
    data = (FIXTURES / "ssf-v1.mtqm").read_bytes()
    want = json.loads((FIXTURES / "ssf-v1.expected.json").read_text())
    header, arrays = read_package(data)
    assert header["model"] == "ssf" and header["meta"]["meta"]["version"] == 1
    assert arrays["coefficients"].shape == (24, 3, 3)
    assert not any(k.startswith("coefficients/") for k in arrays)
    model = load_model("ssf", {**arrays, **header["meta"]}, {})
    got = model.predict(np.array(want["texel"]), np.array(want["wi"]), np.array(want["wo"]))
    np.testing.assert_allclose(got, np.array(want["value"]), rtol=1e-12, atol=0)
    assert np.abs(got).max() > 1e-2  # not a material of zeros
    # written again by today's writer: component by component, the same material
    again, meta = split_model_arrays(model.to_arrays())
    header2, back = read_package(package_bytes(model="ssf", arrays=again, meta=jsonable(meta)))
    names = [e["name"] for e in header2["arrays"]]
    assert names[-3:] == ["coefficients/0", "coefficients/1", "coefficients/2"]
    assert header2["meta"]["meta"]["version"] == 2
    for c in range(3):
        np.testing.assert_array_equal(back[f"coefficients/{c}"], arrays["coefficients"][:, c])
    model2 = load_model("ssf", {**back, **header2["meta"]}, {})
    got2 = model2.predict(np.array(want["texel"]), np.array(want["wi"]), np.array(want["wo"]))
    np.testing.assert_allclose(got2, got, rtol=1e-12, atol=0)


def test_stored_ssf_v2_package_reads_and_predicts_as_when_written() -> None:
    """ssf arrays version 2 (``coefficients/<c>``), as its writer stored it."""
    data = (FIXTURES / "ssf-v2.mtqm").read_bytes()
    want = json.loads((FIXTURES / "ssf-v2.expected.json").read_text())
    header, arrays = read_package(data)
    assert header["meta"]["meta"]["version"] == 2 and "coefficients" not in arrays
    assert [e["name"] for e in header["arrays"]][-3:] == [f"coefficients/{c}" for c in range(3)]
    model = load_model("ssf", {**arrays, **header["meta"]}, {})
    got = model.predict(np.array(want["texel"]), np.array(want["wi"]), np.array(want["wo"]))
    np.testing.assert_allclose(got, np.array(want["value"]), rtol=1e-12, atol=0)
    v1 = json.loads((FIXTURES / "ssf-v1.expected.json").read_text())  # the same material
    np.testing.assert_allclose(got, np.array(v1["value"]), rtol=1e-12, atol=0)


def _v0_package(model: str, arrays: dict[str, np.ndarray]) -> bytes:
    """A made-up older layout: u16 header length, no padding, header keys of another name
    (``kind`` for ``model``, array ``start`` for ``offset``)."""
    entries, blobs, off = [], b"", 0
    for name, a in arrays.items():
        raw = a.astype("<f4").tobytes()
        entries.append({"name": name, "dtype": "<f4", "shape": list(a.shape), "start": off,
                        "nbytes": len(raw)})
        blobs += raw
        off += len(raw)
    head = json.dumps({"kind": model, "arrays": entries}).encode()
    return pkg.MAGIC + struct.pack("<IH", 0, len(head)) + head + blobs


def _read_header_v0(mv: memoryview) -> tuple[dict[str, Any], int]:
    (n,) = struct.unpack("<H", mv[8:10])
    old = json.loads(bytes(mv[10: 10 + n]))
    arrays = [{**{k: v for k, v in e.items() if k != "start"}, "offset": e["start"]}
              for e in old["arrays"]]
    return {"format": "matacq.material", "format_version": 0, "model": old["kind"],
            "colour_space": "linear-srgb", "meta": {}, "arrays": arrays}, 10 + n


def test_dispatch_selects_the_reader_of_the_version(monkeypatch: pytest.MonkeyPatch) -> None:
    a = np.arange(12, dtype=np.float32).reshape(4, 3)
    data = _v0_package("old", {"a": a, "b": np.ones(5, np.float32)})
    with pytest.raises(PackageError, match=r"version 0 is not supported.*\[1\]"):
        read_header(data)
    monkeypatch.setitem(pkg.READERS, 0, _read_header_v0)
    header, arrays = read_package(data)
    assert header["model"] == "old"
    np.testing.assert_array_equal(arrays["a"], a)
    np.testing.assert_array_equal(arrays["b"], np.ones(5))


def test_a_version_bump_keeps_the_stored_package_readable(monkeypatch: pytest.MonkeyPatch) -> None:
    """The next version (here: the same layout, number 2) is written by the writer; the
    stored format-1 fixture still reads through its own entry of the table."""
    monkeypatch.setattr(pkg, "VERSION", 2)
    monkeypatch.setitem(pkg.READERS, 2, pkg.READERS[1])
    new = pkg.package_bytes(model="x", arrays={"a": np.ones(3)})
    assert format_version(new) == 2 and read_header(new)[0]["format_version"] == 2
    old = (FIXTURES / "microfacet-v1.mtqm").read_bytes()
    assert read_package(old)[0]["format_version"] == 1
    monkeypatch.delitem(pkg.READERS, 1)
    with pytest.raises(PackageError, match="version 1 is not supported"):
        read_header(old)


def test_truncated_packages_are_a_package_error() -> None:
    data = (FIXTURES / "microfacet-v1.mtqm").read_bytes()
    for cut in (3, 6, 10, 40):
        with pytest.raises(PackageError):
            read_header(data[:cut])
