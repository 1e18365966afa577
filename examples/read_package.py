"""Read a matacq material package and evaluate a ``microfacet`` or ``ssf`` material, with
numpy only.

No matacq code is imported: this is docs/material-format.md turned into code, for anyone
taking a package into another tool. Usage::

    python examples/read_package.py material.mtqm TEXEL WI_X WI_Y WI_Z WO_X WO_Y WO_Z

prints the value ``cos θi · ρ`` (RGB, linear sRGB primaries) at that texel for the local
directions ``ωi`` (towards the light) and ``ωo`` (towards the camera), normal +z.

Scope: package format version 1; the ``microfacet`` model's lobe, with its refined normals
where the package has them (microfacet version 2, array ``normal``; a package with a residual
SSF, arrays ``residual/…``, is refused rather than evaluated without it); the ``ssf`` model,
its coefficients in either layout (ssf arrays version 2: ``coefficients/<c>`` per component;
version 1: one texel-major ``coefficients`` (T, C, 3)).
"""

from __future__ import annotations

import json
import struct
import sys
from typing import Any

import numpy as np

MAGIC = b"MTQM"


def read_package(data: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """``(header, arrays)`` of a format-1 package (docs/material-format.md, "Container")."""
    if data[:4] != MAGIC:
        raise ValueError("not a matacq material package")
    version, n = struct.unpack("<II", data[4:12])
    if version != 1:
        raise ValueError(f"this reader knows package format 1, not {version}")
    header = json.loads(data[12: 12 + n].decode("utf-8"))
    start = (12 + n + 15) // 16 * 16
    arrays = {}
    for e in header["arrays"]:
        lo = start + e["offset"]
        arrays[e["name"]] = np.frombuffer(data, dtype=e["dtype"], count=int(np.prod(e["shape"])),
                                          offset=lo).reshape(e["shape"])
    return header, arrays


def _directions(wi: np.ndarray, wo: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit ``wi``, ``wo`` and their half vector (N, 3), float64."""
    i = np.asarray(wi, dtype=np.float64)
    o = np.asarray(wo, dtype=np.float64)
    i = i / np.linalg.norm(i, axis=1, keepdims=True)
    o = o / np.linalg.norm(o, axis=1, keepdims=True)
    h = i + o
    return i, o, h / np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-30)


def refined_frame(normal: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Directions ``w`` (N, 3) in the frame of refined normals ``normal`` (N, 3): x the
    local x axis made orthogonal to n' (y where |n'_x| > 0.9), y = n' × x, z = n'."""
    n = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    axis = np.where((np.abs(n[:, 0]) > 0.9)[:, None], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    x = axis - np.sum(axis * n, axis=1, keepdims=True) * n
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(n, x)
    return np.stack([np.sum(x * w, axis=1), np.sum(y * w, axis=1), np.sum(n * w, axis=1)], 1)


def microfacet_value(arrays: dict[str, np.ndarray], texel: np.ndarray, wi: np.ndarray,
                     wo: np.ndarray) -> np.ndarray:
    """``cos θi · ρ`` (N, 3) at texels (N,) and local unit-or-not directions (N, 3)."""
    if any(k.startswith("residual/") for k in arrays):
        raise ValueError("the package has a residual SSF; this reader evaluates the lobe only")
    t = np.asarray(texel, dtype=np.int64)
    if "normal" in arrays:  # version 2: the lobe is about each texel's refined normal
        n = arrays["normal"][t].astype(np.float64)
        wi = refined_frame(n, np.asarray(wi, dtype=np.float64))
        wo = refined_frame(n, np.asarray(wo, dtype=np.float64))
    i, o, h = _directions(wi, wo)
    ci, co = i[:, 2], o[:, 2]
    up = (ci > 0) & (co > 0)
    ci_s, co_s = np.where(up, ci, 1.0), np.where(up, co, 1.0)
    a = arrays["diffuse"][t].astype(np.float64)
    b = arrays["specular"][t].astype(np.float64)
    c = arrays["edge"][t].astype(np.float64)
    alpha = arrays["roughness"][t].astype(np.float64) ** 2
    a2 = alpha * alpha
    ch = np.clip(h[:, 2], 0.0, 1.0)
    d = a2 / (np.pi * (ch * ch * (a2 - 1.0) + 1.0) ** 2)
    tan2_i = np.maximum(1.0 - ci_s**2, 0.0) / ci_s**2
    tan2_o = np.maximum(1.0 - co_s**2, 0.0) / co_s**2
    g2 = 1.0 / (0.5 * np.sqrt(1.0 + a2 * tan2_i) + 0.5 * np.sqrt(1.0 + a2 * tan2_o))
    spec = d * g2 / (4.0 * ci_s * co_s)
    s = (1.0 - np.clip(np.sum(i * h, axis=1), 0.0, 1.0)) ** 5
    rho = a / np.pi + spec[:, None] * (b * (1.0 - s[:, None]) + c * s[:, None])
    return np.where(up[:, None], ci_s[:, None] * rho, 0.0)


def ssf_coefficients(header: dict[str, Any], arrays: dict[str, np.ndarray]) -> np.ndarray:
    """``S`` (T, C, 3) of an ``ssf`` package, by the arrays present: version 1's
    ``coefficients`` (T, C, 3), else version 2's ``coefficients/0`` … (T, 3) each."""
    c = int(header["meta"]["meta"]["components"])
    if "coefficients" in arrays:
        return arrays["coefficients"].astype(np.float64)
    return np.stack([arrays[f"coefficients/{k}"].astype(np.float64) for k in range(c)], axis=1)


def ssf_value(header: dict[str, Any], arrays: dict[str, np.ndarray], texel: np.ndarray,
              wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """``cos θi · Σ_c S[t, c, :] Π_d f_c,d(a_d)`` (N, 3) at texels (N,) and local directions
    (N, 3) (docs/material-format.md, ``ssf``: angles, knots and the factor lookup)."""
    t = np.asarray(texel, dtype=np.int64)
    i, o, h = _directions(wi, wo)
    st = np.hypot(h[:, 0], h[:, 1])
    flat = st < 1e-6
    cp = np.where(flat, 1.0, h[:, 0] / np.where(flat, 1.0, st))
    sp = np.where(flat, 0.0, h[:, 1] / np.where(flat, 1.0, st))
    dx = h[:, 2] * (cp * i[:, 0] + sp * i[:, 1]) - st * i[:, 2]
    dy = cp * i[:, 1] - sp * i[:, 0]
    angle = {"theta_h": np.arccos(np.clip(h[:, 2], -1.0, 1.0)),
             "theta_d": np.arccos(np.clip(np.sum(i * h, axis=1), -1.0, 1.0)),
             "phi_d": np.mod(np.arctan2(dy, dx), np.pi),
             "phi_h": np.mod(np.arctan2(sp, cp), 2 * np.pi)}
    meta = header["meta"]["meta"]
    prod = np.ones((len(t), int(meta["components"])))
    for ax in meta["axes"]:
        k, hi, a = int(ax["knots"]), float(ax["range"][1]), angle[ax["name"]]
        if ax["warp"] == "periodic":
            x = k * a / hi
        else:
            u = np.clip(a, 0.0, hi) / hi
            x = (k - 1) * (np.sqrt(u) if ax["warp"] == "sqrt" else u)
        lo = np.floor(x).astype(np.int64)
        al = x - lo
        if ax["warp"] == "periodic":
            lo, up = lo % k, (lo + 1) % k
        else:
            top = lo > k - 2
            lo[top], al[top] = k - 2, 1.0
            up = lo + 1
        f = arrays[f"factor_{ax['name']}"].astype(np.float64)  # (C, K)
        prod *= (1.0 - al)[:, None] * f[:, lo].T + al[:, None] * f[:, up].T
    rho = np.einsum("nc,nck->nk", prod, ssf_coefficients(header, arrays)[t])
    return np.maximum(i[:, 2], 0.0)[:, None] * rho


def main(argv: list[str]) -> int:
    if len(argv) != 9:
        print(__doc__, file=sys.stderr)
        return 2
    with open(argv[1], "rb") as f:
        header, arrays = read_package(f.read())
    if header["model"] not in ("microfacet", "ssf"):
        print(f"this example evaluates microfacet and ssf materials, not {header['model']!r}",
              file=sys.stderr)
        return 1
    v = [float(x) for x in argv[3:]]
    t, i, o = np.array([int(argv[2])]), np.array([v[:3]]), np.array([v[3:]])
    if header["model"] == "ssf":
        out = ssf_value(header, arrays, t, i, o)
    else:
        out = microfacet_value(arrays, t, i, o)
    print(" ".join(f"{x:.9g}" for x in out[0]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
