"""A BTF-like tensor generator for the compression and completion benchmarks.

``X[view, light, texel, rgb] = ρ(wi, wo; texel) · max(n_t·wi, 0) · V_i · V_o``:
what makes real BTFs hard to compress, in a seeded synthetic form —

- many distinct materials (``n_materials``, Voronoi-like patches), each with its
  own diffuse albedo, GGX specular roughness (0.04–0.35: sharp lobes), F0 and
  tint;
- per-texel normal variation from a random height field (mesostructure), so
  the specular peak moves from texel to texel;
- self-shadowing and masking from the same height field: a light (or view) is
  blocked when the height field rises above its elevation along its azimuth
  within a few texels (soft, to avoid aliasing).

Directions ``wo`` (views) and ``wi`` (lights) lie on a spiral over the
hemisphere up to ``theta_max`` degrees, in the plane's frame (normal +z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class BTF:
    X: Array  # (V, L, T, 3)
    wo: Array  # (V, 3)
    wi: Array  # (L, 3)
    material: NDArray[np.int64]  # (T,)
    normal: Array  # (T, 3) per-texel mesostructure normals, in the plane's frame

    def local_directions(self) -> tuple[Array, Array]:
        """Per-texel local directions ``(wo (V, T, 3), wi (L, T, 3))``, normal → +z.

        What a capture's ``DenseTensor.directions()`` gives; the generator's
        BRDF is isotropic, so the tangent (the minimal rotation taking the
        normal to +z) does not matter.
        """
        R = local_frames(self.normal)  # (T, 3, 3), rows: tangent, bitangent, normal
        return np.einsum("tij,vj->vti", R, self.wo), np.einsum("tij,lj->lti", R, self.wi)


def local_frames(normal: Array) -> Array:
    """Rotations ``R[t]`` (T, 3, 3) with ``R[t] @ normal[t] = +z``: the minimal rotation (Rodrigues)."""
    n = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(n, z)  # (T, 3), |axis| = sin θ
    c = n[:, 2]
    K = np.zeros((len(n), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K -= K.transpose(0, 2, 1)
    scale = 1.0 / np.maximum(1.0 + c, 1e-12)  # (1 − cos θ) / sin² θ
    return np.eye(3)[None] + K + (K @ K) * scale[:, None, None]


def hemisphere(n: int, theta_max_deg: float, offset: float) -> Array:
    i = np.arange(n) + 0.5
    z = 1.0 - (1.0 - np.cos(np.radians(theta_max_deg))) * i / n
    phi = i * np.pi * (3.0 - np.sqrt(5.0)) + offset
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _height_field(size: int, rng: np.random.Generator) -> Array:
    freq = np.fft.fftfreq(size)
    f = np.sqrt(freq[:, None] ** 2 + freq[None, :] ** 2)
    spectrum = rng.standard_normal((size, size)) + 1j * rng.standard_normal((size, size))
    spectrum *= np.where(f > 0, np.maximum(f, 1e-9) ** -1.6, 0.0) * (f < 0.35)
    h = np.real(np.fft.ifft2(spectrum))
    return 1.2 * h / (h.std() + 1e-12)  # in texel units


def _visibility(h: Array, dirs: Array, steps: int = 6) -> Array:
    """Soft visibility (T, n_dirs) of each direction from each texel of the height field."""
    size = h.shape[0]
    yy, xx = np.mgrid[0:size, 0:size]
    az = np.arctan2(dirs[:, 1], dirs[:, 0])
    tan_el = dirs[:, 2] / np.maximum(np.hypot(dirs[:, 0], dirs[:, 1]), 1e-9)
    horizon = np.full((size * size, len(dirs)), -np.inf)
    for s in range(1, steps + 1):
        px = (xx[..., None] + np.round(s * np.cos(az))).astype(int) % size
        py = (yy[..., None] + np.round(s * np.sin(az))).astype(int) % size
        rise = (h[py, px] - h[..., None]) / s
        horizon = np.maximum(horizon, rise.reshape(size * size, -1))
    return 1.0 / (1.0 + np.exp(-(tan_el[None, :] - horizon) * 6.0))


def ggx_lobe(nt: np.ndarray, wi: np.ndarray, wo: np.ndarray, hv: np.ndarray,
             cos_d: np.ndarray, kd: np.ndarray, rough: float, f0: float, ks: float,
             tint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One material's BRDF (V, L, t, 3) at texels of normals ``nt`` (t, 3), for views
    ``wo`` (V, 3) and lights ``wi`` (L, 3) with half vectors ``hv`` (V, L, 3) and
    ``cos_d`` (V, L): Lambert ``kd`` plus a GGX lobe (Schlick–Smith G, Schlick F) of
    weight ``ks`` and colour ``tint``; and cos θi per texel and light (t, L)."""
    ni = np.clip(nt @ wi.T, 0, None)  # (t, L)
    no = np.clip(nt @ wo.T, 1e-3, None)  # (t, V)
    nh = np.clip(np.einsum("tk,vlk->vlt", nt, hv), 0, 1)
    a2 = rough ** 2
    D = a2 / (np.pi * (nh**2 * (a2 - 1) + 1) ** 2)
    k = rough / 2
    G = (ni / (ni * (1 - k) + k)).T[None, :, :] * (no / (no * (1 - k) + k)).T[:, None, :]
    F = f0 + (1 - f0) * (1 - cos_d) ** 5
    spec = ks * D * G * F[..., None] / (4 * ni.T[None] * no.T[:, None, :] + 1e-6)
    return kd[None, None, None, :] / np.pi + spec[..., None] * tint, ni


