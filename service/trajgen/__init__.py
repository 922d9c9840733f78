"""trajgen: differentiable cubic-spiral trajectory generation for car-like robots (IRBFN)."""

from trajgen.core.solver import SolveResult, Status, solve
from trajgen.errors import InputFileError, InvalidRequest, ModelFileError, TrajgenError
from trajgen.limits import DEFAULT_VEHICLE, VehicleProfile

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_VEHICLE",
    "InputFileError",
    "InvalidRequest",
    "ModelFileError",
    "SolveResult",
    "Status",
    "TrajgenError",
    "VehicleProfile",
    "solve",
]
