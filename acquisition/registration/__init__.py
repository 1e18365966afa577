"""Geometry registration (the ``register`` job): pycolmap SfM or known poses → Sim3 into
the rig frame → mesh (uploaded scan + ICP, visual hull, Poisson, or a plane) → UV atlas →
texel map. See :func:`register`, and :class:`RegistrationOutputs` for the files it hands
on to extraction (written and read back there)."""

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

__all__ = ["CameraResult", "Mesh", "Registered", "Registration", "RegistrationError",
           "RegistrationOptions", "RegistrationOutputs", "outputs", "read_ply", "register", "write_outputs",
           "write_ply"]
