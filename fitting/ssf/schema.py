"""The arrays an ``ssf`` material package holds (docs/material-format.md, ``ssf``).

Declared next to the model so that the page, the package writer and the web viewer
(``web/viewer/models/ssf.js``) are checked against one list
(``tests/unit/test_material_format.py``). Shapes use symbols: ``T`` texels, ``C``
components, ``K_<axis>`` the knot count of an axis (``meta.axes[d].knots``).
"""

from __future__ import annotations

from dataclasses import dataclass

from fitting.ssf.angles import make_axes


@dataclass(frozen=True)
class ArraySpec:
    """One package array: symbolic shape, dtype as written (float32 unless the fit asks for
    float16), meaning."""

    shape: tuple[str | int, ...]
    dtype: str
    meaning: str


def package_schema(anisotropic: bool = False) -> dict[str, ArraySpec]:
    """Name → spec of every array of an ``ssf`` package, in the order ``to_arrays`` gives
    them (coefficients first, then per axis its knot values and positions)."""
    out = {"coefficients": ArraySpec(
        ("T", "C", 3), "float32",
        "S[t, c, k]: weight of component c in channel k (linear sRGB) at texel t")}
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
