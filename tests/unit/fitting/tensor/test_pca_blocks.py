"""PCA fitted in blocks (fitting/tensor/pca.py) against plain numpy on whole arrays.

The blocked fit accumulates the Gram matrix, the scores and the training error over
blocks of the unfolding; the blocks are cut small here (``BLOCK_ENTRIES``) so every pass
crosses many of them. References: the SVD of the centred unfolding (``np.linalg.svd``),
and EM's iteration written out on whole float64 arrays (fill, refit by SVD, repeat).
Tolerances: 1e-6 relative on the reconstruction error (float64 sums in another order),
1e-5 relative on float32 reconstructions.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

import fitting.tensor.pca as pca_module
from fitting.tensor import EM, PCA


@pytest.fixture(autouse=True)
def small_blocks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(pca_module, "BLOCK_ENTRIES", 997)  # many blocks, a ragged last one


def _tensor(shape: tuple[int, ...], seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = int(np.prod(shape[:-2]))
    low = rng.random((rows, 3)) @ rng.random((3, shape[-2] * shape[-1]))
    return (low.reshape(shape) + 0.05 * rng.standard_normal(shape)).astype(np.float32)


def _svd_pca_error(X: np.ndarray, rows: list[int], rank: int) -> tuple[float, np.ndarray]:
    cols = [m for m in range(X.ndim) if m not in rows]
    A = X.astype(np.float64).transpose(rows + cols).reshape(int(np.prod([X.shape[m] for m in rows])), -1)
    mu = A.mean(axis=0)
    U, s, Vt = np.linalg.svd(A - mu, full_matrices=False)
    approx = (U[:, :rank] * s[:rank]) @ Vt[:rank] + mu
    return float(np.linalg.norm(A - approx) / np.linalg.norm(A)), approx


@pytest.mark.parametrize(("shape", "rows"), [
    ((6, 5, 400, 3), [2]),       # tall: texels × (views·lights·RGB), the default layout
    ((6, 5, 400, 3), [0, 1]),    # wide: the Gram matrix of the rows, blocks of columns
    ((5, 4, 60, 3), [2, 3]),     # several row modes, read by index
])
def test_blocked_pca_matches_the_svd_of_the_centred_unfolding(
        shape: tuple[int, ...], rows: list[int]) -> None:
    X = _tensor(shape, 0)
    rank = 4
    errors: list[float] = []
    model = PCA(rank=rank, row_modes=rows, dtype="float64").fit(
        X, callback=lambda it, info: errors.append(info["error"]))
    want, approx = _svd_pca_error(X, rows, rank)
    assert errors == [pytest.approx(want, rel=1e-6)]
    cols = [m for m in range(X.ndim) if m not in rows]
    got = model.decompress().transpose(rows + cols).reshape(approx.shape)
    np.testing.assert_allclose(got, approx, rtol=0, atol=1e-9 * np.abs(approx).max())


def test_float32_input_is_read_in_place() -> None:
    """No float64 copy of the tensor (it would be twice the input) nor a full
    approximation: the fit's peak stays below the float32 input's own size."""
    X = _tensor((8, 8, 2000, 3), 1)
    tracemalloc.start()
    PCA(rank=4).fit(X)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < X.nbytes, (peak, X.nbytes)


def _reference_em(X: np.ndarray, mask: np.ndarray, rank: int, n_iter: int
                  ) -> tuple[list[tuple[float, float]], np.ndarray]:
    """EM around PCA on whole float64 arrays (completion.EM's loop, rows = texels)."""
    V, L, T, c = X.shape

    def fit(Xf: np.ndarray) -> np.ndarray:
        A = Xf.transpose(2, 0, 1, 3).reshape(T, -1)
        mu = A.mean(axis=0)
        U, s, Vt = np.linalg.svd(A - mu, full_matrices=False)
        approx = ((U[:, :rank] * s[:rank]) @ Vt[:rank] + mu).astype(np.float32)
        return approx.reshape(T, V, L, c).transpose(1, 2, 0, 3).astype(np.float64)

    Xd = X.astype(np.float64)
    W = mask.astype(np.float64)
    cnt = W.sum(axis=(0, 1, 3), keepdims=True)
    mean = np.where(cnt > 0, (W * Xd).sum(axis=(0, 1, 3), keepdims=True) / np.maximum(cnt, 1),
                    (W * Xd).sum() / W.sum())
    Xf = np.where(mask, Xd, mean)
    Xh = fit(Xf)
    scale = np.linalg.norm(Xd[mask]) / np.sqrt(mask.sum())
    out = []
    for _ in range(n_iter):
        change = float(np.sqrt(np.mean((Xh[~mask] - Xf[~mask]) ** 2))) / scale
        err = float(np.linalg.norm((Xd - Xh)[mask]) / np.linalg.norm(Xd[mask]))
        out.append((err, change))
        Xf = np.where(mask, Xd, Xh)
        Xh = fit(Xf)
    return out, Xh


def test_em_around_blocked_pca_follows_the_whole_array_iteration() -> None:
    X = _tensor((6, 5, 300, 3), 2)
    rng = np.random.default_rng(3)
    mask = np.broadcast_to((rng.random(X.shape[:3]) > 0.25)[..., None], X.shape)
    seen: list[tuple[float, float]] = []
    model = EM(inner="pca", inner_params={"rank": 3}, max_iter=6, tol=0.0).fit(
        X, mask=mask, callback=lambda it, info: seen.append((info["error"], info["change"])))
    want, Xh = _reference_em(X, mask, 3, 6)
    assert model.n_iter_ == 6
    np.testing.assert_allclose(np.array(seen), np.array(want), rtol=1e-5)
    np.testing.assert_allclose(model.decompress(), Xh, rtol=0, atol=1e-5 * np.abs(Xh).max())


@pytest.mark.parametrize("rows", [[2], [0, 1]])
def test_a_slab_of_texels_is_that_part_of_the_reconstruction(rows: list[int]) -> None:
    """``decompress_slab`` (the fit job's errors, slab by slab) equals the slab of the whole
    reconstruction: a PCA with the texels as rows computes its rows as one matrix product,
    any other layout (and EM around it) falls back to the gather; float32 values computed in
    another order, so to 1e-6 of the largest."""
    X = _tensor((6, 5, 300, 3), 4)
    mask = np.broadcast_to((np.random.default_rng(5).random(X.shape[:3]) > 0.2)[..., None],
                           X.shape)
    for model in (PCA(rank=4, row_modes=rows).fit(X),
                  EM(inner="pca", inner_params={"rank": 4, "row_modes": rows}, max_iter=2
                     ).fit(X, mask=mask)):
        whole = model.decompress()
        for lo, hi in ((0, 300), (17, 150), (299, 300), (40, 40)):
            got = model.decompress_slab(2, lo, hi)
            assert got.shape == whole[:, :, lo:hi].shape
            np.testing.assert_allclose(got, whole[:, :, lo:hi], rtol=0,
                                       atol=1e-6 * np.abs(whole).max())
        np.testing.assert_allclose(model.decompress_slab(0, 1, 3), whole[1:3], rtol=0,
                                   atol=1e-6 * np.abs(whole).max())
        with pytest.raises(IndexError):
            model.decompress_slab(2, 10, 301)
