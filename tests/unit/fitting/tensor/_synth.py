"""Synthetic ground truth for the tensor-model tests (no data files)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fitting.tensor.cp import cp_to_tensor
from fitting.tensor.tucker import tucker_to_tensor

Array = NDArray[np.float64]


def low_rank_tucker(shape: tuple[int, ...], ranks: tuple[int, ...], seed: int) -> Array:
    """Random orthonormal factors, core with a well-conditioned spectrum."""
    rng = np.random.default_rng(seed)
    core = rng.standard_normal(ranks) + 2.0
    factors = [np.linalg.qr(rng.standard_normal((s, r)))[0] for s, r in zip(shape, ranks, strict=True)]
    return tucker_to_tensor(core, factors)


def low_rank_cp(shape: tuple[int, ...], rank: int, seed: int) -> Array:
    rng = np.random.default_rng(seed)
    factors = [rng.standard_normal((s, rank)) for s in shape]
    return cp_to_tensor(rng.uniform(1.0, 2.0, rank), factors)


def clustered(shape_other: tuple[int, int, int], sizes: list[int], rank: int, seed: int) -> Array:
    """(V, L, texel, C) tensor whose texels come from ``len(sizes)`` unrelated low-rank models."""
    rng = np.random.default_rng(seed)
    parts = []
    for n in sizes:
        core = rng.standard_normal((rank,) * 4)
        fac = [rng.standard_normal((n, rank))] + [rng.standard_normal((s, rank)) for s in shape_other]
        parts.append(tucker_to_tensor(core, fac))
    X = np.concatenate(parts, axis=0)[rng.permutation(sum(sizes))]
    return np.ascontiguousarray(np.moveaxis(X, 0, 2))


def hemisphere(n: int, theta_max_deg: float, seed: int) -> Array:
    """``n`` unit directions on a spiral over the hemisphere up to ``theta_max``."""
    i = np.arange(n) + 0.5
    cmin = np.cos(np.radians(theta_max_deg))
    z = 1.0 - (1.0 - cmin) * i / n
    phi = i * np.pi * (3.0 - np.sqrt(5.0)) + seed
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def half_diff_brdf(V: int, L: int, texels: int, seed: int) -> tuple[Array, Array, Array]:
    """BRDF × cos θi tensor (V, L, texels, 3) of a few materials that depend on (θh, θd) only.

    Returns ``(X, wo, wi)``; the lobes are Blinn-Phong-like with a Schlick Fresnel.
    """
    rng = np.random.default_rng(seed)
    wo = hemisphere(V, 80.0, 0)
    wi = hemisphere(L, 80.0, 1)
    h = wo[:, None] + wi[None]
    h /= np.linalg.norm(h, axis=2, keepdims=True)
    cos_h = h[..., 2]
    cos_d = np.einsum("vlk,lk->vl", h, wi)
    n_mat = 3
    kd = rng.uniform(0.1, 0.6, (n_mat, 3))
    ks = rng.uniform(0.2, 1.0, (n_mat, 1)) * np.ones((1, 3))
    expo = np.array([20.0, 60.0, 150.0])
    f0 = np.array([0.04, 0.1, 0.5])
    mat = rng.integers(0, n_mat, texels)
    scale = rng.uniform(0.7, 1.3, texels)
    X = np.zeros((V, L, texels, 3))
    for m in range(n_mat):
        lobe = (expo[m] + 2) / (2 * np.pi) * cos_h ** expo[m]
        fres = f0[m] + (1 - f0[m]) * (1 - cos_d) ** 5
        brdf = kd[m][None, None, :] / np.pi + (ks[m] * (lobe * fres)[..., None])
        sel = mat == m
        X[:, :, sel, :] = (brdf * wi[None, :, 2, None])[:, :, None, :] * scale[sel][None, None, :, None]
    return X, wo, wi


def grazing_mask(wo: Array, wi: Array, shape: tuple[int, ...], theta_deg: float = 60.0) -> NDArray[np.bool_]:
    """Observed where both θo and θi are below ``theta_deg`` (broadcast to ``shape``)."""
    c = np.cos(np.radians(theta_deg))
    ok = (wo[:, 2] > c)[:, None] & (wi[:, 2] > c)[None, :]
    return np.broadcast_to(ok.reshape(ok.shape + (1,) * (len(shape) - 2)), shape).copy()


def local_frames(normal: Array) -> Array:
    """Rotations ``R[t]`` (T, 3, 3) taking ``normal[t]`` to +z (minimal rotation)."""
    n = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    a = np.cross(n, [0.0, 0.0, 1.0])
    K = np.zeros((len(n), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    K -= K.transpose(0, 2, 1)
    return np.eye(3)[None] + K + (K @ K) / np.maximum(1.0 + n[:, 2], 1e-12)[:, None, None]


def local_frame_brdf(
    V: int, L: int, texels: int, seed: int, tilt_deg: float = 20.0
) -> tuple[Array, Array, Array, Array, Array]:
    """BRDF × cos θi tensor (V, L, texels, 3) on texels with their own normals.

    Each texel has a normal tilted up to ``tilt_deg`` from the plane's +z and one
    of three Blinn-Phong + Schlick materials evaluated in its *local* frame, so
    the tensor is not a function of the global half/difference angles. Returns
    ``(X, wo, wi, wo_local (V, T, 3), wi_local (L, T, 3))``; ``wo``/``wi`` in the
    plane's frame.
    """
    rng = np.random.default_rng(seed)
    wo = hemisphere(V, 80.0, 0)
    wi = hemisphere(L, 80.0, 1)
    tilt = np.radians(tilt_deg) * np.sqrt(rng.random(texels))
    az = rng.uniform(0, 2 * np.pi, texels)
    normal = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], axis=1)
    R = local_frames(normal)
    wo_l = np.einsum("tij,vj->vti", R, wo)
    wi_l = np.einsum("tij,lj->lti", R, wi)
    h = wo_l[:, None] + wi_l[None]  # (V, L, T, 3)
    h /= np.linalg.norm(h, axis=3, keepdims=True)
    cos_h = np.clip(h[..., 2], 0, 1)
    cos_d = np.clip(np.einsum("vltk,ltk->vlt", h, wi_l), 0, 1)
    cos_i = np.clip(wi_l[..., 2], 0, None)[None]  # (1, L, T)
    kd = rng.uniform(0.1, 0.6, (3, 3))
    ks = rng.uniform(0.2, 1.0, 3)
    expo = np.array([20.0, 60.0, 150.0])
    f0 = np.array([0.04, 0.1, 0.5])
    mat = rng.integers(0, 3, texels)
    scale = rng.uniform(0.7, 1.3, texels)
    lobe = (expo[mat] + 2) / (2 * np.pi) * cos_h ** expo[mat]
    fres = f0[mat] + (1 - f0[mat]) * (1 - cos_d) ** 5
    brdf = kd[mat][None, None] / np.pi + (ks[mat] * lobe * fres)[..., None]
    X = brdf * (cos_i * scale[None, None])[..., None]
    return X, wo, wi, wo_l, wi_l
