"""The dense writer: for rigs with fixed discrete directions (dome, planar), the samples
also as a dense (texel, view, light) tensor with its per-texel local directions, for the
dense-tensor models."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from acquisition.extract.kernels import local_dirs_kernel
from acquisition.extract.shots import Shot
from acquisition.extract.visibility import Geometry
from acquisition.extract_options import ExtractOptions
from acquisition.manifest import ResolvedCapture
from acquisition.samples_store import SampleStore, write_dense

F32 = NDArray[np.float32]


def dense_tensor(capture: ResolvedCapture, shots: Sequence[Shot], store: SampleStore,
                 geo: Geometry, opt: ExtractOptions) -> tuple[dict[str, Any] | None, list[str]]:
    """Write the dense (texel, view, light) tensor next to the samples of ``store`` where
    the rig has fixed discrete directions and ``opt.dense`` allows it. Returns its
    summary for the report (None: not written) and the warnings (why not, where it was
    asked for)."""
    if opt.dense is False or not shots:
        return None, []
    why = None
    pairs = [(s.view, s.light) for s in shots]
    if not capture.profile.fixed_directions:
        why = f"rig kind '{capture.kind}' has no fixed discrete directions"
    elif len(set(pairs)) != len(pairs):
        why = "some (view, light) pairs have several images"
    elif any(capture.lights[s.light].position is None for s in shots):
        why = "some lights are not fixed in the rig frame"
    if why is not None:
        return None, [f"dense tensor not written: {why}"] if opt.dense else []
    view_ids = [v for v in capture.views if any(s.view == v for s in shots)]
    light_ids = [x for x in capture.lights if any(s.light == x for s in shots)]
    vrank = {v: i for i, v in enumerate(view_ids)}
    lrank = {x: i for i, x in enumerate(light_ids)}
    pair_of_image = {s.id: (vrank[s.view], lrank[s.light]) for s in shots}
    centres = np.stack([np.asarray(capture.views[v].centre) for v in view_ids]).astype(np.float32)
    lpos = np.stack([np.asarray(capture.lights[x].position) for x in light_ids]).astype(np.float32)

    def directions(lo: int, hi: int) -> tuple[F32, F32]:
        return (local_dirs_kernel(centres, geo.pos, geo.frames, lo, hi),
                local_dirs_kernel(lpos, geo.pos, geo.frames, lo, hi))

    dense = write_dense(store, view_ids, light_ids, pair_of_image, directions,
                        chunk_texels=opt.chunk_texels)
    return {"shape": list(dense.shape), "views": len(view_ids), "lights": len(light_ids),
            "chunk_texels": dense.chunk_texels,
            "observed": int(dense.group.attrs["observed"])}, []
