"""Shots and the held-out split: images grouped into HDR observations (an EXR, or the LDR
images of one bracket), ``prefer`` applied where a (view, light) has both, and a seeded,
order-independent choice of whole shots held out for validation."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from acquisition.extract_options import Prefer
from acquisition.imageio import EXR_SUFFIXES
from acquisition.manifest import ResolvedCapture, ResolvedImage


@dataclass(frozen=True)
class Shot:
    """One HDR observation: an EXR image, or the LDR images of one bracket."""

    id: int  # the manifest index of its first image: the ``image`` column of the store
    view: str
    light: str
    images: tuple[ResolvedImage, ...]
    linear: bool  # EXR (linear) rather than LDR codes

    @property
    def key(self) -> str:
        return f"{self.view}/{self.light}/{self.images[0].file}"


def group_shots(capture: ResolvedCapture, prefer: Prefer = "exr") -> list[Shot]:
    """Group images into shots (brackets merged) and apply ``prefer`` to duplicates."""
    groups: dict[str, list[ResolvedImage]] = {}
    for im in capture.images:
        linear = Path(im.file).suffix.lower() in EXR_SUFFIXES
        key = f"b:{im.bracket}" if (im.bracket and not linear) else f"i:{im.index}"
        groups.setdefault(key, []).append(im)
    shots = []
    for ims in groups.values():
        ims = sorted(ims, key=lambda i: i.exposure_s)
        linear = Path(ims[0].file).suffix.lower() in EXR_SUFFIXES
        shots.append(Shot(min(i.index for i in ims), ims[0].view, ims[0].light, tuple(ims),
                          linear))
    if prefer != "all":
        kinds: dict[tuple[str, str], set[bool]] = {}
        for s in shots:
            kinds.setdefault((s.view, s.light), set()).add(s.linear)
        want = prefer == "exr"
        shots = [s for s in shots if len(kinds[(s.view, s.light)]) == 1 or s.linear == want]
    return sorted(shots, key=lambda s: s.id)


def holdout_split(shots: Sequence[Shot], fraction: float, seed: int) -> list[int]:
    """A stable, seeded choice of whole shots for validation: the ``round(fraction·n)``
    shots with the smallest blake2b(seed, view, light, file) (≥ 1 if fraction > 0 and
    n ≥ 2, ≤ n − 1). Independent of the order of the shots."""
    n = len(shots)
    if fraction <= 0 or n < 2:
        return []
    k = min(n - 1, max(1, round(fraction * n)))

    def h(s: Shot) -> bytes:
        return hashlib.blake2b(f"{seed}\x00{s.key}".encode(), digest_size=16).digest()

    return sorted(s.id for s in sorted(shots, key=h)[:k])
