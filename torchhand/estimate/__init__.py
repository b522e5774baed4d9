"""The estimator: the mixture's E-step, the constrained M-steps, the ECM loop and the tracker.

Works on tensors (``points (B, N, 3)`` + ``mask (B, N)``); knows nothing of files, and of cameras only their
centres (the hull-aware fit, :mod:`torchhand.estimate.hull`). The ECM function
is ``torchhand.ecm`` (or ``torchhand.estimate.ecm.ecm``): here ``ecm`` names its module; likewise
``torchhand.initialize`` is ``torchhand.estimate.initialize.initialize``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchhand.lazy import lazy_exports

_LAZY = {
    "ECMConfig": "torchhand.estimate.ecm",
    "ECMInfo": "torchhand.estimate.ecm",
    "WIDE_BASIN": "torchhand.estimate.ecm",
    "InitConfig": "torchhand.estimate.initialize",
    "InitInfo": "torchhand.estimate.initialize",
    "track": "torchhand.estimate.tracker",
    "TrackResult": "torchhand.estimate.tracker",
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
    from torchhand.estimate.ecm import WIDE_BASIN, ECMConfig, ECMInfo
    from torchhand.estimate.hull import HullConfig, fit_hull, hull_phantoms
    from torchhand.estimate.initialize import InitConfig, InitInfo
    from torchhand.estimate.tracker import TrackResult, track

__all__ = list(_LAZY)
