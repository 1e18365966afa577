"""Geometry registration (the ``register`` job): pycolmap SfM or known poses → Sim3 into
the rig frame → mesh (uploaded scan + ICP, visual hull, Poisson, or a plane) → UV atlas →
texel map. See :func:`register`, and :class:`RegistrationOutputs` for the files it hands
on to extraction (written and read back there).

The names are loaded on first use, so that ``acquisition.registration.options`` (checked
by the service at commit) and ``.errors`` import without pycolmap and Open3D."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from acquisition.registration import outputs
    from acquisition.registration.errors import RegistrationError
    from acquisition.registration.geometry import Mesh
    from acquisition.registration.options import RegistrationOptions
    from acquisition.registration.outputs import (
        CameraResult,
        Registered,
        RegistrationOutputs,
        read_ply,
        write_ply,
    )
    from acquisition.registration.pipeline import Registration, register, write_outputs

_WHERE = {"RegistrationError": "errors", "Mesh": "geometry", "RegistrationOptions": "options",
          "CameraResult": "outputs", "Registered": "outputs", "RegistrationOutputs": "outputs",
          "read_ply": "outputs", "write_ply": "outputs", "Registration": "pipeline",
          "register": "pipeline", "write_outputs": "pipeline"}

__all__ = ["CameraResult", "Mesh", "Registered", "Registration", "RegistrationError",
           "RegistrationOptions", "RegistrationOutputs", "outputs", "read_ply", "register",
           "write_outputs", "write_ply"]


def __getattr__(name: str) -> Any:
    if name == "outputs":
        value = importlib.import_module(f"{__name__}.outputs")
    elif name in _WHERE:
        value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value
