"""Visibility and footprint: per view, which texels a camera sees and which pixels each
reads; per light, which of them are lit (steps 1–3 and the reads of step 5 of
:mod:`acquisition.extract`).

:class:`Geometry` holds the mesh's ray-casting scene and the texel arrays. Per view
(:meth:`Geometry.view`, cached): projection, the front/facing test, the occlusion rays, the
bilinear taps, the per-view depth map over the box around the visible texels, the
mixed-pixel test and the footprint (depth-map hits assigned to texel cells by
:meth:`Geometry.assign`, following chart seams). Per light (:meth:`Geometry.lit`, cached):
the cast-shadow rays.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from acquisition.camera import Camera
from acquisition.extract.kernels import (
    atlas_cell_kernel,
    footprint_csr_kernel,
    front_kernel,
    mixed_kernel,
    pixel_rays_kernel,
    rays_to_kernel,
    wo_kernel,
)
from acquisition.extract_options import ExtractOptions
from acquisition.manifest import ResolvedSensor
from acquisition.o3dtensor import tensor
from acquisition.texels import TexelMap

F32 = NDArray[np.float32]
I64 = NDArray[np.int64]


def _tensor(a: NDArray[Any]) -> o3d.core.Tensor:
    return tensor(np.ascontiguousarray(a, dtype=np.float32))


@dataclass
class ViewGeometry:
    """Everything about one view that does not depend on the light."""

    idx: I64  # (k,) visible texels (ascending)
    pos: F32  # (k,3)
    frames: F32  # (k,3,3) rows t, b, n
    wo: F32  # (k,3) local
    taps: NDArray[np.int64]  # (m,4) flat pixel indices of the bilinear taps of sub-reads
    tap_w: F32  # (m,4)
    owner: I64  # (m,) position in idx of each sub-read (non-decreasing)
    nsub: I64  # (k,) sub-reads per texel
    start: I64  # (k+1,) texel i owns sub-reads start[i]:start[i+1]
    mixed: NDArray[np.bool_]  # (k,)
    n_in_view: int

    @classmethod
    def make(cls, idx: I64, pos: F32, frames: F32, wo: F32, taps: I64, tap_w: F32, owner: I64,
             nsub: I64, mixed: NDArray[np.bool_], n_in_view: int) -> ViewGeometry:
        start = np.zeros(nsub.shape[0] + 1, dtype=np.int64)
        np.cumsum(nsub, out=start[1:])
        c = np.ascontiguousarray
        return cls(idx=idx, pos=c(pos, dtype=np.float32), frames=c(frames, dtype=np.float32),
                   wo=wo, taps=c(taps, dtype=np.int64), tap_w=c(tap_w, dtype=np.float32),
                   owner=owner, nsub=nsub, start=start, mixed=mixed, n_in_view=n_in_view)


class Geometry:
    """Mesh scene, texel arrays and the per-view / per-light caches (steps 1–3 of
    :mod:`acquisition.extract`, and the reads of step 5)."""

    def __init__(self, texels: TexelMap, vertices: NDArray[np.floating],
                 triangles: NDArray[np.integer], options: ExtractOptions) -> None:
        self.opt = options
        self.pos = np.ascontiguousarray(texels.position, dtype=np.float32)
        self.normal = np.ascontiguousarray(texels.normal, dtype=np.float32)
        self.frames = np.ascontiguousarray(texels.frames(), dtype=np.float32)
        self.side = np.sqrt(np.maximum(texels.area, 0)).astype(np.float32)
        self.n = int(self.pos.shape[0])
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = _tensor(np.asarray(vertices))
        mesh.triangle.indices = tensor(np.ascontiguousarray(triangles, dtype=np.uint32))
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(mesh)
        v = np.asarray(vertices, dtype=np.float64)
        diag = float(np.linalg.norm(v.max(0) - v.min(0))) if v.size else 1.0
        self.shadow_offset = (options.shadow_offset if options.shadow_offset is not None
                              else 1e-4 * diag)
        self.sensors: dict[str, Camera] = {}
        self._view_key: str | None = None
        self._view: ViewGeometry | None = None
        self._lights: OrderedDict[bytes, tuple[NDArray[np.bool_], NDArray[np.bool_]]] = \
            OrderedDict()
        self._tree: cKDTree | None = None
        self._nns: o3d.core.nns.NearestNeighborSearch | None = None
        self._atlas_inv: F32 | None = None
        self._border: I64 | None = None
        self._allowed: I64 = np.zeros((0, 9), dtype=np.int64)
        self.ij = np.ascontiguousarray(texels.ij, dtype=np.int64)
        self.index_image = np.ascontiguousarray(
            texels.image(np.arange(self.n, dtype=np.int64), fill=-1))

    def sensor(self, s: ResolvedSensor) -> Camera:
        """The camera of sensor ``s`` (its pixel rays cached with it)."""
        if s.id not in self.sensors:
            self.sensors[s.id] = Camera.from_sensor(s.model, s.params, s.width, s.height,
                                                    name=s.id)
        return self.sensors[s.id]

    # ---- per view
    def view(self, key: str, pose: NDArray[np.float64], sensor: Camera) -> ViewGeometry:
        """The geometry of the view ``key`` (cached while the same key comes in a row)."""
        if self._view_key == key and self._view is not None:
            return self._view
        self._view = self._compute_view(pose, sensor)
        self._view_key = key
        return self._view

    def _compute_view(self, pose: NDArray[np.float64], sensor: Camera) -> ViewGeometry:
        opt = self.opt
        r = pose[:, :3].astype(np.float32)
        t = pose[:, 3].astype(np.float32)
        c = (-pose[:, :3].T @ pose[:, 3]).astype(np.float32)
        w, h = sensor.width, sensor.height
        cand, xc = front_kernel(self.pos, self.normal, r, t, c, sensor.max_radius2)
        px = sensor.index_from_cam(xc)
        inside = (px[:, 0] >= 0) & (px[:, 0] <= w - 1) & (px[:, 1] >= 0) & (px[:, 1] <= h - 1)
        cand, xc, px = cand[inside], xc[inside], px[inside]
        n_in_view = int(cand.size)
        # visibility: ray camera → texel, texel at t = 1
        occ = self.scene.test_occlusions(_tensor(rays_to_kernel(c, self.pos, cand)), tnear=0.0,
                                         tfar=1.0 - opt.visibility_eps).numpy()
        vis = ~occ
        idx, xc, px = cand[vis], xc[vis], px[vis]
        pos = self.pos[idx]
        fr = self.frames[idx]
        wo, dist = wo_kernel(idx, self.pos, self.frames, c)

        # reads: bilinear at the centre, or the pixels whose centres lie in the footprint
        k = idx.size
        cx, cy = px[:, 0], px[:, 1]
        x0 = np.clip(np.floor(cx), 0, max(w - 2, 0)).astype(np.int64)
        y0 = np.clip(np.floor(cy), 0, max(h - 2, 0)).astype(np.int64)
        fx = (cx - x0).astype(np.float32)
        fy = (cy - y0).astype(np.float32)
        base = y0 * w + x0
        dx, dy = min(1, w - 1), min(1, h - 1) * w
        taps = np.stack([base, base + dx, base + dy, base + dx + dy], axis=1)
        tap_w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
        owner = np.arange(k, dtype=np.int64)
        nsub = np.ones(k, dtype=np.int64)
        mixed = np.zeros(k, dtype=bool)
        if k == 0 or (opt.footprint == "bilinear" and not opt.mixed_pixel_check):
            return ViewGeometry.make(idx, pos, fr, wo, taps, tap_w, owner, nsub, mixed,
                                      n_in_view)
        # per-view depth map: one ray through every pixel centre of the box around the
        # visible texels' projections, widened by 3× the largest projected texel side
        # (+4 px): a footprint pixel hits within one side of its texel's centre, and
        # every bilinear tap is inside; outside the box the depth map stays empty
        margin = int(math.ceil(3.0 * float(np.max(self.side[idx] * sensor.focal / xc[:, 2])))) + 4
        bx0, by0 = (max(0, int(np.floor(px[:, j].min())) - margin) for j in (0, 1))
        bx1 = min(w, int(np.ceil(px[:, 0].max())) + margin + 1)
        by1 = min(h, int(np.ceil(px[:, 1].max())) + margin + 1)
        dirs, prays, pix = pixel_rays_kernel(c, sensor.pixel_cam_rays, r, w, by0, by1, bx0, bx1)
        ans = self.scene.cast_rays(tensor(prays))
        depth = np.full(w * h, np.inf, dtype=np.float32)
        depth[pix] = ans["t_hit"].numpy()
        prim = np.full(w * h, -1, dtype=np.int64)
        prim[pix] = ans["primitive_ids"].numpy()
        if opt.mixed_pixel_check:
            # a bilinear tap whose ray does not meet the texel's tangent plane where the
            # depth map says (background, an occluding edge) makes the read mixed
            mixed = mixed_kernel(idx, self.pos, self.frames, c, taps,
                                  tap_w.astype(np.float32), dirs, depth, self.side, dist,
                                  np.float32(sensor.focal))
        if opt.footprint == "auto":
            # footprint: every pixel whose ray hits the surface within a texel's (3D
            # Voronoi) cell belongs to that texel; texels with enough such pixels read
            # their mean instead of the bilinear centre
            hit = np.flatnonzero(np.isfinite(depth))
            pts = c[None, :] + depth[hit, None] * dirs[hit]
            nn, dd = self.assign(pts)
            chart = self.on_chart(nn, prim[hit])
            nn[~chart] = 0
            dd[~chart] = np.inf
            where = np.full(self.n, -1, dtype=np.int64)
            where[idx] = np.arange(k)
            o = where[nn]
            ok = (o >= 0) & (dd <= self.side[nn])
            f_owner, f_pix = o[ok], hit[ok]
            cnt = np.bincount(f_owner, minlength=k)
            has = cnt >= opt.footprint_min_pixels
            use = has[f_owner]
            f_owner, f_pix = f_owner[use], f_pix[use]
            if f_owner.size:
                mixed &= ~has  # footprint reads hit this texel by construction
                taps, tap_w, owner, nsub = footprint_csr_kernel(
                    taps, tap_w.astype(np.float32), has, f_owner, f_pix)
        return ViewGeometry.make(idx, pos, fr, wo, taps, tap_w, owner, nsub, mixed,
                                  n_in_view)

    def on_chart(self, texel: I64, prim: I64) -> NDArray[np.bool_]:
        """Whether triangle ``prim`` may hold part of ``texel``'s cell: always for texels
        inside a chart; for chart-border texels (an atlas neighbour missing) only the
        triangles under the texel and its atlas neighbours, so that a cell that pokes
        across a seam does not take pixels of the chart on the other side."""
        if self._border is None:
            img = self.index_image
            h, w = img.shape
            r, c = self.ij[:, 0], self.ij[:, 1]
            nbr = np.full((self.n, 9), -1, dtype=np.int64)
            for j, (dr, dc) in enumerate((dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)):
                rr, cc = r + dr, c + dc
                ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
                nbr[ok, j] = img[rr[ok], cc[ok]]
            border = (nbr < 0).any(axis=1)
            ans = self.scene.compute_closest_points(_tensor(self.pos))
            tri = ans["primitive_ids"].numpy().astype(np.int64)
            b = np.flatnonzero(border)
            allowed = np.where(nbr[b] >= 0, tri[np.maximum(nbr[b], 0)], -1)
            self._border = np.full(self.n, -1, dtype=np.int64)
            self._border[b] = np.arange(b.size)
            self._allowed = allowed
        row = self._border[texel]
        ok = row < 0
        bt = np.flatnonzero(~ok)
        if bt.size:
            ok[bt] = (self._allowed[row[bt]] == prim[bt, None]).any(axis=1)
        return ok

    def assign(self, pts: F32, k: int = 4) -> tuple[I64, NDArray[np.float64]]:
        """The texel whose cell holds each surface point (−1: none) and its distance.

        Of the ``k`` nearest texel centres, the first whose atlas cell contains the point
        (one step of its local atlas Jacobian lands on itself) wins; else the cell the
        nearest one steps into. Follows chart seams, where 3D neighbours are atlas strangers.

        Nearly every point lies in the cell of its nearest texel, so the nearest one is
        looked up first (Open3D's nearest-neighbour index, multi-threaded) and the ``k``
        nearest only for the others (same result)."""
        out = np.full(pts.shape[0], -1, dtype=np.int64)
        dist = np.full(pts.shape[0], np.inf)
        if pts.shape[0]:
            nn, d2 = self.nns().knn_search(_tensor(pts), 1)
            nn = nn.numpy().reshape(-1).astype(np.int64)
            cell = self.atlas_cell(nn, pts)
            own = cell == nn
            out[own] = nn[own]
            dist[own] = np.sqrt(d2.numpy().reshape(-1)[own].astype(np.float64))
        rest = np.flatnonzero(out < 0)
        if rest.size and min(k, self.n) > 1:
            out[rest], dist[rest] = self._assign(pts[rest], k)
        return np.maximum(out, 0), np.where(out >= 0, dist, np.inf)

    def _assign(self, pts: F32, k: int) -> tuple[I64, NDArray[np.float64]]:
        """``assign`` with the ``k`` nearest texels; −1 where none of them owns the point
        (k = 1), else where the nearest one's step lands outside the atlas (k > 1)."""
        if pts.shape[0] == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        dd, nn = self.tree().query(pts, k=min(k, self.n), workers=-1)
        dd, nn = dd.reshape(pts.shape[0], -1), np.asarray(nn, dtype=np.int64).reshape(pts.shape[0], -1)
        nn = np.minimum(nn, self.n - 1)  # missing neighbours come back as n
        out = np.full(pts.shape[0], -1, dtype=np.int64)
        dist = np.full(pts.shape[0], np.inf)
        todo = np.ones(pts.shape[0], dtype=bool)
        for j in range(nn.shape[1]):
            cell = self.atlas_cell(nn[:, j], pts)
            own = todo & (cell == nn[:, j])
            out[own], dist[own] = cell[own], dd[own, j]
            todo &= ~own
            if j == 0:
                first = cell
            if not todo.any():
                break
        if nn.shape[1] > 1:
            late = todo & (first >= 0)
            out[late] = first[late]
            dist[late] = np.linalg.norm(pts[late] - self.pos[first[late]], axis=1)
        return out, dist

    def atlas_cell(self, near: I64, pts: F32) -> I64:
        """The texel whose atlas cell holds each point, starting from a nearby texel and
        stepping by the local atlas Jacobian (−1 where that cell is not a texel)."""
        return atlas_cell_kernel(np.ascontiguousarray(near, dtype=np.int64),
                                  np.ascontiguousarray(pts, dtype=np.float32), self.pos,
                                  self.atlas_inv(), self.ij, self.index_image)

    def atlas_inv(self) -> F32:
        """(T, 2, 3) pseudo-inverse of each texel's atlas Jacobian [∂p/∂col, ∂p/∂row]."""
        if self._atlas_inv is None:
            img = self.index_image
            h, w = img.shape
            r, c = self.ij[:, 0], self.ij[:, 1]

            def neighbour(dr: int, dc: int) -> I64:
                rr, cc = r + dr, c + dc
                ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
                out = np.full(self.n, -1, dtype=np.int64)
                out[ok] = img[rr[ok], cc[ok]]
                return out

            def deriv(dr: int, dc: int, fallback: F32) -> F32:
                fwd, bwd = neighbour(dr, dc), neighbour(-dr, -dc)
                d = np.where((fwd >= 0)[:, None], self.pos[np.maximum(fwd, 0)], self.pos)
                d = d - np.where((bwd >= 0)[:, None], self.pos[np.maximum(bwd, 0)], self.pos)
                steps = (fwd >= 0).astype(np.float32) + (bwd >= 0)
                d = d / np.maximum(steps, 1)[:, None]
                return np.where((steps > 0)[:, None], d, fallback).astype(np.float32)

            s = self.side[:, None]
            jc = deriv(0, 1, self.frames[:, 0] * s)
            jr = deriv(1, 0, -self.frames[:, 1] * s)  # rows run down the atlas (v up)
            jac = np.stack([jc, jr], axis=2)  # (T, 3, 2)
            self._atlas_inv = np.ascontiguousarray(np.linalg.pinv(jac), dtype=np.float32)
        return self._atlas_inv

    def nns(self) -> o3d.core.nns.NearestNeighborSearch:
        if self._nns is None:
            self._nns = o3d.core.nns.NearestNeighborSearch(_tensor(self.pos))
            self._nns.knn_index()
        return self._nns

    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.pos)
        return self._tree

    # ---- per light
    def lit(self, light: NDArray[np.float64], idx: I64) -> NDArray[np.bool_]:
        """Not in cast shadow (and facing the light), for texels ``idx`` (cached per light
        position, the ``light_cache`` most recent ones)."""
        key = np.asarray(light, dtype=np.float64).tobytes()
        entry = self._lights.get(key)
        if entry is None:
            entry = (np.zeros(self.n, dtype=bool), np.zeros(self.n, dtype=bool))
            self._lights[key] = entry
            while len(self._lights) > self.opt.light_cache:
                self._lights.popitem(last=False)
        else:
            self._lights.move_to_end(key)
        known, lit = entry
        todo = idx[~known[idx]]
        if todo.size:
            lp = np.asarray(light, dtype=np.float32)
            p, nrm = self.pos[todo], self.normal[todo]
            facing = np.einsum("ij,ij->i", lp[None, :] - p, nrm) > 0
            res = np.zeros(todo.size, dtype=bool)
            f = np.flatnonzero(facing)
            o = p[f] + np.float32(self.shadow_offset) * nrm[f]
            rays = np.concatenate([o, lp[None, :] - o], axis=1)
            occ = self.scene.test_occlusions(_tensor(rays), tnear=0.0, tfar=1.0).numpy()
            res[f] = ~occ
            lit[todo] = res
            known[todo] = True
        return lit[idx]
