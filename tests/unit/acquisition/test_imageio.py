from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from acquisition.imageio import (
    ResponseCurve,
    inspect_image,
    linear_to_srgb,
    merge_brackets,
    read_image,
    srgb_to_linear,
    write_exr,
    write_ldr,
)
from acquisition.manifest import Problem


def _rgb(h: int = 24, w: int = 32, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0, 4, size=(h, w, 3)).astype(np.float32)


def test_exr_roundtrip_keeps_rgb_order_and_rows(tmp_path: Path) -> None:
    img = _rgb()
    img[0, 0] = (1.0, 2.0, 3.0)
    write_exr(tmp_path / "a.exr", img)
    back = read_image(tmp_path / "a.exr")
    assert back.dtype == np.float32 and back.shape == (24, 32, 3)
    np.testing.assert_array_equal(back, img)
    write_exr(tmp_path / "h.exr", img, half=True)
    np.testing.assert_allclose(read_image(tmp_path / "h.exr"), img, rtol=1e-3)


def test_truncated_exr_is_a_problem_not_a_trace(tmp_path: Path) -> None:
    write_exr(tmp_path / "a.exr", _rgb(64, 64))
    data = (tmp_path / "a.exr").read_bytes()
    for name, cut in (("half.exr", len(data) // 2), ("tail.exr", len(data) - 10),
                      ("head.exr", 20)):
        (tmp_path / name).write_bytes(data[:cut])
        problems = inspect_image(tmp_path / name, (64, 64), file=f"images/{name}",
                                 field="images[0].file")
        assert len(problems) == 1, name
        p = problems[0]
        assert (p.file, p.field) == (f"images/{name}", "images[0].file")
        assert p.reason.startswith("not a readable EXR file (truncated or corrupt)")


def test_nan_and_inf_are_counted(tmp_path: Path) -> None:
    img = _rgb()
    img[1, 2, 0] = np.nan
    img[3, 4, :] = np.nan
    img[5, 6, 1] = np.inf
    write_exr(tmp_path / "n.exr", img)
    assert inspect_image(tmp_path / "n.exr", (32, 24), file="n.exr") == [
        Problem(file="n.exr", field="file", reason="2 pixel(s) with NaN and 1 with Inf (of 768)")]


def test_wrong_size_png(tmp_path: Path) -> None:
    write_ldr(tmp_path / "a.png", np.zeros((24, 32, 3), np.int64))
    assert inspect_image(tmp_path / "a.png", (64, 48), file="a.png", sensor="cam") == [
        Problem(file="a.png", field="file",
                reason="image is 32×24 pixels but sensor 'cam' is 64×48")]
    assert inspect_image(tmp_path / "a.png", (32, 24)) == []


def test_16bit_png_and_8bit_jpeg(tmp_path: Path) -> None:
    codes = np.random.default_rng(1).integers(0, 65536, size=(10, 12, 3))
    write_ldr(tmp_path / "a.png", codes, bits=16)
    assert inspect_image(tmp_path / "a.png", (12, 10)) == []
    got = read_image(tmp_path / "a.png")
    np.testing.assert_allclose(got, codes / 65535.0, atol=1e-6)
    write_ldr(tmp_path / "b.jpg", codes // 256, bits=8)
    assert inspect_image(tmp_path / "b.jpg", (12, 10)) == []
    assert read_image(tmp_path / "b.jpg").shape == (10, 12, 3)


def test_float_tiff_and_garbage_are_rejected(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "f.tiff"), np.zeros((4, 4, 3), np.float32))
    (p,) = inspect_image(tmp_path / "f.tiff")
    assert "must be 8 or 16 bit" in p.reason
    (tmp_path / "g.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    (p,) = inspect_image(tmp_path / "g.png")
    assert p.reason.startswith("OpenCV cannot decode this .png file")
    (p,) = inspect_image(tmp_path / "missing.exr")
    assert p.reason == "file is missing"


def test_srgb_and_response_curve_linearisation(tmp_path: Path) -> None:
    x = np.linspace(0, 1, 101, dtype=np.float32)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-6)
    curve = ResponseCurve.synthetic()
    curve.to_file(tmp_path / "r.csv")
    again = ResponseCurve.from_file(tmp_path / "r.csv")
    np.testing.assert_allclose(again.linear, curve.linear, rtol=1e-8)
    lin = np.random.default_rng(2).uniform(0, 1, size=(16, 16, 3))
    codes = curve.encode(lin)
    write_ldr(tmp_path / "c.png", codes)
    back = read_image(tmp_path / "c.png", encoding="response_curve", response=again)
    # quantisation: one code step of the curve at most
    step = np.diff(curve.linear, axis=0).max()
    assert np.abs(back - lin).max() <= step


def test_merge_brackets_recovers_radiance() -> None:
    curve = ResponseCurve.synthetic()
    radiance = np.random.default_rng(3).uniform(0.01, 6.0, size=(32, 32, 3))
    times = [1 / 16, 1 / 4, 1.0]
    lin = [curve.linearise(curve.encode(np.clip(radiance * t, 0, 1))) for t in times]
    merged = merge_brackets(lin, times)
    rel = np.abs(merged - radiance) / radiance
    assert np.median(rel) < 0.01 and rel.max() < 0.1
