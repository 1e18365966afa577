"""A glTF lobe per texel as glTF 2.0 binary (GLB): the registered mesh with baseColor and
metallicRoughness textures laid out on its UV atlas (docs/material-format.md, "GLB"). The
lobe is the GGX the ``export`` job fits to a relightable material's predictions
(``fitting/ggx_approx.py``).

glTF's metallic-roughness model has, per texel, a diffuse colour ``baseColor·(1 − m)`` and a
Schlick F0 ``0.04·(1 − m) + baseColor·m`` with F90 = 1, and the same perceptual roughness
(``α = r²``). From a texel's diffuse albedo ``a``, F0 ``b`` (per channel) and roughness ``r``:

* roughness = ``r`` (the same convention);
* metallic ``m`` solves the luminance equation ``F0(m) = b`` with ``baseColor = a + b −
  0.04(1 − m)``, i.e. ``0.04 m² + (A + B − 0.08) m − (B − 0.04) = 0`` (A, B luminances of
  a, b), clipped to [0, 1]: 0 for dielectric F0 ≤ 0.04;
* baseColor = ``clip(a + b − 0.04(1 − m), 0, 1)`` per channel;
* F90 is dropped (glTF's is 1).

Texture pixels that are no texel are filled from the nearest texel (so filtering at chart
edges does not blend in black). Colours are sRGB-encoded (glTF baseColor is sRGB); the
metallicRoughness texture is linear (G = roughness, B = metallic).
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np
from numpy.typing import NDArray

from acquisition.registration.geometry import Mesh
from acquisition.texels import TexelMap

F64 = NDArray[np.float64]
LUMA = np.array([0.2126, 0.7152, 0.0722])


def metallic_roughness(diffuse: F64, f0: F64, roughness: F64) -> tuple[F64, F64, F64]:
    """(baseColor (T, 3) linear, metallic (T,), roughness (T,)) from the microfacet maps."""
    a = np.asarray(diffuse, dtype=np.float64) @ LUMA
    b = np.asarray(f0, dtype=np.float64) @ LUMA
    p = a + b - 0.08
    m = (-p + np.sqrt(np.maximum(p * p + 0.16 * (b - 0.04), 0.0))) / 0.08
    m = np.clip(np.where(b <= 0.04, 0.0, m), 0.0, 1.0)
    base = np.clip(diffuse + f0 - 0.04 * (1.0 - m[:, None]), 0.0, 1.0)
    return base, m, np.clip(np.asarray(roughness, dtype=np.float64), 0.0, 1.0)


def _srgb(x: F64) -> F64:
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0), 1 / 2.4) - 0.055)


def _atlas(texels: TexelMap, values: F64) -> NDArray[np.uint8]:
    """Per-texel values (T, 3) in [0, 1] on the atlas, empty pixels from the nearest texel."""
    from scipy.ndimage import distance_transform_edt

    h, w = texels.resolution
    img = texels.image(values.astype(np.float64))
    empty = np.ones((h, w), dtype=bool)
    empty[texels.ij[:, 0], texels.ij[:, 1]] = False
    if empty.any() and (~empty).any():
        _, (ri, ci) = distance_transform_edt(empty, return_indices=True)
        img = img[ri, ci]
    return np.asarray(np.round(np.clip(img, 0, 1) * 255), dtype=np.uint8)


def glb_bytes(mesh: Mesh, texels: TexelMap, arrays: dict[str, Any]) -> bytes:
    """The GLB of a lobe's per-texel arrays (``diffuse``, ``specular`` (F0), ``roughness``)."""
    from acquisition.relight import encode_png

    if mesh.triangle_uvs is None:
        raise ValueError("the registered mesh has no UVs")
    base, metal, rough = metallic_roughness(np.asarray(arrays["diffuse"], np.float64),
                                            np.asarray(arrays["specular"], np.float64),
                                            np.asarray(arrays["roughness"], np.float64))
    base_png = encode_png(_atlas(texels, _srgb(base)))
    mr = np.stack([np.zeros_like(rough), rough, metal], axis=1)
    mr_png = encode_png(_atlas(texels, mr))
    # unindexed corners: UVs are per face corner in the PLY
    tri = mesh.triangles.reshape(-1)
    pos = mesh.vertices[tri].astype("<f4")
    nrm = mesh.vertex_normals[tri].astype("<f4")
    uv = mesh.triangle_uvs.reshape(-1, 2).astype("<f4").copy()
    uv[:, 1] = 1.0 - uv[:, 1]  # glTF: v down (image row 0 at v = 0)
    blobs = [pos.tobytes(), nrm.tobytes(), uv.tobytes(), base_png, mr_png]
    views, offset, binary = [], 0, b""
    for i, blob in enumerate(blobs):
        view: dict[str, Any] = {"buffer": 0, "byteOffset": offset, "byteLength": len(blob)}
        if i < 3:
            view["target"] = 34962  # ARRAY_BUFFER
        views.append(view)
        pad = (-len(blob)) % 4
        binary += blob + b"\0" * pad
        offset += len(blob) + pad
    n = int(pos.shape[0])
    doc = {
        "asset": {"version": "2.0", "generator": "matacq export"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "buffers": [{"byteLength": len(binary)}], "bufferViews": views,
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": n, "type": "VEC3",
             "min": pos.min(axis=0).tolist(), "max": pos.max(axis=0).tolist()},
            {"bufferView": 1, "componentType": 5126, "count": n, "type": "VEC3"},
            {"bufferView": 2, "componentType": 5126, "count": n, "type": "VEC2"}],
        "images": [{"bufferView": 3, "mimeType": "image/png"},
                   {"bufferView": 4, "mimeType": "image/png"}],
        "samplers": [{"magFilter": 9729, "minFilter": 9729, "wrapS": 33071, "wrapT": 33071}],
        "textures": [{"sampler": 0, "source": 0}, {"sampler": 0, "source": 1}],
        "materials": [{"name": "microfacet", "pbrMetallicRoughness": {
            "baseColorTexture": {"index": 0}, "metallicRoughnessTexture": {"index": 1},
            "baseColorFactor": [1, 1, 1, 1], "metallicFactor": 1, "roughnessFactor": 1}}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2},
                                    "material": 0, "mode": 4}]}],
    }
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A)
            + js + struct.pack("<II", len(binary), 0x004E4942) + binary)
