"""Checkpoints of an extraction, one per batch of shots, so a retried extraction resumes.

:func:`acquisition.extract.extract` takes an optional :class:`BatchCheckpoint`. After each
batch of ``batch_images`` shots (view-major order: a batch is a chunk of views) it saves an
:class:`ExtractedBatch`: the batch's sample columns as they went to the store, and what the
extraction had accumulated by then (report counters, per-image entries, warnings, HDR
methods, a Debevec response). A later attempt loads the batches saved under the same
:func:`fingerprint` (same shots, texels and options), appends their columns to its store in
the same order (one batch in memory at a time), restores the accumulated state and extracts
the rest only: the store and the report (timings aside) equal those of an uninterrupted
run.

Pure: where batches are kept is the caller's business (the ``extract`` job keeps them as
blobs named by the job's checkpoint, ``service.jobs.pipeline``).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from acquisition.extract import ExtractReport, Shot

#: The sample columns of a batch (what ``SampleStoreWriter.append`` takes).
COLUMNS = ("texel", "image", "wi", "wo", "value", "weight")
_COUNTERS = ("n_candidates", "n_in_view", "n_visible", "n_lit")


@dataclass
class ExtractedBatch:
    """Batch ``index`` as extracted: its ``columns`` and the accumulated ``state`` after it
    (JSON-able: counters and masks so far, this batch's per-image entries, the warnings
    since the loop began, the HDR methods and the Debevec response seen so far)."""

    index: int
    columns: dict[str, NDArray[Any]]
    state: dict[str, Any]


class BatchCheckpoint(Protocol):
    """Where an extraction keeps its batches. ``load`` returns the states of the batches
    saved under ``fingerprint``, in order (a gap ends the list); ``columns(i)`` reads the
    columns of batch ``i`` of those, when the extraction appends them."""

    def load(self, fingerprint: str) -> list[dict[str, Any]]: ...

    def columns(self, index: int) -> dict[str, NDArray[Any]]: ...

    def save(self, fingerprint: str, batch: ExtractedBatch) -> None: ...


def fingerprint(shots: Sequence[Shot], n_texels: int, options: dict[str, Any],
                holdout: Sequence[int]) -> str:
    """What a saved batch is valid for: the shots in order, the texel count, the options."""
    key = json.dumps({"shots": [s.key for s in shots], "ids": [s.id for s in shots],
                      "texels": int(n_texels), "options": options,
                      "holdout": [int(i) for i in holdout]}, sort_keys=True, default=str)
    return hashlib.sha256(key.encode()).hexdigest()


def snapshot(report: ExtractReport, warnings: list[str], since_warning: int,
             since_image: int, methods: set[str], debevec: NDArray[np.float32] | None
             ) -> dict[str, Any]:
    """The accumulated state after a batch (see :class:`ExtractedBatch`)."""
    return {"counters": {k: int(getattr(report, k)) for k in _COUNTERS},
            "masked": {k: int(v) for k, v in report.masked.items()},
            "per_image": report.per_image[since_image:],
            "warnings": warnings[since_warning:],
            "methods": sorted(methods),
            "debevec": None if debevec is None else np.asarray(debevec).tolist()}


def restore(states: Sequence[dict[str, Any]], report: ExtractReport, warnings: list[str]
            ) -> tuple[set[str], NDArray[np.float32] | None]:
    """Put the states of the batches done (in order) back into ``report`` and ``warnings``;
    returns the HDR methods and the Debevec response they had seen."""
    last = states[-1]
    for k, v in last["counters"].items():
        setattr(report, k, int(v))
    report.masked.update({k: int(v) for k, v in last["masked"].items()})
    for state in states:
        report.per_image.extend(state["per_image"])
    warnings.extend(last["warnings"])
    deb = last.get("debevec")
    return set(last["methods"]), None if deb is None else np.asarray(deb, dtype=np.float32)
