"""torchhand: batched hand pose estimation from voxel data by Expectation-Constrained-Maximization.

The public names below are imported lazily (on first use), so ``import torchhand`` costs little more than
``import torch``. The subpackages follow the data flow: :mod:`torchhand.hand` (the model),
:mod:`torchhand.observe` (cameras, silhouettes, voxels), :mod:`torchhand.estimate` (E-step, M-steps, ECM,
tracking), :mod:`torchhand.nn` (the refiner and loss for learning pipelines), :mod:`torchhand.data` (files),
:mod:`torchhand.eval` (metrics, evaluation), :mod:`torchhand.bench`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchhand.errors import (
    DeviceError,
    DTypeError,
    FileFormatError,
    ModelError,
    NonFiniteError,
    ObservationError,
    OutputError,
    ShapeError,
    TorchhandError,
)
from torchhand.layout import JOINT_NAMES, KEYPOINT_NAMES, PARAM_NAMES, SEGMENT_NAMES
from torchhand.lazy import lazy_exports

__version__ = "0.1.0"

_LAZY = {
    "HandModel": "torchhand.hand.model",
    "HandShape": "torchhand.hand.shape",
    "ECMConfig": "torchhand.estimate.ecm",
    "ECMInfo": "torchhand.estimate.ecm",
    "WIDE_BASIN": "torchhand.estimate.ecm",
    "ecm": "torchhand.estimate.ecm",
    "initialize": "torchhand.estimate.initialize",
    "InitConfig": "torchhand.estimate.initialize",
    "InitInfo": "torchhand.estimate.initialize",
    "track": "torchhand.estimate.tracker",
    "TrackResult": "torchhand.estimate.tracker",
    "calibrate_shape": "torchhand.estimate.calibrate",
    "CalibrationConfig": "torchhand.estimate.calibrate",
    "CalibrationInfo": "torchhand.estimate.calibrate",
    "fit_hull": "torchhand.estimate.hull",
    "HullConfig": "torchhand.estimate.hull",
    "nn": "torchhand.nn",
    "SolverInfo": "torchhand.solver",
    "gauss_newton": "torchhand.solver",
}
__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

if TYPE_CHECKING:
    from torchhand.estimate.calibrate import CalibrationConfig, CalibrationInfo, calibrate_shape
    from torchhand.estimate.ecm import WIDE_BASIN, ECMConfig, ECMInfo, ecm
    from torchhand.estimate.hull import HullConfig, fit_hull
    from torchhand.estimate.initialize import InitConfig, InitInfo, initialize
    from torchhand.estimate.tracker import TrackResult, track
    from torchhand.hand.model import HandModel
    from torchhand.hand.shape import HandShape
    from torchhand.solver import SolverInfo, gauss_newton

__all__ = [
    "__version__",
    "HandModel",
    "ECMConfig",
    "ECMInfo",
    "WIDE_BASIN",
    "ecm",
    "track",
    "TrackResult",
    "initialize",
    "InitConfig",
    "InitInfo",
    "calibrate_shape",
    "CalibrationConfig",
    "CalibrationInfo",
    "fit_hull",
    "HullConfig",
    "HandShape",
    "PARAM_NAMES",
    "JOINT_NAMES",
    "KEYPOINT_NAMES",
    "SEGMENT_NAMES",
    "SolverInfo",
    "gauss_newton",
    "nn",
    "TorchhandError",
    "ShapeError",
    "DTypeError",
    "NonFiniteError",
    "DeviceError",
    "ModelError",
    "FileFormatError",
    "ObservationError",
    "OutputError",
]
