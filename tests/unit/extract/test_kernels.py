"""The numba kernels of extraction and of the store merge against their numpy references
(the whole-array code they replaced), on random inputs."""

from __future__ import annotations

import numpy as np

from acquisition.extract import kernels as X
from acquisition.samples_store import _stable_order


def test_stable_order_is_stable_argsort() -> None:
    rng = np.random.default_rng(0)
    keys = rng.integers(10, 60, size=5000).astype(np.int32)
    np.testing.assert_array_equal(_stable_order(keys, 10, 60), np.argsort(keys, kind="stable"))
    assert _stable_order(np.zeros(0, np.int32), 0, 5).shape == (0,)


def test_footprint_csr_matches_stable_sort() -> None:
    rng = np.random.default_rng(1)
    k = 300
    taps = rng.integers(0, 1000, size=(k, 4)).astype(np.int64)
    tap_w = rng.random((k, 4)).astype(np.float32)
    has = rng.random(k) < 0.6
    f_owner = np.sort(rng.choice(np.flatnonzero(has), size=700))
    rng.shuffle(f_owner)
    f_pix = rng.integers(0, 1000, size=f_owner.size).astype(np.int64)
    # reference: the numpy code the kernel replaced
    keep = ~has
    owner = np.concatenate([np.arange(k)[keep], f_owner])
    f_w = np.zeros((f_pix.size, 4), np.float32)
    f_w[:, 0] = 1.0
    r_taps = np.concatenate([taps[keep], np.repeat(f_pix[:, None], 4, axis=1)])
    r_w = np.concatenate([tap_w[keep], f_w])
    order = np.argsort(owner, kind="stable")
    t2, w2, o2, n2 = X.footprint_csr_kernel(taps, tap_w, has, f_owner, f_pix)
    np.testing.assert_array_equal(t2, r_taps[order])
    np.testing.assert_array_equal(w2, r_w[order])
    np.testing.assert_array_equal(o2, owner[order])
    np.testing.assert_array_equal(n2, np.bincount(owner, minlength=k))


def test_shot_and_light_kernels_match_numpy() -> None:
    rng = np.random.default_rng(2)
    k, npix = 200, 900
    nsub = rng.integers(1, 4, size=k)
    start = np.concatenate([[0], np.cumsum(nsub)]).astype(np.int64)
    m = int(start[-1])
    taps = rng.integers(0, npix, size=(m, 4)).astype(np.int64)
    tap_w = rng.random((m, 4)).astype(np.float32)
    tap_w[rng.random((m, 4)) < 0.2] = 0.0
    rad = rng.random((npix, 3)).astype(np.float32)
    conf = rng.random(npix).astype(np.float32)
    status = rng.integers(0, 3, size=npix).astype(np.uint8)
    pos = rng.random((k, 3)).astype(np.float32)
    frames = rng.random((k, 3, 3)).astype(np.float32)
    lp = np.array([0.3, 2.0, 1.5], np.float32)
    inten = np.array([2.0, np.nan, 0.5], np.float32)  # a NaN channel: invalid, value 0
    sel = np.sort(rng.choice(k, size=120, replace=False)).astype(np.int64)
    wi, d2 = X.light_kernel(sel, pos, frames, lp)
    to_l = lp[None] - pos[sel]
    r_d2 = np.einsum("ij,ij->i", to_l, to_l)
    np.testing.assert_allclose(d2, r_d2, rtol=1e-6)
    r_wi = np.einsum("kij,kj->ki", frames[sel], to_l / np.sqrt(r_d2)[:, None])
    np.testing.assert_allclose(wi, r_wi, rtol=1e-5, atol=1e-6)
    value, c_t, s_t = X.shot_kernel(sel, start, taps, tap_w, rad, conf, status, True, d2,
                                     inten, 3)
    sub = sum(rad[taps[:, j]] * tap_w[:, j, None] for j in range(4))
    sub_c = sum(conf[taps[:, j]] * tap_w[:, j] for j in range(4))
    sub_s = np.max(np.where(tap_w > 0, status[taps], 0), axis=1)
    for i, t in enumerate(sel):
        a, b = start[t], start[t + 1]
        v = sub[a:b].mean(axis=0) * d2[i] / inten
        assert s_t[i] == max(int(sub_s[a:b].max()), 0) or s_t[i] == 3
        np.testing.assert_allclose(value[i], np.where(np.isfinite(v), v, 0.0), rtol=1e-5)
        np.testing.assert_allclose(c_t[i], sub_c[a:b].mean(), rtol=1e-5)
        if sub_s[a:b].max() == 0:
            assert s_t[i] == 3  # the NaN channel makes the value invalid


def test_degenerate_geometry_does_not_raise() -> None:
    """A light (or target) exactly at a texel: inf/NaN as numpy would give, no exception."""
    pos = np.zeros((2, 3), np.float32)
    frames = np.tile(np.eye(3, dtype=np.float32), (2, 1, 1))
    wi, d2 = X.light_kernel(np.arange(2, dtype=np.int64), pos, frames, np.zeros(3, np.float32))
    assert d2[0] == 0 and not np.isfinite(wi).all()
    out = X.local_dirs_kernel(np.zeros((1, 3), np.float32), pos, frames, 0, 2)
    assert out.shape == (1, 2, 3)
