"""Checkpoints of a registration, so a retried ``register`` job does not redo its poses.

:func:`acquisition.registration.register` takes an optional :class:`RegistrationCheckpoint`.
When the poses are known (structure from motion or triangulation, then the similarity to
the rig frame: the long native phase) it saves the sparse model and the alignment as a dict
of arrays; a later attempt that loads them under the same :func:`fingerprint` (same views,
images and options) skips that phase and goes on from the saved model. What follows is a
function of the model and the images, so the outputs equal those of the run that saved it.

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
from acquisition.registration.model import SparseModel
from acquisition.registration.options import RegistrationOptions

#: The phase a registration checkpoints (the only one for now: meshing re-runs).
POSES = "poses"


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
