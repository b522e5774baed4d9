"""torchhand: batched hand pose estimation from voxel data by Expectation-Constrained-Maximization."""

__version__ = "0.1.0"

from .ecm import WIDE_BASIN, ECMConfig, ECMInfo, ecm
from .errors import (
    DeviceError,
    DTypeError,
    FileFormatError,
    ModelError,
    NonFiniteError,
    ObservationError,
    ShapeError,
    TorchhandError,
)
from .model import PARAM_NAMES, HandModel
from .shape import JOINT_NAMES, KEYPOINT_NAMES, SEGMENT_NAMES, HandShape
from .solver import SolverInfo, gauss_newton
from .tracker import TrackResult, track

__all__ = [
    "__version__",
    "HandModel",
    "ECMConfig",
    "ECMInfo",
    "WIDE_BASIN",
    "ecm",
    "track",
    "TrackResult",
    "HandShape",
    "PARAM_NAMES",
    "JOINT_NAMES",
    "KEYPOINT_NAMES",
    "SEGMENT_NAMES",
    "SolverInfo",
    "gauss_newton",
    "TorchhandError",
    "ShapeError",
    "DTypeError",
    "NonFiniteError",
    "DeviceError",
    "ModelError",
    "FileFormatError",
    "ObservationError",
]
