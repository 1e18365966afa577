"""Geometry registration (the ``register`` job): pycolmap SfM or known poses → Sim3 into
the rig frame → mesh (uploaded scan + ICP, visual hull, Poisson, or a plane) → UV atlas →
texel map. See :func:`register` and :func:`write_outputs`."""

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

__all__ = ["CameraResult", "Mesh", "Registration", "RegistrationError", "RegistrationOptions",
           "read_ply", "register", "write_outputs"]
