"""A procedural SVBRDF and a dome-like capture of it, independent of any renderer.

Materials are Lambert plus one specular lobe: normalised Blinn-Phong, GGX with
Schlick Fresnel, or anisotropic GGX (tangent +x). The texture assigns them to
square patches in a random (non-local) arrangement, with a little per-texel
albedo variation. An "image" is one light and one camera direction in the
rig frame; each texel sees it through its own tilted local frame, so
directions are irregular per texel, as on a curved object.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fitting.samples import Samples

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Material:
    kd: tuple[float, float, float]
    ks: tuple[float, float, float]
    lobe: str  # "blinn", "ggx", "aniso"
    rough: float = 0.2  # GGX alpha, or Blinn exponent when lobe == "blinn"
    rough_y: float = 0.2  # anisotropic GGX alpha along y


PLASTIC = Material((0.55, 0.12, 0.08), (0.35, 0.35, 0.35), "blinn", 30.0)
METAL = Material((0.06, 0.08, 0.12), (0.7, 0.6, 0.4), "ggx", 0.25)
PAINT = Material((0.15, 0.4, 0.2), (0.25, 0.25, 0.3), "ggx", 0.4)
BRUSHED = Material((0.08, 0.08, 0.09), (0.8, 0.8, 0.85), "aniso", 0.1, 0.45)


def lobe(m: Material, wi: F64, wo: F64) -> F64:
    h = wi + wo
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    cos_h = np.clip(h[:, 2], 0.0, 1.0)
    cos_d = np.clip((wi * h).sum(1), 0.0, 1.0)
    fresnel = 0.04 + 0.96 * (1.0 - cos_d) ** 5
    if m.lobe == "blinn":
        return (m.rough + 2) / (8 * np.pi) * cos_h**m.rough
    if m.lobe == "ggx":
        a2 = m.rough**2
        d = a2 / (np.pi * (cos_h**2 * (a2 - 1) + 1) ** 2)
    else:
        ax, ay = m.rough, m.rough_y
        d = 1.0 / (np.pi * ax * ay * ((h[:, 0] / ax) ** 2 + (h[:, 1] / ay) ** 2 + h[:, 2] ** 2) ** 2)
    return d * (0.25 + fresnel)


@dataclass(frozen=True)
class Scene:
    materials: tuple[Material, ...]
    label: NDArray[np.int64]  # (T,)
    tint: F64  # (T,) albedo scale
    frames: F64  # (T, 3, 3) rows: local x, y, z in the rig frame

    @property
    def n_texels(self) -> int:
        return int(self.label.shape[0])

    def brdf(self, texel: NDArray[np.int64], wi: F64, wo: F64) -> F64:
        out = np.zeros((texel.shape[0], 3))
        for j, m in enumerate(self.materials):
            sel = self.label[texel] == j
            if not sel.any():
                continue
            spec = lobe(m, wi[sel], wo[sel])
            out[sel] = (
                np.asarray(m.kd) / np.pi * self.tint[texel[sel], None]
                + np.asarray(m.ks) * spec[:, None]
            )
        return out

    def value(self, texel: NDArray[np.int64], wi: F64, wo: F64) -> F64:
        return self.brdf(texel, wi, wo) * np.maximum(wi[:, 2], 0.0)[:, None]


def make_scene(
    materials: tuple[Material, ...], side: int, patch: int, rng: np.random.Generator, tilt: float = 0.35
) -> Scene:
    """``side × side`` texels in ``patch``-wide squares of random materials, tilted normals."""
    cells = side // patch
    cell_label = np.arange(cells * cells) % len(materials)
    rng.shuffle(cell_label)
    y, x = np.divmod(np.arange(side * side), side)
    label = cell_label[(y // patch) * cells + (x // patch)].astype(np.int64)
    tint = 1.0 + 0.05 * rng.standard_normal(side * side)
    # local frames: normals tilted by up to `tilt` radians, tangent kept near +x
    t = side * side
    theta = tilt * np.sqrt(rng.random(t))
    phi = 2 * np.pi * rng.random(t)
    n = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    tx = np.array([1.0, 0.0, 0.0]) - n[:, :1] * n[:, 0:1]
    tx /= np.linalg.norm(tx, axis=1, keepdims=True)
    ty = np.cross(n, tx)
    return Scene(materials, label, tint, np.stack([tx, ty, n], axis=1))


def hemisphere(rng: np.random.Generator, n: int, min_z: float = 0.1) -> F64:
    z = min_z + (1 - min_z) * rng.random(n)
    phi = 2 * np.pi * rng.random(n)
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def images(
    rng: np.random.Generator, n: int, *, specular: float = 0.5, coaxial: bool = False
) -> tuple[F64, F64]:
    """Light and camera directions (rig frame) of ``n`` images.

    A fraction ``specular`` has the camera near the mirror direction of the
    light; ``coaxial`` puts the light within ~3° of the camera.
    """
    cam = hemisphere(rng, n, 0.3)
    if coaxial:
        light = cam + 0.05 * rng.standard_normal((n, 3))
    else:
        light = hemisphere(rng, n, 0.3)
        spec = rng.random(n) < specular
        mirror = light * np.array([-1.0, -1.0, 1.0]) + 0.25 * rng.standard_normal((n, 3))
        cam[spec] = mirror[spec]
    cam[:, 2] = np.abs(cam[:, 2])
    light[:, 2] = np.abs(light[:, 2])
    cam /= np.linalg.norm(cam, axis=1, keepdims=True)
    light /= np.linalg.norm(light, axis=1, keepdims=True)
    return light, cam


@dataclass(frozen=True)
class Capture:
    samples: Samples
    image: NDArray[np.int64]  # (N,) image index of each sample
    clean: F64  # (N, 3) noiseless values


def capture(
    scene: Scene,
    light: F64,
    cam: F64,
    rng: np.random.Generator,
    *,
    visible: float = 1.0,
    noise: float = 0.0,
) -> Capture:
    """Samples of every (image, texel) where the texel sees light and camera.

    ``visible`` drops a random share of pairs (occlusion); ``noise`` is the
    Gaussian noise std as a fraction of the RMS of the clean values.
    """
    t = scene.n_texels
    img, tex = np.meshgrid(np.arange(light.shape[0]), np.arange(t), indexing="ij")
    img, tex = img.ravel(), tex.ravel()
    fr = scene.frames[tex]
    wi = np.einsum("nij,nj->ni", fr, light[img])
    wo = np.einsum("nij,nj->ni", fr, cam[img])
    keep = (wi[:, 2] > 0.05) & (wo[:, 2] > 0.05) & (rng.random(img.shape[0]) < visible)
    img, tex, wi, wo = img[keep], tex[keep], wi[keep], wo[keep]
    order = np.lexsort((img, tex))  # sorted by texel, as the sample store is
    img, tex, wi, wo = img[order], tex[order], wi[order], wo[order]
    clean = scene.value(tex, wi, wo)
    sigma = noise * float(np.sqrt(np.mean(clean**2)))
    noisy = clean + sigma * rng.standard_normal(clean.shape)
    return Capture(Samples.from_arrays(tex, wi, wo, noisy), img.astype(np.int64), clean)


def split_images(cap: Capture, held_out: NDArray[np.int64]) -> tuple[Capture, Capture]:
    """Training and held-out captures: whole images held out."""
    out = np.isin(cap.image, held_out)
    parts = []
    for sel in (~out, out):
        parts.append(Capture(cap.samples.take(sel), cap.image[sel], cap.clean[sel]))
    return parts[0], parts[1]
