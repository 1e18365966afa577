"""Checkpoints of a registration, so a retried ``register`` job does not redo its poses.

:func:`acquisition.registration.register` takes an optional :class:`RegistrationCheckpoint`.
It saves twice, each time everything so far as one dict of arrays: when the poses are
known (structure from motion or triangulation, then the similarity to the rig frame) and
when the mesh is built (hull, stereo, Poisson or the scan's alignment, simplified): the
long native phases. A later attempt that loads them under the same :func:`fingerprint`
(same views, images and options) skips what they hold and goes on from there. What follows
is a function of the saved state and the images (the UV atlas aside, which Open3D lays out
differently on every run), so the outputs equal those of an uninterrupted run.

Pure: where the arrays are kept is the caller's business (the ``register`` job keeps them
as the job's checkpoint, ``service.jobs.pipeline``).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from acquisition.jsonable import jsonable
from acquisition.manifest import ResolvedCapture
from acquisition.registration.geometry import Mesh
from acquisition.registration.model import SparseModel
from acquisition.registration.options import RegistrationOptions

#: The phases a registration checkpoints after.
POSES, MESH = "poses", "mesh"


class RegistrationCheckpoint(Protocol):
    """Where a registration keeps its checkpoint: ``load`` returns what ``save`` stored
    under the same fingerprint, or None."""

    def load(self, fingerprint: str) -> dict[str, NDArray[Any]] | None: ...

    def save(self, fingerprint: str, arrays: dict[str, NDArray[Any]]) -> None: ...


def fingerprint(capture: ResolvedCapture, options: RegistrationOptions) -> str:
    """What a checkpoint is valid for: the views, the images and the options."""
    key = json.dumps({"views": sorted(capture.views),
                      "images": [[im.file, im.view, im.light] for im in capture.images],
                      "options": options.to_params()}, sort_keys=True, default=str)
    return hashlib.sha256(key.encode()).hexdigest()


def _text(obj: Any) -> NDArray[np.uint8]:
    return np.frombuffer(json.dumps(jsonable(obj)).encode(), dtype=np.uint8)


def poses_to_arrays(model: SparseModel, alignment: dict[str, Any]) -> dict[str, NDArray[Any]]:
    """The model and the alignment record as arrays (floats exact: JSON writes shortest
    round-trip reprs)."""
    views = sorted(model.cam_from_world)
    meta = {"phase": POSES, "frame": model.frame, "source": model.source, "views": views,
            "intrinsics": {s: [m, np.asarray(p, dtype=np.float64).tolist()]
                           for s, (m, p) in model.intrinsics.items()},
            "keypoints": model.keypoints, "attempts": model.attempts,
            "warnings": model.warnings, "alignment": alignment}
    return {"meta": _text(meta),
            "cam_from_world": np.array([model.cam_from_world[v] for v in views],
                                       dtype=np.float64).reshape(len(views), 3, 4),
            "points": np.asarray(model.points, dtype=np.float64).reshape(-1, 3),
            "point_errors": np.asarray(model.point_errors, dtype=np.float64),
            "track_lengths": np.asarray(model.track_lengths, dtype=np.int64)}


def poses_from_arrays(arrays: dict[str, NDArray[Any]]) -> tuple[SparseModel, dict[str, Any]]:
    meta = json.loads(np.asarray(arrays["meta"], dtype=np.uint8).tobytes().decode())
    if meta.get("phase") != POSES:
        raise ValueError(f"not a checkpoint of the poses: {meta.get('phase')!r}")
    cams = np.asarray(arrays["cam_from_world"], dtype=np.float64)
    model = SparseModel(
        meta["frame"], meta["source"],
        {v: cams[i].copy() for i, v in enumerate(meta["views"])},
        {s: (m, np.asarray(p, dtype=np.float64)) for s, (m, p) in meta["intrinsics"].items()},
        np.asarray(arrays["points"], dtype=np.float64),
        np.asarray(arrays["point_errors"], dtype=np.float64),
        np.asarray(arrays["track_lengths"], dtype=np.int64),
        {k: int(v) for k, v in meta["keypoints"].items()}, list(meta["attempts"]),
        list(meta["warnings"]))
    return model, dict(meta["alignment"])


def mesh_to_arrays(mesh: Mesh, stereo: NDArray[np.float64] | None,
                   info: dict[str, Any]) -> dict[str, NDArray[Any]]:
    """The built mesh, the stereo points and the geometry record (keys ``mesh_*``)."""
    out: dict[str, NDArray[Any]] = {
        "mesh_meta": _text({"phase": MESH, "info": info, "uvs": mesh.triangle_uvs is not None,
                            "stereo": stereo is not None}),
        "mesh_vertices": np.asarray(mesh.vertices, dtype=np.float64),
        "mesh_triangles": np.asarray(mesh.triangles, dtype=np.int32),
        "mesh_normals": np.asarray(mesh.vertex_normals, dtype=np.float64)}
    if mesh.triangle_uvs is not None:
        out["mesh_uvs"] = np.asarray(mesh.triangle_uvs, dtype=np.float64)
    if stereo is not None:
        out["mesh_stereo"] = np.asarray(stereo, dtype=np.float64)
    return out


def mesh_from_arrays(arrays: dict[str, NDArray[Any]]
                     ) -> tuple[Mesh, NDArray[np.float64] | None, dict[str, Any]] | None:
    """What :func:`mesh_to_arrays` saved, or None when the checkpoint has no mesh yet."""
    if "mesh_meta" not in arrays:
        return None
    meta = json.loads(np.asarray(arrays["mesh_meta"], dtype=np.uint8).tobytes().decode())
    mesh = Mesh(np.array(arrays["mesh_vertices"], dtype=np.float64),
                np.array(arrays["mesh_triangles"], dtype=np.int32),
                np.array(arrays["mesh_normals"], dtype=np.float64),
                np.array(arrays["mesh_uvs"], dtype=np.float64) if meta["uvs"] else None)
    stereo = np.array(arrays["mesh_stereo"], dtype=np.float64) if meta["stereo"] else None
    return mesh, stereo, dict(meta["info"])