def make_btf(
    views: int = 16, lights: int = 16, size: int = 32, n_materials: int = 12, seed: int = 0,
    theta_max: float = 75.0,
) -> BTF:
    rng = np.random.default_rng(seed)
    wo = hemisphere(views, theta_max, 0.0)
    wi = hemisphere(lights, theta_max, 1.0)
    T = size * size
    # material patches: nearest of random sites (periodic), with jitter
    sites = rng.random((n_materials * 3, 2)) * size
    yy, xx = np.mgrid[0:size, 0:size]
    d = np.stack([xx.ravel(), yy.ravel()], 1)[:, None, :] - sites[None]
    d = (d + size / 2) % size - size / 2
    material = (np.argmin((d**2).sum(-1), axis=1) % n_materials).astype(np.int64)
    kd = rng.uniform(0.02, 0.7, (n_materials, 3))
    rough = np.exp(rng.uniform(np.log(0.04), np.log(0.35), n_materials))
    f0 = rng.uniform(0.02, 0.9, n_materials) ** 2
    tint = rng.uniform(0.5, 1.0, (n_materials, 3))
    tint[rng.random(n_materials) < 0.6] = 1.0  # dielectrics: white highlights
    ks = rng.uniform(0.2, 1.0, n_materials)
    # mesostructure normals from the height field
    h = _height_field(size, rng)
    gy, gx = np.gradient(h)
    n = np.stack([-gx.ravel() * 0.5, -gy.ravel() * 0.5, np.ones(T)], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    vis_i = _visibility(h, wi)  # (T, L)
    vis_o = _visibility(h, wo)  # (T, V)
    X = np.zeros((views, lights, T, 3))
    hv = wo[:, None, :] + wi[None, :, :]
    hv /= np.linalg.norm(hv, axis=2, keepdims=True)  # (V, L, 3)
    cos_d = np.clip(np.einsum("vlk,lk->vl", hv, wi), 0, 1)
    for m in range(n_materials):
        sel = np.nonzero(material == m)[0]
        brdf, ni = ggx_lobe(n[sel], wi, wo, hv, cos_d, kd[m], rough[m], f0[m], ks[m], tint[m])
        shade = (ni * vis_i[sel]).T[None, :, :] * vis_o[sel].T[:, None, :]
        X[:, :, sel, :] = brdf * shade[..., None]
    return BTF(X=X, wo=wo, wi=wi, material=material, normal=n)


SIZES = {
    "tiny": dict(views=8, lights=8, size=16, n_materials=6),
    "small": dict(views=16, lights=16, size=32, n_materials=12),
    "medium": dict(views=16, lights=16, size=48, n_materials=16),
    "large": dict(views=24, lights=24, size=64, n_materials=24),
}
