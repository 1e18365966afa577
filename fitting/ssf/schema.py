"""The arrays an ``ssf`` material package holds (docs/material-format.md, ``ssf``).

Declared next to the model so that the page, the package writer and the web viewer
(``web/viewer/models/ssf.js``) are checked against one list
(``tests/unit/test_material_format.py``). Shapes use symbols: ``T`` texels, ``C``
components, ``K_<axis>`` the knot count of an axis (``meta.axes[d].knots``).

Coefficients, by the ssf array version (``meta.version``): version 2 stores them component
by component, one (T, 3) array ``coefficients/<c>`` per component (so a byte prefix of the
package holds the first components of every texel: docs/material-format.md, "Prefixes");
version 1 stored one texel-major array ``coefficients`` (T, C, 3). :func:`coefficients`
reads either.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fitting.ssf.angles import make_axes

#: The per-component coefficient arrays' name prefix (``coefficients/0`` …).
COEFFICIENTS = "coefficients/"
#: The texel-major coefficient array of ssf array version 1.
COEFFICIENTS_V1 = "coefficients"


@dataclass(frozen=True)
class ArraySpec:
    """One package array: symbolic shape, dtype as written (float32 unless the fit asks for
    float16), meaning."""

    shape: tuple[str | int, ...]
    dtype: str
    meaning: str


def coefficient_name(c: int) -> str:
    """The array of component ``c``'s coefficients."""
    return f"{COEFFICIENTS}{c}"


def coefficients(arrays: Mapping[str, Any], components: int) -> NDArray[np.float64]:
    """The coefficients ``S`` (T, C, 3), float64, of a package's (or ``to_arrays``') arrays,
    either layout: ``coefficients/<c>`` (T, 3) per component, or version 1's ``coefficients``
    (T, C, 3). ValueError when neither is whole or a shape disagrees with ``components``."""
    if COEFFICIENTS_V1 in arrays:
        s = np.array(arrays[COEFFICIENTS_V1], dtype=np.float64)
        if s.ndim != 3 or s.shape[1:] != (components, 3):
            raise ValueError(f"coefficients is {s.shape}, not (T, {components}, 3)")
        return s
    missing = [coefficient_name(c) for c in range(components) if coefficient_name(c) not in arrays]
    if missing or components < 1:
        raise ValueError(f"the ssf arrays lack {missing or ['coefficients/0']}")
    parts = [np.asarray(arrays[coefficient_name(c)], dtype=np.float64) for c in range(components)]
    if any(p.ndim != 2 or p.shape != (parts[0].shape[0], 3) for p in parts):
        raise ValueError(f"coefficients/<c> must each be (T, 3), got {[p.shape for p in parts]}")
    return np.stack(parts, axis=1)


def package_schema(anisotropic: bool = False, components: int | None = None
                   ) -> dict[str, ArraySpec]:
    """Name → spec of every array of an ``ssf`` package, in the order ``to_arrays`` gives
    them (the coefficients, component by component, then per axis its knot values and
    positions). With ``components`` the coefficient arrays are named ``coefficients/0`` …;
    without, one symbolic entry ``coefficients/<c>`` stands for them (the page's table)."""
    spec = ArraySpec(("T", 3), "float32",
                     "S[t, c, k]: weight of component c in channel k (linear sRGB) at texel t")
    names = ([coefficient_name(c) for c in range(components)] if components is not None
             else [f"{COEFFICIENTS}<c>"])
    out = dict.fromkeys(names, spec)
    for ax in make_axes(None, anisotropic):
        k = f"K_{ax.name}"
        out[f"factor_{ax.name}"] = ArraySpec(
            ("C", k), "float32", f"f_c,{ax.name}: value of component c's factor at each knot")
        out[f"knots_{ax.name}"] = ArraySpec(
            (k,), "float32", f"knot positions in radians (warp {ax.warp!r})")
    return out


#: The isotropic schema (D = 3); ``package_schema(True)`` adds the φh axis.
PACKAGE_SCHEMA = package_schema(False)

#: Keys of the model's metadata (``header.meta.meta``).
META_KEYS = ("format", "version", "model", "parameterisation", "axes", "n_texels",
             "components", "value", "params", "n_iter", "converged")
