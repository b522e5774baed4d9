"""The hand: its measured shape, the URDF and its kinematics, the :class:`HandModel`, and motions.

Knows nothing of voxels, cameras or files (beyond its own URDF and shape JSON).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchhand.lazy import lazy_exports

_LAZY = {
    "HandShape": "torchhand.hand.shape",
    "HandModel": "torchhand.hand.model",
    "HandState": "torchhand.hand.state",
    "retract_pose": "torchhand.hand.state",
    "motions": "torchhand.hand.motions",
    "sample_shapes": "torchhand.hand.anthropometry",
    "sample_shape_vectors": "torchhand.hand.anthropometry",
    "PosePrior": "torchhand.hand.prior",
    "prior": "torchhand.hand.prior",
}
__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

if TYPE_CHECKING:
    from torchhand.hand import motions, prior
    from torchhand.hand.anthropometry import sample_shape_vectors, sample_shapes
    from torchhand.hand.model import HandModel
    from torchhand.hand.prior import PosePrior
    from torchhand.hand.shape import HandShape
    from torchhand.hand.state import HandState, retract_pose

__all__ = list(_LAZY)
