"""Rig kinds and what each one means for the pipeline.

A rig kind is the one word of a manifest (``rig.kind``) that decides how a capture is
checked, registered, extracted and rendered synthetically. Every such decision is an
attribute of the kind's :class:`RigProfile`, looked up with :func:`profile`; no other module
compares kind names. Adding a rig kind is one :class:`RigKind` member and its profile here,
a synthetic scene (``acquisition.synthetic.SCENES``) and its tests.

=========  ===========  ================  ================  ========  ===============
kind       light frame  view poses        fixed directions  geometry  scale reference
=========  ===========  ================  ================  ========  ===============
dome       rig          needed            yes (dense)       hull      from the poses
coaxial    camera       optional (SfM)    no                hull      needed if no pose
planar     rig          needed            yes (dense)       plane     from the poses
=========  ===========  ================  ================  ========  ===============
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal


class RigKind(StrEnum):
    """The kind of rig that took a capture: dome (cameras and point lights fixed round the
    object), coaxial (a scanner whose light moves with its camera) or planar (fixed cameras
    and lights above a flat sample)."""

    DOME = "dome"
    COAXIAL = "coaxial"
    PLANAR = "planar"


#: Where a rig's lights are fixed: ``rig``, a ``position`` in the rig frame; ``camera``, an
#: ``offset`` in the frame of the camera of each image (the light moves with the camera).
LightFrame = Literal["rig", "camera"]
#: What registration meshes when the capture has no scan (``geometry='auto'``): the visual
#: hull of the object's silhouettes, or the plane of a flat sample.
DefaultGeometry = Literal["hull", "plane"]


@dataclass(frozen=True)
class RigProfile:
    """What a rig kind means to every stage of the pipeline."""

    #: The kind this profile describes.
    kind: RigKind
    #: Frame the lights are fixed in (see :data:`LightFrame`); the manifest's lights must
    #: give a ``position`` (``rig``) or an ``offset`` (``camera``), not the other.
    light_frame: LightFrame
    #: Every view needs a pose (``known`` or ``approximate``), from the manifest or the rig
    #: calibration; without it the views are registered by SfM.
    needs_view_poses: bool
    #: Views and lights sit at fixed, discrete places in the rig frame, so the samples form
    #: a dense (view × light × texel) tensor: the dense-tensor fit models apply.
    fixed_directions: bool
    #: Registration's geometry when the capture has no scan (see :data:`DefaultGeometry`).
    default_geometry: DefaultGeometry
    #: Nothing in the rig fixes metric scale: a capture with no view pose needs a
    #: ``scale_reference`` (a baseline between two views, or a board).
    needs_scale_reference: bool

    def __post_init__(self) -> None:
        if self.fixed_directions and (self.light_frame != "rig" or not self.needs_view_poses):
            raise ValueError(f"rig kind {self.kind.value}: fixed directions need lights in the "
                             "rig frame and a pose for every view")


PROFILES: dict[RigKind, RigProfile] = {p.kind: p for p in (
    RigProfile(RigKind.DOME, light_frame="rig", needs_view_poses=True, fixed_directions=True,
               default_geometry="hull", needs_scale_reference=False),
    RigProfile(RigKind.COAXIAL, light_frame="camera", needs_view_poses=False,
               fixed_directions=False, default_geometry="hull", needs_scale_reference=True),
    RigProfile(RigKind.PLANAR, light_frame="rig", needs_view_poses=True, fixed_directions=True,
               default_geometry="plane", needs_scale_reference=False),
)}


def rig_kind(name: str) -> RigKind:
    """The rig kind called ``name``; ValueError naming the kinds for any other string."""
    try:
        return RigKind(name)
    except ValueError:
        raise ValueError(f"unknown rig kind {name!r} ({', '.join(RigKind)})") from None


def profile(kind: RigKind | str) -> RigProfile:
    """The profile of rig kind ``kind`` (a :class:`RigKind` or its name)."""
    return PROFILES[rig_kind(kind)]


def kinds_where(test: Callable[[RigProfile], bool]) -> list[RigKind]:
    """The rig kinds whose profile passes ``test``, in :class:`RigKind` order (for messages
    such as "offset is only for coaxial rigs")."""
    return [k for k in RigKind if test(PROFILES[k])]


def names(kinds: list[RigKind] | None = None, conjunction: str = "or") -> str:
    """``kinds`` (default: all) as English: ``"dome, coaxial or planar"``."""
    words = [k.value for k in (list(RigKind) if kinds is None else kinds)]
    return words[0] if len(words) == 1 else f"{', '.join(words[:-1])} {conjunction} {words[-1]}"
