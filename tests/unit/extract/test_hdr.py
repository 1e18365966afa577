"""HDR merging of LDR brackets: the manifest's response curve and OpenCV Debevec."""

from __future__ import annotations

import numpy as np

from acquisition import hdr
from acquisition.imageio import ResponseCurve


def _stack(rng: np.random.Generator, times: tuple[float, ...]
           ) -> tuple[np.ndarray, ResponseCurve, list[np.ndarray]]:
    radiance = np.exp(rng.uniform(np.log(0.02), np.log(30.0), size=(64, 64, 3)))
    curve = ResponseCurve.synthetic()
    codes = [curve.encode(np.clip(radiance * t, 0, 1)).astype(np.uint8) for t in times]
    return radiance, curve, codes


def test_response_curve_merge_is_absolute() -> None:
    rng = np.random.default_rng(0)
    times = (1 / 64, 1 / 8, 1.0)
    radiance, curve, codes = _stack(rng, times)
    out = hdr.merge_response_curve(codes, times, 8, curve)
    ok = out.status == hdr.OK
    assert ok.mean() > 0.95
    rel = np.abs(out.radiance[ok] / radiance[ok] - 1)
    assert np.median(rel) < 0.02
    # a pixel saturated in every exposure is flagged
    sat = [np.full_like(c, 255) for c in codes]
    assert (hdr.merge_response_curve(sat, times, 8, curve).status == hdr.SATURATED).all()


def test_debevec_is_relative() -> None:
    rng = np.random.default_rng(1)
    times = (1 / 64, 1 / 16, 1 / 4, 1.0)
    radiance, _curve, codes = _stack(rng, times)
    resp = hdr.calibrate_debevec(codes, times)
    out = hdr.merge_debevec(codes, times, resp)
    ok = (out.status == hdr.OK) & (radiance > 0.05)
    assert ok.mean() > 0.8
    # monotone in the true radiance and right up to a global scale within a factor ~2
    # (OpenCV's Debevec response is an estimate: its log-slope error here is ~0.13)
    a, b = radiance[ok], out.radiance[ok]
    rank = np.corrcoef(np.argsort(np.argsort(a)), np.argsort(np.argsort(b)))[0, 1]
    assert rank > 0.97
    slope = np.polyfit(np.log(a), np.log(b), 1)[0]
    assert 0.75 < slope < 1.25


def test_linear_image_nan_is_invalid() -> None:
    x = np.ones((4, 4, 3), np.float32)
    x[0, 0, 1] = np.nan
    out = hdr.from_linear(x, 0.5, saturation=0.9)
    assert out.status[0, 0, 1] == hdr.INVALID and np.isfinite(out.radiance).all()
    assert (out.status[1:] == hdr.SATURATED).all() and out.radiance[1, 1, 0] == 2.0
