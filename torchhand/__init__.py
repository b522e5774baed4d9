"""torchhand: batched hand pose estimation from voxel data by Expectation-Constrained-Maximization.

The public names below are imported lazily (on first use), so ``import torchhand`` costs little more than
``import torch``. The subpackages follow the data flow: :mod:`torchhand.hand` (the model),
:mod:`torchhand.observe` (cameras, silhouettes, voxels), :mod:`torchhand.estimate` (E-step, M-steps, ECM,
tracking), :mod:`torchhand.nn` (the refiner and loss for learning pipelines), :mod:`torchhand.data` (files),
:mod:`torchhand.eval` (metrics, evaluation), then the applications (the CLI, demo, viewer, label generator).
Benchmarks and the worked training example live beside the package, under ``scripts/``.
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
    set_value_checks,
    value_checks,
)
from torchhand.layout import JOINT_NAMES, KEYPOINT_NAMES, PARAM_NAMES, SEGMENT_NAMES
from torchhand.lazy import lazy_exports
from torchhand.version import __version__

_LAZY = {
    "HandModel": "torchhand.hand.model",
    "HandShape": "torchhand.hand.shape",
    "ECMConfig": "torchhand.estimate.em",
    "ECMInfo": "torchhand.estimate.em",
    "WIDE_BASIN": "torchhand.estimate.em",
    "ecm": "torchhand.estimate.em",
    "ecm_step": "torchhand.estimate.em",
    "HealthConfig": "torchhand.estimate.health",
    "initialize": "torchhand.estimate.initialization",
    "InitConfig": "torchhand.estimate.initialization",
    "InitInfo": "torchhand.estimate.initialization",
    "track": "torchhand.estimate.tracker",
    "TrackResult": "torchhand.estimate.tracker",
    "TrackConfig": "torchhand.estimate.track_config",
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
    from torchhand.estimate.em import WIDE_BASIN, ECMConfig, ECMInfo, ecm, ecm_step
    from torchhand.estimate.health import HealthConfig
    from torchhand.estimate.hull import HullConfig, fit_hull
    from torchhand.estimate.initialization import InitConfig, InitInfo, initialize
    from torchhand.estimate.track_config import TrackConfig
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
    "ecm_step",
    "HealthConfig",
    "track",
    "TrackResult",
    "TrackConfig",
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
    "set_value_checks",
    "value_checks",
]
