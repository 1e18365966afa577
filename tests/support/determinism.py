"""One capture through registration → extraction → a microfacet fit, in-process, with a
digest of every intermediate: what ``tests/integration/test_determinism.py`` compares
between two processes.

Run as ``python -m tests.support.determinism MANIFEST WORKDIR [REGISTER_OPTIONS_JSON]``:
prints the digests as one JSON object.
"""

from __future__ import annotations

import hashlib
import io
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from acquisition.extract import ExtractOptions, extract, with_cameras
from acquisition.registration import RegistrationOptions, register, write_outputs
from acquisition.samples_store import SampleStore
from acquisition.texels import ARRAYS
from fitting.microfacet import Microfacet
from storage.package import split_model_arrays, write_package
from tests.support.fidelity import files_of, load_capture


def digest(*arrays: Any) -> str:
    """sha256 of arrays' dtypes, shapes and bytes."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def run_chain(manifest: Path, work: Path, register_options: dict[str, Any]) -> dict[str, Any]:
    """Register, extract and fit ``manifest``; digests of every intermediate and the package."""
    capture = load_capture(manifest)
    files = files_of(manifest)
    reg = register(capture, files, RegistrationOptions.from_params(register_options),
                   workdir=work / "colmap")
    out = write_outputs(reg, work / "registration")
    poses = {v: c.cam_from_world for v, c in reg.cameras.items()
             if c.registered and c.cam_from_world is not None}
    cap = with_cameras(capture, poses)
    cap = replace(cap, images=[im for im in cap.images if im.view in poses])
    extract(cap, reg.texels, reg.mesh.vertices, reg.mesh.triangles, files,
            work / "samples.zarr", ExtractOptions.from_params({}))
    store = SampleStore.open(work / "samples.zarr")
    samples, image = store.read_all()
    train = samples.take(samples.weight > 0)
    model = Microfacet()
    model.fit(train, n_texels=store.n_texels)
    arrays, meta = split_model_arrays(model.to_arrays())
    buf = io.BytesIO()
    write_package(buf, model="microfacet", arrays=arrays, meta=meta)
    atlas = reg.report["atlas"]
    return {
        "poses_from": reg.report["poses"],
        "poses": digest(*(poses[v] for v in sorted(poses))),
        "points": digest(reg.points),
        "mesh": {"vertices": digest(reg.mesh.vertices), "triangles": digest(reg.mesh.triangles),
                 "uvs": digest(reg.mesh.triangle_uvs)},
        "mesh.ply": hashlib.sha256(out.mesh.read_bytes()).hexdigest(),
        "cameras.json": hashlib.sha256(out.cameras.read_bytes()).hexdigest(),
        "atlas": {"texels": len(reg.texels), "resolution": atlas["resolution"],
                  "charts": atlas.get("charts")},
        "texels": digest(*(getattr(reg.texels, name) for name in ARRAYS)),
        "samples": {"n": len(samples), "holdout": store.holdout_images,
                    "arrays": digest(samples.texel, samples.wi, samples.wo, samples.value,
                                     samples.weight, image)},
        "package": hashlib.sha256(buf.getvalue()).hexdigest(),
        "package_bytes": len(buf.getvalue()),
    }


if __name__ == "__main__":
    opts = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
    print(json.dumps(run_chain(Path(sys.argv[1]), Path(sys.argv[2]), opts)))
