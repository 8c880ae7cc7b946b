"""Typed exceptions of hzd-pin.

Every error a user can cause (bad URDF, bad ground definition, out-of-range
parameter, gait file of another version, ...) is raised as a subclass of
:class:`HzdPinError` with a one-line message that says what is wrong and what
to do.  The CLI turns these into one line on stderr and a non-zero exit.
"""

__all__ = ["HzdPinError", "ParameterError", "UrdfError", "TopologyError", "GroundModelError", "GaitFormatError", "SimulationFormatError", "OutputError"]


class HzdPinError(Exception):
    """Base class of all user-facing hzd-pin errors."""


class ParameterError(HzdPinError, ValueError):
    """An option or argument is out of range or of the wrong type."""


class UrdfError(HzdPinError):
    """The URDF file is missing, unreadable or malformed."""


class TopologyError(HzdPinError):
    """The URDF describes a robot that is not a planar five-link biped."""


class GroundModelError(HzdPinError, ValueError):
    """A ground/contact law definition is unknown, incomplete or out of range."""


class GaitFormatError(HzdPinError):
    """A gait file is not a valid ``hzd-pin.gait`` file of a supported version."""


class SimulationFormatError(HzdPinError):
    """A file is not a valid ``hzd-pin.sim`` simulation (``SIM.npz``) of a supported version."""


class OutputError(HzdPinError):
    """An output file cannot be written where it was asked for."""
