"""The viewer's ssf module (web/viewer/models/ssf.js) on a prefix of a package: run by node
on the CPU (the module's own float64 evaluation, ``localValue``, the one the browser tests
hold to ``SSF.predict``), through package.js's ``readPrefix`` as the progressive viewer
calls it. A prefix ending with ``coefficients/0`` draws the model truncated to its first
component; one a few texels into ``coefficients/1`` draws two components on those texels;
the whole package and the stored ssf-arrays-v1 package (texel-major ``coefficients``) draw
the model."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from acquisition.jsonable import jsonable
from fitting.registry import load_model
from fitting.ssf import SSF, make_axes
from storage.package import package_bytes, read_header, read_package, split_model_arrays

ROOT = Path(__file__).parents[2]
VIEWER = ROOT / "web" / "viewer"
FIXTURE = ROOT / "tests" / "fixtures" / "packages" / "ssf-v1.mtqm"
H, W = 5, 8  # the atlas: texel t at row t // W, column t % W
T, C = H * W, 3

#: node: readPrefix (``received`` bytes) or readPackage of a package, build it on the texel
#: map, evaluate localValue at the given points; prints {value, info, drawable}
SCRIPT = """
import { readFileSync } from "node:fs";
import { readLayout, readPackage, readPrefix, prefixStatus } from "%(viewer)s/package.js";
import { build, prefixInfo } from "%(viewer)s/models/ssf.js";
const [pkgPath, texPath, ptsPath, received] = process.argv.slice(2);
const buf = (p) => { const b = readFileSync(p); return b.buffer.slice(b.byteOffset, b.byteOffset + b.length); };
const data = buf(pkgPath);
const layout = readLayout(new Uint8Array(data));
const r = Number(received);
const pkg = r < 0 ? readPackage(data) : readPrefix(data, layout, r);
const status = prefixStatus(layout, r < 0 ? layout.total : r);
const m = build(pkg, readPackage(buf(texPath)));
const pts = JSON.parse(readFileSync(ptsPath, "utf8"));
const value = pts.texel.map((t, k) => m.localValue(t, pts.wi[k], pts.wo[k]));
console.log(JSON.stringify({ value, info: prefixInfo(layout.header, status.rows),
  drawable: status.drawable, C: m.C, T: m.T }));
"""


def _node() -> str:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the viewer module cannot run outside a browser")
    return node


def _ssf() -> SSF:
    rng = np.random.default_rng(21)
    axes = make_axes((7, 5, 6), False)
    arrays: dict[str, Any] = {
        f"coefficients/{c}": rng.uniform(0.05, 1.0, (T, 3)) / (1 + 2 * c) for c in range(C)}
    arrays["meta"] = {"format": "matacq.ssf", "version": 2, "components": C,
                      "params": SSF(components=C, knots=tuple(a.knots for a in axes)).get_params(),
                      "axes": [{"name": a.name, "warp": a.warp, "range": [0.0, a.hi],
                                "knots": a.knots} for a in axes], "n_iter": 1,
                      "converged": True}
    for a in axes:
        arrays[f"factor_{a.name}"] = rng.uniform(0.3, 1.6, (C, a.knots))
    return SSF.from_arrays(arrays)


def _texel_map(n: int, h: int, w: int) -> bytes:
    t = np.arange(n)
    return package_bytes(model="texel-map", arrays={
        "ij": np.stack([t // w, t % w], 1).astype("<i4"),
        "normal": np.tile([0.0, 0.0, 1.0], (n, 1)).astype("<f4"),
        "tangent": np.tile([1.0, 0.0, 0.0], (n, 1)).astype("<f4")},
        meta={"resolution": [h, w], "n_texels": n})


def _points(n_texels: int, n: int = 200) -> dict[str, Any]:
    rng = np.random.default_rng(22)
    wi, wo = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]) + 0.05, np.abs(wo[:, 2]) + 0.05
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    return {"texel": rng.integers(0, n_texels, n), "wi": wi, "wo": wo}


def _run(tmp: Path, data: bytes, texels: bytes, pts: dict[str, Any], received: int
         ) -> dict[str, Any]:
    (tmp / "m.mtqm").write_bytes(data)
    (tmp / "t.mtqm").write_bytes(texels)
    (tmp / "p.json").write_text(json.dumps({k: np.asarray(v).tolist() for k, v in pts.items()}))
    (tmp / "run.mjs").write_text(SCRIPT % {"viewer": VIEWER.as_posix()})
    out = subprocess.run([_node(), str(tmp / "run.mjs"), str(tmp / "m.mtqm"), str(tmp / "t.mtqm"),
                          str(tmp / "p.json"), str(received)], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    return dict(json.loads(out.stdout))


def _truncated(model: SSF, rows: list[int]) -> SSF:
    """``model`` with component c kept on texels [0, rows[c]) only, 0 elsewhere."""
    arrays = model.to_arrays()
    for c, r in enumerate(rows):
        arrays[f"coefficients/{c}"] = arrays[f"coefficients/{c}"].copy()
        arrays[f"coefficients/{c}"][r:] = 0.0
    return SSF.from_arrays(arrays)


def test_a_prefix_of_the_first_component_draws_the_one_component_truncation(tmp_path: Path
                                                                             ) -> None:
    _node()
    arrays, meta = split_model_arrays(_ssf().to_arrays())
    data = package_bytes(model="ssf", arrays=arrays, meta=jsonable(meta))
    header, base = read_header(data)
    names = [e["name"] for e in header["arrays"]]
    assert names[-C:] == [f"coefficients/{c}" for c in range(C)]  # component by component
    entry = {e["name"]: e for e in header["arrays"]}
    # the model as stored (float32), so the comparison is of the evaluation, not the rounding
    stored = load_model("ssf", {**read_package(data)[1], **header["meta"]}, {})
    pts = _points(T)
    texels = _texel_map(T, H, W)
    first = entry["coefficients/0"]
    end0 = base + first["offset"] + first["nbytes"]
    second = entry["coefficients/1"]
    cases = [(end0, [T, 0, 0], "component 2 of 3"),
             (base + second["offset"] + 12 * 7 + 5, [T, 7, 0], "component 2 of 3"),
             (len(data) - 1, [T, T, T - 1], "component 3 of 3"),
             (-1, [T, T, T], "")]
    full = stored.predict(pts["texel"], pts["wi"], pts["wo"])
    for received, rows, info in cases:
        got = _run(tmp_path, data, texels, pts, received)
        assert got["drawable"] and got["info"] == info and (got["T"], got["C"]) == (T, C)
        want = _truncated(stored, rows).predict(pts["texel"], pts["wi"], pts["wo"])
        np.testing.assert_allclose(got["value"], want, rtol=1e-9, atol=1e-12, err_msg=str(rows))
        if rows == [T, 0, 0]:  # the truncation is a coarser material, not the model
            assert np.abs(want - full).max() > 0.05 * np.abs(full).max()


def test_the_viewer_reads_the_stored_texel_major_ssf_package(tmp_path: Path) -> None:
    _node()
    data = FIXTURE.read_bytes()
    header, arrays = read_package(data)
    assert "coefficients" in arrays and header["meta"]["meta"]["version"] == 1
    n = header["meta"]["meta"]["n_texels"]
    model = load_model("ssf", {**arrays, **header["meta"]}, {})
    pts = _points(n)
    got = _run(tmp_path, data, _texel_map(n, 4, 6), pts, -1)
    assert got["info"] == "" and got["C"] == 3
    np.testing.assert_allclose(got["value"], model.predict(pts["texel"], pts["wi"], pts["wo"]),
                               rtol=1e-9, atol=1e-12)
