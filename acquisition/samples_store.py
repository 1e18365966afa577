"""The sample store: irregular reflectance samples in zarr, sorted and chunked by texel.

Layout of the zarr group (``format = "matacq.samples/1"``)::

    texel   (N,)   int32     texel index 0..T−1 (samples sorted by texel, then image)
    image   (N,)   int32     image id (the manifest index of the image, or of the first
                             image of an LDR bracket) that the sample came from
    wi, wo  (N, 3) float32   unit directions to light / camera in the texel's local frame
                             (normal +z, tangent +x)
    value   (N, 3) float32   L · d² / I = BRDF · cos θi, linear RGB
    weight  (N,)   float32   confidence ≥ 0; 0 = masked (saturated, NaN, mixed pixel, …)
    holdout (N,)   bool      the sample's image is in the validation split
    texel_offsets (T+1,) int64   CSR: texel t owns samples texel_offsets[t]:texel_offsets[t+1]
    counts, counts_weighted (T,) int32   samples per texel (all / weight > 0)
    dense/  (optional)       X[view, light, texel, channel] float32, mask[view, light, texel],
                             wo[view, texel, 3], wi[light, texel, 3]; chunked by texel

``attrs["chunks"]`` lists logical chunks ``[texel_lo, texel_hi, sample_lo, sample_hi]``
(whole texels, at most ``chunk_texels`` texels and, unless one texel alone has more,
``chunk_samples`` samples each) so Dask can map over them; ``attrs["holdout_images"]`` the
validation image ids; ``attrs["stats"]`` the summary statistics.

Writing streams (:class:`SampleStoreWriter`): each batch of images is sorted by texel and
written as a *run* (``.npy`` columns in a scratch folder); :meth:`SampleStoreWriter.finish`
plans texel-range chunks from the per-texel counts, and for each chunk reads that texel
range from every run (binary search on the memory-mapped, sorted texel column), merges
them (a stable counting sort by texel) and appends to the zarr arrays in whole zarr
chunks; the next chunk is merged on a worker thread while the previous one is compressed
and written. Peak memory is a batch or two chunks plus O(T), whatever the number of images.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numba
import numpy as np
import zarr
from numpy.typing import NDArray
from zarr.codecs import BloscCodec, BloscShuffle
from zarr.core.common import JSON

from fitting.samples import Samples

FORMAT = "matacq.samples/1"
DENSE_FORMAT = "matacq.dense/1"
COLUMNS: dict[str, tuple[Any, int]] = {  # name: (dtype, width; 0 = scalar)
    "texel": (np.int32, 0), "image": (np.int32, 0), "wi": (np.float32, 3),
    "wo": (np.float32, 3), "value": (np.float32, 3), "weight": (np.float32, 0),
    "holdout": (np.bool_, 0),
}
ANGLE_BINS = 16  # (θh, θd) coverage grid over [0, π/2]², uniform in angle
_BITMAP_TEXELS = 1 << 16  # texels per (texel × bin) occupancy bitmap in the merge (16 MiB)


class ChunkBounds(NamedTuple):
    texel_lo: int
    texel_hi: int
    sample_lo: int
    sample_hi: int


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _counting_order(keys: NDArray[np.int32], lo: int, n_keys: int
                    ) -> NDArray[np.int64]:  # pragma: no cover - compiled
    """The stable ascending order of ``keys`` (all in [lo, lo + n_keys)): a counting sort,
    O(n + n_keys), the same permutation as ``np.argsort(keys, kind="stable")``."""
    pos = np.zeros(n_keys + 1, np.int64)
    for i in range(keys.shape[0]):
        pos[keys[i] - lo + 1] += 1
    for j in range(n_keys):
        pos[j + 1] += pos[j]
    out = np.empty(keys.shape[0], np.int64)
    for i in range(keys.shape[0]):
        j = keys[i] - lo
        out[pos[j]] = i
        pos[j] += 1
    return out


def _stable_order(keys: NDArray[np.integer], lo: int, hi: int) -> NDArray[np.int64]:
    """``np.argsort(keys, kind="stable")`` for keys known to lie in [lo, hi)."""
    k = np.ascontiguousarray(keys, dtype=np.int32)
    if k.shape[0] == 0:
        return np.zeros(0, np.int64)
    return _counting_order(k, int(lo), int(hi - lo))


def _compressors() -> Any:
    return [BloscCodec(cname="lz4", clevel=3, shuffle=BloscShuffle.shuffle)]


def half_diff_angles(wi: NDArray[np.floating], wo: NDArray[np.floating]
                     ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """θh (half vector to the normal) and θd (wi to the half vector), radians."""
    h = wi.astype(np.float32) + wo.astype(np.float32)
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), np.float32(1e-12))
    th = np.arccos(np.clip(h[:, 2], -1.0, 1.0))
    td = np.arccos(np.clip(np.sum(h * wi, axis=1), -1.0, 1.0))
    return th.astype(np.float32), td.astype(np.float32)


def _angle_bins(wi: NDArray[np.floating], wo: NDArray[np.floating]) -> NDArray[np.int64]:
    th, td = half_diff_angles(wi, wo)
    scale = ANGLE_BINS / (math.pi / 2)
    ih = np.clip((th * scale).astype(np.int64), 0, ANGLE_BINS - 1)
    idd = np.clip((td * scale).astype(np.int64), 0, ANGLE_BINS - 1)
    return ih * ANGLE_BINS + idd


def plan_chunks(counts: NDArray[np.integer], chunk_texels: int, chunk_samples: int
                ) -> list[ChunkBounds]:
    """Greedy texel ranges: ≤ chunk_texels texels and ≤ chunk_samples samples (≥ 1 texel)."""
    t = counts.shape[0]
    cum = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
    out: list[ChunkBounds] = []
    lo = 0
    while lo < t:
        by_samples = int(np.searchsorted(cum, cum[lo] + chunk_samples, side="right")) - 1
        hi = max(lo + 1, min(lo + chunk_texels, by_samples, t))
        out.append(ChunkBounds(lo, hi, int(cum[lo]), int(cum[hi])))
        lo = hi
    return out


def _samples_per_texel(counts: NDArray[np.integer]) -> dict[str, JSON]:
    c = np.asarray(counts, dtype=np.int64)
    if c.size == 0:
        return {"min": 0, "median": 0.0, "mean": 0.0, "max": 0, "zero": 0,
                "histogram": {"edges": [0], "counts": []}}
    top = max(1, int(c.max()))
    edges = [0, 1] + [2**k for k in range(1, int(math.ceil(math.log2(top))) + 2)]
    edges = sorted(set(edges))
    hist, _ = np.histogram(c, bins=[*edges[:-1], edges[-1] + 1] if len(edges) > 1 else [0, 1])
    return {"min": int(c.min()), "median": float(np.median(c)), "mean": float(c.mean()),
            "max": int(c.max()), "zero": int((c == 0).sum()),
            "histogram": {"edges": [int(e) for e in edges], "counts": [int(h) for h in hist],
                          "note": "bin k counts texels with edges[k] <= n < edges[k+1]"}}


# ============================================================================ writing


class _AlignedWriter:
    """Appends rows to fixed-shape zarr arrays, writing whole zarr chunks at a time."""

    def __init__(self, arrays: dict[str, Any], zchunk: int) -> None:
        self.arrays, self.zchunk = arrays, zchunk
        self.buf: dict[str, list[NDArray[Any]]] = {k: [] for k in arrays}
        self.buffered = 0
        self.written = 0

    def append(self, cols: Mapping[str, NDArray[Any]]) -> None:
        n = int(next(iter(cols.values())).shape[0])
        if n == 0:
            return
        for k in self.arrays:
            self.buf[k].append(cols[k])
        self.buffered += n
        if self.buffered >= self.zchunk:
            self._flush(final=False)

    def _flush(self, final: bool) -> None:
        take = self.buffered if final else (self.buffered // self.zchunk) * self.zchunk
        if take == 0:
            return
        for k, arr in self.arrays.items():
            data = np.concatenate(self.buf[k]) if len(self.buf[k]) > 1 else self.buf[k][0]
            arr[self.written:self.written + take] = data[:take]
            self.buf[k] = [data[take:]] if take < data.shape[0] else []
        self.written += take
        self.buffered -= take

    def close(self) -> None:
        self._flush(final=True)


class SampleStoreWriter:
    """Streams batches of samples into a texel-sorted, texel-chunked zarr store."""

    def __init__(self, out: str | Path, n_texels: int, *, holdout_images: Sequence[int] = (),
                 chunk_texels: int = 65536, chunk_samples: int = 1 << 21,
                 scratch: str | Path | None = None) -> None:
        self.out = Path(out)
        self.n_texels = int(n_texels)
        self.holdout = np.asarray(sorted(set(int(i) for i in holdout_images)), dtype=np.int32)
        self.chunk_texels, self.chunk_samples = int(chunk_texels), int(chunk_samples)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.scratch = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.runs-",
                                             dir=str(scratch or self.out.parent)))
        self.runs: list[tuple[Path, int]] = []
        self.counts = np.zeros(self.n_texels, dtype=np.int64)
        self.counts_weighted = np.zeros(self.n_texels, dtype=np.int64)

    def append(self, texel: NDArray[np.integer], image: NDArray[np.integer],
               wi: NDArray[np.floating], wo: NDArray[np.floating], value: NDArray[np.floating],
               weight: NDArray[np.floating]) -> None:
        """One batch of samples, in any order (they are sorted by texel, stably)."""
        n = int(texel.shape[0])
        if n == 0:
            return
        texel = np.asarray(texel)
        if int(texel.min()) < 0 or int(texel.max()) >= self.n_texels:
            raise ValueError("texel index out of range")
        order = _stable_order(texel, 0, self.n_texels)

        def take(a: NDArray[Any], dt: Any) -> NDArray[Any]:
            return np.take(np.asarray(a, dtype=dt), order, axis=0)

        cols: dict[str, NDArray[Any]] = {
            "texel": take(texel, np.int32), "image": take(image, np.int32),
            "wi": take(wi, np.float32), "wo": take(wo, np.float32),
            "value": take(value, np.float32), "weight": take(weight, np.float32),
        }
        cols["holdout"] = np.isin(cols["image"], self.holdout)
        self.counts += np.bincount(cols["texel"], minlength=self.n_texels)
        self.counts_weighted += np.bincount(cols["texel"][cols["weight"] > 0],
                                            minlength=self.n_texels)
        run = self.scratch / f"run{len(self.runs):05d}"
        run.mkdir()
        for k, v in cols.items():
            np.save(run / f"{k}.npy", v)
        self.runs.append((run, n))

    def abort(self) -> None:
        shutil.rmtree(self.scratch, ignore_errors=True)

    def finish(self, attrs: Mapping[str, Any] | None = None,
               progress: Callable[[float], None] | None = None) -> SampleStore:
        """Merge the runs into the store at ``out``; returns it opened."""
        try:
            return self._finish(dict(attrs or {}), progress)
        finally:
            self.abort()

    def _finish(self, attrs: dict[str, Any], progress: Callable[[float], None] | None
                ) -> SampleStore:
        n_total = int(self.counts.sum())
        chunks = plan_chunks(self.counts, self.chunk_texels, self.chunk_samples)
        zchunk = int(max(1024, min(self.chunk_samples, 1 << 18)))
        if self.out.exists():
            shutil.rmtree(self.out)
        root = zarr.open_group(str(self.out), mode="w")
        arrays = {}
        for k, (dt, width) in COLUMNS.items():
            shape = (n_total, width) if width else (n_total,)
            chunk = (zchunk, width) if width else (zchunk,)
            arrays[k] = root.create_array(k, shape=shape, chunks=chunk, dtype=dt,
                                          compressors=_compressors())
        offsets = np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)
        small: dict[str, NDArray[np.integer]] = {"texel_offsets": offsets, "counts": self.counts.astype(np.int32),
                 "counts_weighted": self.counts_weighted.astype(np.int32)}
        for k, v in small.items():
            root.create_array(k, data=v, chunks=(max(1, min(v.shape[0], 1 << 20)),),
                              compressors=_compressors())
        writer = _AlignedWriter(arrays, zchunk)
        runs = [{k: np.load(p / f"{k}.npy", mmap_mode="r") for k in COLUMNS}
                for p, _n in self.runs]
        occupied = np.zeros(ANGLE_BINS * ANGLE_BINS, dtype=bool)
        texel_bins = np.zeros(self.n_texels, dtype=np.int32)
        n_weighted = 0

        def prepare(b: ChunkBounds) -> tuple[dict[str, NDArray[Any]] | None, int]:
            """Chunk ``b`` merged from the runs (sorted by texel, stably) and its
            statistics; runs on a worker thread one chunk ahead of the zarr writes."""
            pieces: dict[str, list[NDArray[Any]]] = {k: [] for k in COLUMNS}
            for run in runs:
                tx = run["texel"]
                a = int(np.searchsorted(tx, b.texel_lo, side="left"))
                z = int(np.searchsorted(tx, b.texel_hi, side="left"))
                if z > a:
                    for k in COLUMNS:
                        pieces[k].append(np.asarray(run[k][a:z]))
            if not pieces["texel"]:
                return None, 0
            cols = {k: np.concatenate(v) for k, v in pieces.items()}
            del pieces
            order = _stable_order(cols["texel"], b.texel_lo, b.texel_hi)
            cols = {k: np.take(v, order, axis=0) for k, v in cols.items()}
            if cols["texel"].shape[0] != b.sample_hi - b.sample_lo:
                raise RuntimeError("sample store merge lost samples (runs changed on disk?)")
            good = np.flatnonzero(cols["weight"] > 0)
            if good.size:
                # occupied (texel, bin) cells: a bitmap of the chunk's texels × bins
                # (O(chunk_texels · bins) bytes) instead of sorting the keys
                bins = _angle_bins(np.take(cols["wi"], good, axis=0),
                                   np.take(cols["wo"], good, axis=0))
                tg = np.take(cols["texel"], good)  # sorted
                for lo in range(b.texel_lo, b.texel_hi, _BITMAP_TEXELS):
                    hi = min(lo + _BITMAP_TEXELS, b.texel_hi)
                    i0, i1 = np.searchsorted(tg, (lo, hi))
                    if i1 > i0:
                        cells = np.zeros((hi - lo, ANGLE_BINS * ANGLE_BINS), dtype=bool)
                        cells[tg[i0:i1] - lo, bins[i0:i1]] = True
                        occupied[:] |= cells.any(axis=0)
                        texel_bins[lo:hi] = np.count_nonzero(cells, axis=1)
                        del cells
            return cols, int(good.size)

        # one chunk is merged ahead (worker thread) while the previous one is compressed
        # and written: at most two chunks in memory
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="store-merge") as pool:
            ahead = pool.submit(prepare, chunks[0]) if chunks else None
            for ci in range(len(chunks)):
                assert ahead is not None
                cols, n_good = ahead.result()
                ahead = pool.submit(prepare, chunks[ci + 1]) if ci + 1 < len(chunks) else None
                n_weighted += n_good
                if cols is not None:
                    writer.append(cols)
                del cols
                if progress is not None:
                    progress((ci + 1) / len(chunks))
        writer.close()
        seen = self.counts_weighted > 0
        stats: dict[str, JSON] = {
            "n_samples": n_total, "n_weighted": n_weighted,
            "n_holdout": int(sum(int(np.isin(r["image"], self.holdout).sum()) for r in runs))
            if self.holdout.size else 0,
            "n_texels": self.n_texels,
            "texels_with_samples": int(seen.sum()),
            "samples_per_texel": _samples_per_texel(self.counts),
            "weighted_samples_per_texel": _samples_per_texel(self.counts_weighted),
            "angular_coverage": {
                "parameterisation": "theta_h x theta_d in [0, pi/2]^2, "
                                    f"{ANGLE_BINS}x{ANGLE_BINS} uniform bins, weighted samples",
                "fraction_of_bins": float(occupied.mean()),
                "per_texel_median_fraction": float(np.median(texel_bins[seen]) / occupied.size)
                if seen.any() else 0.0,
                "per_texel_mean_fraction": float(texel_bins[seen].mean() / occupied.size)
                if seen.any() else 0.0,
            },
        }
        runs.clear()  # release the memory maps
        root.attrs.update({
            "format": FORMAT, "n_texels": self.n_texels, "n_samples": n_total,
            "chunks": [list(c) for c in chunks], "holdout_images": self.holdout.tolist(),
            "stats": stats, "chunk_texels": self.chunk_texels,
            "chunk_samples": self.chunk_samples, **attrs,
        })
        return SampleStore.open(self.out)


# ============================================================================ reading


class SampleStore:
    """Read side of the sample store (see the module docstring for the layout)."""

    def __init__(self, root: Any, path: Path) -> None:
        self.root, self.path = root, path
        self.attrs: dict[str, Any] = dict(root.attrs)
        self._offsets: NDArray[np.int64] | None = None

    @classmethod
    def open(cls, path: str | Path) -> SampleStore:
        root = zarr.open_group(str(path), mode="r")
        if root.attrs.get("format") != FORMAT:
            raise ValueError(f"{path} is not a matacq sample store")
        return cls(root, Path(path))

    @property
    def n_texels(self) -> int:
        return int(self.attrs["n_texels"])

    @property
    def n_samples(self) -> int:
        return int(self.attrs["n_samples"])

    @property
    def stats(self) -> dict[str, Any]:
        return dict(self.attrs["stats"])

    @property
    def holdout_images(self) -> list[int]:
        return [int(i) for i in self.attrs["holdout_images"]]

    @property
    def texel_offsets(self) -> NDArray[np.int64]:
        if self._offsets is None:
            self._offsets = np.asarray(self.root["texel_offsets"][...], dtype=np.int64)
        return self._offsets

    def counts(self, weighted: bool = False) -> NDArray[np.int32]:
        return np.asarray(self.root["counts_weighted" if weighted else "counts"][...])

    def chunks(self) -> list[ChunkBounds]:
        return [ChunkBounds(*(int(x) for x in c)) for c in self.attrs["chunks"]]

    def _read(self, lo: int, hi: int, holdout: bool | None
              ) -> tuple[Samples, NDArray[np.int32]]:
        cols = {k: np.asarray(self.root[k][lo:hi]) for k in
                ("texel", "wi", "wo", "value", "weight", "image")}
        if holdout is not None:
            keep = np.asarray(self.root["holdout"][lo:hi]) == holdout
            cols = {k: v[keep] for k, v in cols.items()}
        s = Samples.from_arrays(cols["texel"], cols["wi"], cols["wo"], cols["value"],
                                cols["weight"])
        return s, cols["image"].astype(np.int32, copy=False)

    def read_chunk(self, i: int, holdout: bool | None = None
                   ) -> tuple[Samples, NDArray[np.int32]]:
        """Samples of logical chunk ``i`` and their image ids. ``holdout``: None = all,
        True = only validation images, False = only training images."""
        b = self.chunks()[i]
        return self._read(b.sample_lo, b.sample_hi, holdout)

    def read_texels(self, texel_lo: int, texel_hi: int, holdout: bool | None = None
                    ) -> tuple[Samples, NDArray[np.int32]]:
        off = self.texel_offsets
        return self._read(int(off[texel_lo]), int(off[texel_hi]), holdout)

    def read_all(self, holdout: bool | None = None, *, weighted: bool = False
                 ) -> tuple[Samples, NDArray[np.int32]]:
        """Every sample (``holdout`` as in :meth:`read_chunk`; ``weighted``: only those of
        weight > 0), read chunk by chunk into arrays of the final size: the peak is the
        result and one chunk, not the whole store read and then filtered (a fit that holds
        every sample, ``microfacet``, reads 48 B a sample instead of ~140)."""
        bounds = [(c.sample_lo, c.sample_hi) for c in self.chunks()] or [(0, self.n_samples)]
        keeps = []
        for lo, hi in bounds:
            keep = np.ones(hi - lo, dtype=bool)
            if holdout is not None:
                keep &= np.asarray(self.root["holdout"][lo:hi]) == holdout
            if weighted:
                keep &= np.asarray(self.root["weight"][lo:hi]) > 0
            keeps.append(keep)
        n = int(sum(int(k.sum()) for k in keeps))
        out = Samples(texel=np.empty(n, np.int64), wi=np.empty((n, 3), np.float32),
                      wo=np.empty((n, 3), np.float32), value=np.empty((n, 3), np.float32),
                      weight=np.empty(n, np.float32))
        image = np.empty(n, np.int32)
        at = 0
        for (lo, hi), keep in zip(bounds, keeps, strict=True):
            m = int(keep.sum())
            if not m:
                continue
            for name in ("texel", "wi", "wo", "value", "weight"):
                getattr(out, name)[at:at + m] = np.asarray(self.root[name][lo:hi])[keep]
            image[at:at + m] = np.asarray(self.root["image"][lo:hi])[keep]
            at += m
        return out, image

    def iter_chunks(self, holdout: bool | None = None
                    ) -> Iterator[tuple[ChunkBounds, Samples, NDArray[np.int32]]]:
        for i, b in enumerate(self.chunks()):
            s, img = self.read_chunk(i, holdout)
            yield b, s, img

    def dense(self) -> DenseTensor | None:
        """The dense tensor written alongside, or None."""
        if "dense" not in self.root:
            return None
        return DenseTensor(self.root["dense"])


# ============================================================================ dense


@dataclass
class DenseTensor:
    """``X[view, light, texel, channel]`` (float32, 0 where unobserved) and
    ``mask[view, light, texel]`` (True = observed with weight > 0), chunked by texel;
    ``wo[view, texel]`` and ``wi[light, texel]`` are the local directions of every entry."""

    group: Any

    @classmethod
    def open(cls, path: str | Path) -> DenseTensor:
        g = zarr.open_group(str(path), mode="r")
        if "dense" in g and g.attrs.get("format") == FORMAT:
            dense = g["dense"]
            if not isinstance(dense, zarr.Group):
                raise ValueError(f"{path}: 'dense' is not a group")
            g = dense
        if g.attrs.get("format") != DENSE_FORMAT:
            raise ValueError(f"{path} holds no matacq dense tensor")
        return cls(g)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        s = self.group["X"].shape
        return (int(s[0]), int(s[1]), int(s[2]), int(s[3]))

    @property
    def view_ids(self) -> list[str]:
        return list(self.group.attrs["views"])

    @property
    def light_ids(self) -> list[str]:
        return list(self.group.attrs["lights"])

    @property
    def holdout_mask(self) -> NDArray[np.bool_]:
        """(view, light): True where that image is in the validation split."""
        return np.asarray(self.group.attrs["holdout_pairs"], dtype=bool)

    @property
    def image_ids(self) -> NDArray[np.int32]:
        """(view, light): the image id of each entry, −1 where no image was shot."""
        return np.asarray(self.group.attrs["image_ids"], dtype=np.int32)

    @property
    def chunk_texels(self) -> int:
        return int(self.group["X"].chunks[2])

    def chunks(self) -> list[tuple[int, int]]:
        t, c = self.shape[2], self.chunk_texels
        return [(lo, min(lo + c, t)) for lo in range(0, t, c)]

    def read(self, texel_lo: int = 0, texel_hi: int | None = None
             ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        hi = self.shape[2] if texel_hi is None else texel_hi
        return (np.asarray(self.group["X"][:, :, texel_lo:hi]),
                np.asarray(self.group["mask"][:, :, texel_lo:hi]))

    def directions(self, texel_lo: int = 0, texel_hi: int | None = None
                   ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """(wo[view, texel, 3], wi[light, texel, 3]) for a texel range."""
        hi = self.shape[2] if texel_hi is None else texel_hi
        return (np.asarray(self.group["wo"][:, texel_lo:hi]),
                np.asarray(self.group["wi"][:, texel_lo:hi]))


def write_dense(store: SampleStore, view_ids: Sequence[str], light_ids: Sequence[str],
                pair_of_image: Mapping[int, tuple[int, int]],
                directions: Callable[[int, int], tuple[NDArray[np.float32], NDArray[np.float32]]],
                chunk_texels: int, budget_bytes: int = 64 << 20) -> DenseTensor:
    """Scatter the store's samples into ``dense/`` of the same group, texel chunk by chunk.

    ``pair_of_image``: image id → (view index, light index), unique per pair.
    ``directions(lo, hi)`` → local (wo (V, n, 3), wi (L, n, 3)) of texels lo..hi."""
    nv, nl, t = len(view_ids), len(light_ids), store.n_texels
    per_texel = nv * nl * 16
    ct = int(max(1, min(chunk_texels, budget_bytes // max(per_texel, 1), max(t, 1))))
    root = zarr.open_group(str(store.path), mode="a")
    if "dense" in root:
        del root["dense"]
    g = root.create_group("dense")
    comp = _compressors()
    x = g.create_array("X", shape=(nv, nl, t, 3), chunks=(nv, nl, ct, 3), dtype=np.float32,
                       compressors=comp, fill_value=0.0)
    m = g.create_array("mask", shape=(nv, nl, t), chunks=(nv, nl, ct), dtype=np.bool_,
                       compressors=comp, fill_value=False)
    wo_a = g.create_array("wo", shape=(nv, t, 3), chunks=(nv, ct, 3), dtype=np.float32,
                          compressors=comp)
    wi_a = g.create_array("wi", shape=(nl, t, 3), chunks=(nl, ct, 3), dtype=np.float32,
                          compressors=comp)
    lut_v = np.full(max(pair_of_image, default=-1) + 2, -1, dtype=np.int64)
    lut_l = lut_v.copy()
    image_ids = np.full((nv, nl), -1, dtype=np.int64)
    for image, (view, light) in pair_of_image.items():
        lut_v[image], lut_l[image] = view, light
        image_ids[view, light] = image
    hold = set(store.holdout_images)
    holdout_pairs = np.zeros((nv, nl), dtype=bool)
    for image, (view, light) in pair_of_image.items():
        holdout_pairs[view, light] = image in hold
    off = store.texel_offsets
    for lo in range(0, t, ct):
        hi = min(lo + ct, t)
        s, img = store._read(int(off[lo]), int(off[hi]), None)
        xb = np.zeros((nv, nl, hi - lo, 3), dtype=np.float32)
        mb = np.zeros((nv, nl, hi - lo), dtype=bool)
        ok = (s.weight > 0) & (img >= 0) & (img < lut_v.shape[0] - 1)
        im = np.where(ok, img, lut_v.shape[0] - 1)  # the last entry of the luts is −1
        vi, li = lut_v[im], lut_l[im]
        sel = np.flatnonzero(ok & (vi >= 0) & (li >= 0))
        # one flat index into (view, light, texel) per sample
        flat = ((vi[sel] * nl + li[sel]) * (hi - lo)
                + (np.take(s.texel, sel).astype(np.int64) - lo))
        xb.reshape(-1, 3)[flat] = np.take(s.value, sel, axis=0)
        mb.reshape(-1)[flat] = True
        x[:, :, lo:hi] = xb
        m[:, :, lo:hi] = mb
        wo_b, wi_b = directions(lo, hi)
        wo_a[:, lo:hi] = wo_b
        wi_a[:, lo:hi] = wi_b
    g.attrs.update({"format": DENSE_FORMAT, "views": list(view_ids), "lights": list(light_ids),
                    "holdout_pairs": holdout_pairs.tolist(), "image_ids": image_ids.tolist(),
                    "observed": int(np.asarray(store.counts(weighted=True)).sum())})
    return DenseTensor(zarr.open_group(str(store.path), mode="r")["dense"])
