"""The browser viewer tests' scene and comparisons (tests/e2e/test_viewer*.py).

A 10 cm planar quad (z = 0, normal +z) seen by a fixed camera into a small render target;
the reference of a displayed pixel is ``acquisition.relight.relight_rays`` with the
model's ``predict`` through the pixel centres of the viewer's camera, then the viewer's
display transform ``sRGB(clamp(2^EV · L, 0, 1))``. :func:`check_local_values` holds the
viewer's CPU evaluation (``atlas.localValue``) to the model's ``predict``;
:func:`check_pixels` holds its GPU pixels to the reference.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from acquisition.relight import Surface, relight_rays

HALF = 0.05  # the quad is 10 cm square, in z = 0, normal +z
SIZE = (40, 30)  # render target W, H
EYE = np.array([0.02, -0.06, 0.08])
TARGET = np.zeros(3)
FOVY = 50.0
EV = -1.0
LIGHTS = [np.array([-0.02, 0.05, 0.08]), np.array([0.08, 0.05, 0.04])]
INTENSITY = np.array([0.01, 0.009, 0.008])
SUB = 1 / 32  # pixels: the sub-pixel displacement the comparison allows (check_pixels)


def pixel_rays(eye: np.ndarray, target: np.ndarray, fovy: float, w: int, h: int,
               shift: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Rays through the pixel centres (rows top to bottom), moved by ``shift`` pixels
    (right, down), of the viewer's perspective camera (z up, vertical field of view
    ``fovy``)."""
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    th = math.tan(math.radians(fovy) / 2)
    px, py = np.meshgrid(np.arange(w) + 0.5 + shift[0], np.arange(h) + 0.5 + shift[1])
    x = (2 * px / w - 1) * th * w / h
    y = (1 - 2 * py / h) * th
    d = f[None, :] + x.reshape(-1, 1) * r[None, :] + y.reshape(-1, 1) * u[None, :]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(eye, d.shape).copy(), d


def srgb(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0), 1 / 2.4) - 0.055)


def expected(surface: Surface, model: Any, light: np.ndarray,
             shift: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Displayed values (H, W, 3) and the interior-hit mask (centre and 4 neighbours hit)."""
    w, h = SIZE
    o, d = pixel_rays(EYE, TARGET, FOVY, w, h, shift)
    radiance = relight_rays(surface, o, d, light, INTENSITY, model.predict).reshape(h, w, 3)
    # hit: the ray meets the quad's plane inside it
    t = -o[:, 2] / d[:, 2]
    p = o + t[:, None] * d
    hit = ((np.abs(p[:, 0]) < HALF) & (np.abs(p[:, 1]) < HALF)).reshape(h, w)
    inner = hit.copy()
    inner[1:] &= hit[:-1]
    inner[:-1] &= hit[1:]
    inner[:, 1:] &= hit[:, :-1]
    inner[:, :-1] &= hit[:, 1:]
    return srgb(np.clip(radiance * 2.0**EV, 0.0, 1.0)), inner


def open_viewer(page: Any, url: str) -> None:
    page.goto(url, wait_until="domcontentloaded")
    page.wait_for_function("window.viewer && (window.viewer.ready || window.viewer.error)",
                           timeout=60_000)
    assert page.evaluate("window.viewer.error") is None


def set_camera(page: Any) -> None:
    """The render target SIZE, the camera EYE → TARGET (FOVY) and the exposure EV."""
    w, h = SIZE
    page.evaluate("([w, h, e, t, f, ev]) => { window.viewer.resize(w, h);"
                  " window.viewer.set({camera: {eye: e, target: t, fovy: f}, exposure: ev}); }",
                  [w, h, EYE.tolist(), TARGET.tolist(), FOVY, EV])


def render(page: Any, light: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The float target's and the 8-bit canvas' RGB (H, W, 3) lit from ``light``."""
    w, h = SIZE
    page.evaluate("([l, i]) => { window.viewer.set({light: {position: l, intensity: i}});"
                  " window.viewer.renderOnce(); }", [light.tolist(), INTENSITY.tolist()])
    flt = np.asarray(page.evaluate("window.viewer.readFloat()"), dtype=np.float64)
    u8 = np.asarray(page.evaluate("window.viewer.readPixels()"), dtype=np.float64)
    return flt.reshape(h, w, 4)[..., :3], u8.reshape(h, w, 4)[..., :3]


def local_pairs(n: int = 1000, seed: int = 8) -> tuple[np.random.Generator, np.ndarray, np.ndarray]:
    """``n`` random unit (ωi, ωo) in the upper hemisphere of a local frame, the first 50 with
    θh = 0 (ωi = ωo) and the next 50 grazing; and the generator, for drawing texels after."""
    rng = np.random.default_rng(seed)
    wi, wo = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]), np.abs(wo[:, 2])
    wo[:50] = wi[:50]
    wi[50:100, 2] *= 1e-3
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    return rng, wi, wo


