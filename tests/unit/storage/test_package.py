from __future__ import annotations

import io

import numpy as np
import pytest

from storage.package import (
    PackageError,
    package_bytes,
    read_header,
    read_package,
    split_model_arrays,
    write_package,
)


def test_round_trip_order_alignment_and_float16() -> None:
    rng = np.random.default_rng(0)
    arrays = {"coarse": rng.random((4, 3)), "detail": rng.random((100, 8, 3)).astype(np.float32),
              "index": np.arange(7, dtype=np.int64), "mask": np.array([True, False, True])}
    buf = io.BytesIO()
    size = write_package(buf, model="ssf", arrays=arrays, meta={"axes": ["theta_h"]},
                         order=["coarse", "detail"], float_dtype="float16")
    data = buf.getvalue()
    assert size == len(data) and len(data) % 16 == 0
    header, got = read_package(data)
    assert [e["name"] for e in header["arrays"]] == ["coarse", "detail", "index", "mask"]
    assert all(e["offset"] % 16 == 0 for e in header["arrays"])
    assert header["meta"] == {"axes": ["theta_h"]} and header["model"] == "ssf"
    assert got["detail"].dtype == np.dtype("<f2")
    np.testing.assert_allclose(got["detail"], arrays["detail"], rtol=1e-3)
    np.testing.assert_array_equal(got["index"], arrays["index"])
    np.testing.assert_array_equal(got["mask"].astype(bool), arrays["mask"])


def test_rejects_foreign_bytes_and_bad_dtypes() -> None:
    with pytest.raises(PackageError):
        read_header(b"PNG\0" + b"\0" * 20)
    with pytest.raises(PackageError):
        write_package(io.BytesIO(), model="x", arrays={"s": np.array(["a"])})


def test_split_model_arrays() -> None:
    arrays, meta = split_model_arrays({"a": np.ones(3), "rank": np.int64(4), "name": "pca",
                                       "scalar": np.array(2.0)})
    assert list(arrays) == ["a"] and meta == {"rank": 4, "name": "pca", "scalar": 2.0}


def test_models_are_written_coarse_to_fine_and_name_their_required_prefix() -> None:
    """An ssf package: knots and factors (what every texel needs) first, the per-texel
    coefficients last, component by component (ssf arrays v2; v1's texel-major array last
    too); a microfacet: roughness, then diffuse, specular, edge, residual last."""
    rng = np.random.default_rng(1)
    tables = {"factor_theta_h": rng.random((2, 4)), "knots_theta_h": rng.random(4),
              "factor_theta_d": rng.random((2, 3)), "knots_theta_d": rng.random(3)}
    coarse = ["knots_theta_h", "knots_theta_d", "factor_theta_h", "factor_theta_d"]
    for coeffs in ({"coefficients/0": rng.random((5, 3)), "coefficients/1": rng.random((5, 3))},
                   {"coefficients": rng.random((5, 2, 3))}):
        ssf = {**coeffs, **tables}
        header, got = read_package(package_bytes(model="ssf", arrays=ssf))
        names = [e["name"] for e in header["arrays"]]
        assert names == coarse + list(coeffs)
        assert header["required"] == coarse
        offsets = [e["offset"] for e in header["arrays"]]
        assert offsets == sorted(offsets)  # file order is the listed order
        for k, v in ssf.items():
            np.testing.assert_allclose(got[k], v, rtol=1e-7)
    micro = {"diffuse": rng.random((5, 3)), "specular": rng.random((5, 3)),
             "edge": rng.random((5, 3)), "roughness": rng.random(5),
             "residual/coefficients": rng.random((5, 1, 3))}
    header, _ = read_package(package_bytes(model="microfacet", arrays=micro))
    assert [e["name"] for e in header["arrays"]] == ["roughness", "diffuse", "specular", "edge",
                                                     "residual/coefficients"]
    assert header["required"] == ["roughness"]
    header, _ = read_package(package_bytes(model="other", arrays={"b": np.ones(2), "a": np.ones(1)}))
    assert [e["name"] for e in header["arrays"]] == ["b", "a"] and header["required"] == []


@pytest.mark.parametrize("model", ["pca", "kcta", "em-cp"])
def test_a_dense_package_writes_its_directional_part_first(model: str) -> None:
    """Any dense model (no per-model entry): the directional table (required), then its
    coefficients, then the model's own arrays in the model's order; without a directional
    part (the refit failed) nothing is required and the model's order stays."""
    rng = np.random.default_rng(2)
    own = {"scores": rng.random((5, 3)), "core": rng.random((2, 2))}
    part = {"directional/coefficients": rng.random((5, 2, 3)),
            "directional/table": rng.random((2, 4, 3, 2))}
    header, got = read_package(package_bytes(model=model, arrays={**own, **part}))
    names = [e["name"] for e in header["arrays"]]
    assert names == ["directional/table", "directional/coefficients", "scores", "core"]
    assert header["required"] == ["directional/table"]
    np.testing.assert_allclose(got["directional/table"], part["directional/table"], rtol=1e-7)
    header, _ = read_package(package_bytes(model=model, arrays=own))
    assert [e["name"] for e in header["arrays"]] == ["scores", "core"]
    assert header["required"] == []
