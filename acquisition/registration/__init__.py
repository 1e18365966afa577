"""Geometry registration (the ``register`` job): pycolmap SfM or known poses → Sim3 into
the rig frame → mesh (uploaded scan + ICP, visual hull, Poisson, or a plane) → UV atlas →
texel map. See :func:`register` and :func:`write_outputs`.

The names are loaded on first use, so that ``acquisition.registration.options`` (checked
by the service at commit) and ``.errors`` import without pycolmap and Open3D."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from acquisition.registration.errors import RegistrationError
    from acquisition.registration.geometry import Mesh
    from acquisition.registration.options import RegistrationOptions
    from acquisition.registration.pipeline import (
        CameraResult,
        Registration,
        read_ply,
        register,
        write_outputs,
    )

_WHERE = {"RegistrationError": "errors", "Mesh": "geometry", "RegistrationOptions": "options",
          "CameraResult": "pipeline", "Registration": "pipeline", "read_ply": "pipeline",
          "register": "pipeline", "write_outputs": "pipeline"}

__all__ = ["CameraResult", "Mesh", "Registration", "RegistrationError", "RegistrationOptions",
           "read_ply", "register", "write_outputs"]


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    globals()[name] = value
    return value