def check_local_values(page: Any, model: Any, n_texels: int, n: int = 1000) -> float:
    """The loaded material's CPU evaluation (``atlas.localValue``, the module the shader's
    GLSL sits in) against ``model.predict`` at ``n`` random (texel, ωi, ωo) of
    :func:`local_pairs` (θh = 0 and grazing pairs included), local frame. The package is
    float32 (~1e-7 relative): 1e-4 of the largest value is the bound. Returns the error,
    relative to the largest value."""
    rng, wi, wo = local_pairs(n)
    tex = rng.integers(0, n_texels, n)
    js = np.asarray(page.evaluate(
        "([t, wi, wo]) => t.map((x, k) => window.viewer.atlas.localValue(x, wi[k], wo[k]))",
        [tex.tolist(), wi.tolist(), wo.tolist()]))
    want = model.predict(tex, wi, wo)
    rel = float(np.abs(js - want).max() / np.abs(want).max())
    assert rel < 1e-4, f"JS CPU evaluation off by {rel:.2g} (relative to the largest value)"
    return rel


def check_pixels(page: Any, surface: Surface, model: Any, label: str
                 ) -> tuple[list[np.ndarray], np.ndarray]:
    """The viewer's pixels of a model whose value has kinks (piecewise linear in warped
    angles, a cusp at the mirror direction: ssf, the dense models' directional part) against
    :func:`expected`, under each of LIGHTS. The rasteriser's sub-pixel vertex snapping moves
    a pixel by a fraction of a pixel, which near a cusp changes its value by far more than
    float32 shading does: so each pixel is held to 5e-4 plus how far the reference moves
    within ±SUB px (``spread``), the pixels where the reference is smooth (spread < 5e-4,
    more than half of the interior) to 1e-3 flat, and the 8-bit canvas there to 1 level.
    Returns the float frames, one per light, and the interior mask."""
    w, h = SIZE
    shown = []
    inner = np.zeros((h, w), bool)
    for light in LIGHTS:
        want_px, inner = expected(surface, model, light)
        # most of the target is the quad's interior, and not clipped: values are compared
        assert inner.sum() > 0.4 * w * h and (want_px[inner] < 0.98).mean() > 0.95
        flt, u8 = render(page, light)
        spread = np.zeros_like(want_px)
        for shift in ((SUB, 0.0), (-SUB, 0.0), (0.0, SUB), (0.0, -SUB)):
            spread = np.maximum(spread, np.abs(expected(surface, model, light, shift)[0] - want_px))
        err = np.abs(flt - want_px)
        smooth = inner & (spread.max(axis=2) < 5e-4)
        excess = (err - spread)[inner]
        print(f"{label} light {light}: float max |err| {err[inner].max():.2g}, median "
              f"{np.median(err[inner]):.2g} over {inner.sum()} pixels; smooth ({smooth.sum()}) "
              f"max {err[smooth].max():.2g}; beyond the spread {excess.max():.2g}")
        assert smooth.sum() > 0.5 * inner.sum()
        assert err[smooth].max() < 1e-3, f"float target off by {err[smooth].max():.2g}"
        assert excess.max() < 5e-4, f"float target off by {excess.max():.2g} beyond the " \
            f"sub-pixel spread (light {light})"
        err8 = np.abs(u8 - np.round(255 * want_px))[smooth]
        assert err8.max() <= 1, f"8-bit canvas off by {err8.max()} levels (light {light})"
        shown.append(flt)
    return shown, inner
