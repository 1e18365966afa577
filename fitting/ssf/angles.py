"""Half/difference angles, knot layouts and two-tap linear interpolation.

Rusinkiewicz's parameterisation (ALGORITHMS.md §1): ``h = normalize(wi + wo)``
with polar angles (θh, φh); the difference vector ``d`` is ``wi`` expressed in
the frame whose pole is ``h`` (rotate by −φh about z, then by −θh about y),
with polar angles (θd, φd). Swapping ``wi`` and ``wo`` (reciprocity) maps
``d`` to ``−d`` and hence φd to φd + π, so φd is folded into [0, π) and its
factor is π-periodic. Isotropic materials use ``a = (θh, θd, φd)`` (D = 3);
anisotropic ones append φh in [0, 2π) (D = 4).

Each axis carries ``K`` knots, uniform in a warped coordinate ``u``:

- θh: ``u = sqrt(θh / (π/2))`` (knots dense near the highlight, θh = 0),
- θd: ``u = θd / (π/2)``,
- φd, φh: ``u = φ / period``, periodic (knot ``K`` is knot 0).

A factor is piecewise linear in ``u``: the value at ``a`` is
``(1 − α) f[lo] + α f[hi]`` with ``lo = floor(u·(K−1))`` (``floor(u·K)`` when
periodic), ``hi = lo + 1`` (mod ``K``) and ``α`` the fractional part. That is
exactly a 1D texture lookup with hardware linear filtering at texture
coordinate ``u``, which is how the viewer evaluates the factors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

HALF_PI = float(np.pi / 2)
#: knots per axis at most: a fit stores the knot interval index of a sample as uint16
MAX_KNOTS = 65535

Warp = Literal["sqrt", "linear", "periodic"]
PARAMETERISATIONS = ("isotropic", "anisotropic")


@dataclass(frozen=True)
class Axis:
    """One angular dimension: name, range, warp and knot count."""

    name: str
    hi: float  # range is [0, hi]; for a periodic axis hi is the period
    warp: Warp
    knots: int

    @property
    def periodic(self) -> bool:
        return self.warp == "periodic"

    @property
    def intervals(self) -> int:
        """Number of knot intervals (taps ``lo`` take values 0 .. intervals−1)."""
        return self.knots if self.periodic else self.knots - 1

    def positions(self) -> NDArray[np.float64]:
        """Knot positions in radians."""
        k = self.knots
        if self.periodic:
            return np.arange(k, dtype=np.float64) * (self.hi / k)
        u = np.linspace(0.0, 1.0, k)
        return self.hi * (u * u if self.warp == "sqrt" else u)

    def warped(self, a: NDArray[np.floating]) -> NDArray[np.floating]:
        """Coordinate ``u`` in units of knot spacing (``lo = floor`` of it)."""
        if self.warp == "sqrt":
            return np.sqrt(np.clip(a, 0.0, self.hi) * (1.0 / self.hi)) * (self.knots - 1)
        if self.warp == "linear":
            return np.clip(a, 0.0, self.hi) * ((self.knots - 1) / self.hi)
        return a * (self.knots / self.hi)

    def taps(
        self, a: NDArray[np.floating]
    ) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.floating]]:
        """Two-tap interpolation: ``(lo, hi, alpha)``, value = (1−α) f[lo] + α f[hi]."""
        u = self.warped(a)
        fl = np.floor(u)
        alpha = u - fl
        lo = fl.astype(np.intp)
        if self.periodic:
            lo %= self.knots
            hi = lo + 1
            hi[hi == self.knots] = 0
        else:
            top = self.knots - 2
            over = lo > top
            lo[over] = top
            alpha[over] = 1.0
            hi = lo + 1
        return lo, hi, alpha


def default_knots(anisotropic: bool) -> tuple[int, ...]:
    return (24, 12, 12, 24) if anisotropic else (24, 12, 12)


def make_axes(knots: int | tuple[int, ...] | list[int] | None, anisotropic: bool) -> tuple[Axis, ...]:
    """The axes of a parameterisation with the given knot counts (one int: all axes)."""
    d = 4 if anisotropic else 3
    if knots is None:
        counts: tuple[int, ...] = default_knots(anisotropic)
    elif isinstance(knots, int):
        counts = (knots,) * d
    else:
        counts = tuple(int(k) for k in knots)
    if len(counts) != d:
        names = "(theta_h, theta_d, phi_d, phi_h)" if anisotropic else "(theta_h, theta_d, phi_d)"
        other = "anisotropic=false takes 3" if anisotropic else "anisotropic=true takes 4"
        raise ValueError(f"knots must give {d} counts {names} for the "
                         f"{PARAMETERISATIONS[int(anisotropic)]} parameterisation ({other}), "
                         f"got {counts}")
    if min(counts) < 3:
        raise ValueError(f"every axis needs at least 3 knots, got {counts}")
    if max(counts) > MAX_KNOTS:
        raise ValueError(f"every axis takes at most {MAX_KNOTS} knots, got {counts}")
    axes = [
        Axis("theta_h", HALF_PI, "sqrt", counts[0]),
        Axis("theta_d", HALF_PI, "linear", counts[1]),
        Axis("phi_d", float(np.pi), "periodic", counts[2]),
    ]
    if anisotropic:
        axes.append(Axis("phi_h", float(2 * np.pi), "periodic", counts[3]))
    return tuple(axes)


def half_difference(
    wi: NDArray[np.floating], wo: NDArray[np.floating], anisotropic: bool
) -> tuple[NDArray[np.floating], ...]:
    """Angles ``(θh, θd, φd[, φh])`` and ``cos θi`` of direction pairs, each ``(N,)``.

    φd is folded into [0, π); φh lies in [0, 2π). At θh = 0, where φh is
    undefined, the frame's tangent is +x.
    """
    wi = np.asarray(wi)
    wo = np.asarray(wo)
    ix, iy, iz = wi[:, 0], wi[:, 1], wi[:, 2]
    hx = ix + wo[:, 0]
    hy = iy + wo[:, 1]
    hz = iz + wo[:, 2]
    rxy2 = hx * hx + hy * hy
    inv = 1.0 / np.sqrt(np.maximum(rxy2 + hz * hz, 1e-30))
    hx *= inv
    hy *= inv
    hz *= inv
    r = np.sqrt(rxy2) * inv  # sin θh
    flat = r < 1e-6
    rs = np.where(flat, 1.0, r)
    cx = np.where(flat, 1.0, hx / rs)  # cos φh
    sy = np.where(flat, 0.0, hy / rs)  # sin φh
    cos_d = ix * hx + iy * hy + iz * hz
    theta_h = np.arccos(np.clip(hz, -1.0, 1.0))
    theta_d = np.arccos(np.clip(cos_d, -1.0, 1.0))
    dx = hz * (cx * ix + sy * iy) - r * iz
    dy = cx * iy - sy * ix
    phi_d = np.arctan2(dy, dx)
    phi_d = np.mod(phi_d, np.pi)
    cos_i = np.maximum(iz, 0.0)
    if anisotropic:
        phi_h = np.mod(np.arctan2(sy, cx), 2 * np.pi)
        return theta_h, theta_d, phi_d, phi_h, cos_i
    return theta_h, theta_d, phi_d, cos_i
