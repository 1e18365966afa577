"""Sample store round trip, chunking, held-out split, options."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from acquisition.extract import ExtractOptions, group_shots, holdout_split
from acquisition.samples_store import SampleStore, SampleStoreWriter, plan_chunks

from .conftest import Run


def _random_batch(rng: np.random.Generator, n: int, t: int, image: int) -> dict[str, np.ndarray]:
    wi = rng.normal(size=(n, 3))
    wi[:, 2] = np.abs(wi[:, 2])
    wo = rng.normal(size=(n, 3))
    wo[:, 2] = np.abs(wo[:, 2])
    return {"texel": rng.integers(0, t, n), "image": np.full(n, image),
            "wi": wi / np.linalg.norm(wi, axis=1, keepdims=True),
            "wo": wo / np.linalg.norm(wo, axis=1, keepdims=True),
            "value": rng.random((n, 3)), "weight": (rng.random(n) > 0.1).astype(np.float32)}


def test_round_trip_chunks_and_holdout(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    t = 500
    batches = [_random_batch(rng, int(rng.integers(50, 400)), t, i) for i in range(7)]
    w = SampleStoreWriter(tmp_path / "s.zarr", t, holdout_images=[2, 5], chunk_texels=64,
                          chunk_samples=300)
    for b in batches:
        w.append(**b)
    store = w.finish(attrs={"note": "x"})
    assert not list(tmp_path.glob(".s.zarr.runs-*"))  # scratch runs removed
    store = SampleStore.open(tmp_path / "s.zarr")
    allc = {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}
    order = np.lexsort((allc["image"], allc["texel"]))  # by texel, then batch order
    s, img = store.read_all()
    assert len(s) == store.n_samples == order.size
    np.testing.assert_array_equal(s.texel, allc["texel"][order])
    np.testing.assert_array_equal(img, allc["image"][order])
    for k in ("wi", "wo", "value", "weight"):
        np.testing.assert_allclose(getattr(s, k), allc[k][order].astype(np.float32))
    off = store.texel_offsets
    assert off.shape == (t + 1,) and off[-1] == len(s)
    np.testing.assert_array_equal(np.diff(off), np.bincount(allc["texel"], minlength=t))
    # chunks tile the texels and the samples; ≤ limits unless one texel is bigger
    ch = store.chunks()
    assert ch[0].texel_lo == 0 and ch[-1].texel_hi == t and ch[-1].sample_hi == len(s)
    for a, b in zip(ch, ch[1:], strict=False):
        assert a.texel_hi == b.texel_lo and a.sample_hi == b.sample_lo
    for c in ch:
        assert c.texel_hi - c.texel_lo <= 64
        assert c.sample_hi - c.sample_lo <= 300 or c.texel_hi - c.texel_lo == 1
        part, pimg = store.read_chunk(ch.index(c))
        assert ((part.texel >= c.texel_lo) & (part.texel < c.texel_hi)).all()
    val, vimg = store.read_all(holdout=True)
    tr, timg = store.read_all(holdout=False)
    assert set(np.unique(vimg)) == {2, 5} and not np.isin(timg, [2, 5]).any()
    assert len(val) + len(tr) == len(s)
    # read chunk by chunk and filtered as it goes: the same rows as filtering the whole
    for holdout in (None, True, False):
        got, gimg = store.read_all(holdout=holdout, weighted=True)
        keep = s.weight > 0
        if holdout is not None:
            keep &= np.isin(img, [2, 5]) == holdout
        want = s.take(keep)
        for k in ("texel", "wi", "wo", "value", "weight"):
            np.testing.assert_array_equal(getattr(got, k), getattr(want, k))
        np.testing.assert_array_equal(gimg, img[keep])
        assert got.texel.dtype == np.int64 and (got.weight > 0).all()
    assert store.holdout_images == [2, 5] and store.attrs["note"] == "x"
    st = store.stats
    assert st["n_samples"] == len(s) and st["n_holdout"] == len(val)
    assert st["n_weighted"] == int((s.weight > 0).sum())
    assert st["samples_per_texel"]["min"] == int(np.diff(off).min())


def test_plan_chunks_limits() -> None:
    counts = np.array([5, 0, 100, 3, 3, 3, 0, 0, 1])
    ch = plan_chunks(counts, chunk_texels=3, chunk_samples=10)
    assert [(c.texel_lo, c.texel_hi) for c in ch] == [(0, 2), (2, 3), (3, 6), (6, 9)]


def test_holdout_split_stable_and_seeded(dome: Run) -> None:
    shots = group_shots(dome.capture)
    a = holdout_split(shots, 0.25, seed=0)
    assert a == holdout_split(list(reversed(shots)), 0.25, seed=0)  # order-independent
    assert len(a) == round(0.25 * len(shots))
    others = {tuple(holdout_split(shots, 0.25, seed=s)) for s in range(1, 6)}
    assert any(o != tuple(a) for o in others)
    assert holdout_split(shots, 0.0, seed=0) == []
    # the store marks exactly the held-out images, and re-running is identical
    assert dome.store.holdout_images == holdout_split(shots, 0.1, seed=0)
    _s, img = dome.store.read_all(holdout=True)
    assert set(np.unique(img)) == set(dome.store.holdout_images)


def test_options_from_params() -> None:
    o = ExtractOptions.from_params({"batch_images": 3, "dense": False, "min_cos": 0.1})
    assert o.batch_images == 3 and o.dense is False
    assert ExtractOptions.from_params(o.to_params()) == o
    with pytest.raises(ValueError, match="unknown extract option.*'batchsize'"):
        ExtractOptions.from_params({"batchsize": 3})
    with pytest.raises(ValueError, match="'saturation': input should be less than or equal to 1"):
        ExtractOptions.from_params({"saturation": 2.0})
    with pytest.raises(ValueError, match="'footprint': input should be 'auto' or 'bilinear'"):
        ExtractOptions.from_params({"footprint": "gaussian"})
    with pytest.raises(ValueError, match="'underexposure' .* must be below 'saturation'"):
        ExtractOptions.from_params({"underexposure": 0.5, "saturation": 0.4})
    # strict types: JSON's "3", 3.0 and true are not the integer 3; NaN is no number
    for bad in ({"batch_images": "3"}, {"batch_images": 3.0}, {"batch_images": True},
                {"dense": 1}, {"min_cos": float("nan")}, {"vignetting": {"cam": 1}}):
        with pytest.raises(ValueError, match=f"'{next(iter(bad))}"):
            ExtractOptions.from_params(bad)
    assert ExtractOptions.from_params({"min_cos": 0}).min_cos == 0.0  # an integer is a number
