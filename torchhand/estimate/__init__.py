"""The estimator: the mixture's E-step, the constrained M-steps, the ECM loop and the tracker.

Works on tensors (``points (B, N, 3)`` + ``mask (B, N)``); knows nothing of files, and of cameras only their
centres (the hull-aware fit, :mod:`torchhand.estimate.hull`). No module shares a name with a function: ``ecm``
lives in :mod:`torchhand.estimate.em`, ``initialize`` in :mod:`torchhand.estimate.initialization`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchhand.lazy import lazy_exports

_LAZY = {
    "ECMConfig": "torchhand.estimate.em",
    "ECMInfo": "torchhand.estimate.em",
    "WIDE_BASIN": "torchhand.estimate.em",
    "ecm": "torchhand.estimate.em",
    "ecm_step": "torchhand.estimate.em",
    "initialize": "torchhand.estimate.initialization",
    "InitConfig": "torchhand.estimate.initialization",
    "InitInfo": "torchhand.estimate.initialization",
    "HealthConfig": "torchhand.estimate.health",
    "track": "torchhand.estimate.tracker",
    "TrackResult": "torchhand.estimate.tracker",
    "TrackConfig": "torchhand.estimate.track_config",
    "calibrate_shape": "torchhand.estimate.calibrate",
    "CalibrationConfig": "torchhand.estimate.calibrate",
    "CalibrationInfo": "torchhand.estimate.calibrate",
    "HullConfig": "torchhand.estimate.hull",
    "fit_hull": "torchhand.estimate.hull",
    "hull_phantoms": "torchhand.estimate.hull",
}
__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

if TYPE_CHECKING:
    from torchhand.estimate.calibrate import CalibrationConfig, CalibrationInfo, calibrate_shape
    from torchhand.estimate.em import WIDE_BASIN, ECMConfig, ECMInfo, ecm, ecm_step
    from torchhand.estimate.health import HealthConfig
    from torchhand.estimate.hull import HullConfig, fit_hull, hull_phantoms
    from torchhand.estimate.initialization import InitConfig, InitInfo, initialize
    from torchhand.estimate.track_config import TrackConfig
    from torchhand.estimate.tracker import TrackResult, track

__all__ = list(_LAZY)
