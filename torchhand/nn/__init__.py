"""The learning-pipeline layer: a differentiable mixture loss, a pose refiner with a gradient contract, and the
pieces of a network that predicts hand poses from voxels.

:func:`mixture_nll` / :class:`MixtureLoss` (:mod:`torchhand.nn.loss`): the observed-data negative
log-likelihood of voxels under the hand, differentiable in pose, points and shape.
:class:`HandRefiner` (:mod:`torchhand.nn.refiner`): batched ECM refinement as an ``nn.Module`` whose gradient
behaviour is chosen with ``backward="none" | "implicit" | "unroll"`` (:mod:`torchhand.nn.implicit`).
Learning pieces: the 6D rotation representation (:mod:`torchhand.nn.rotations`), the principal-axes canonical
frame of a point cloud (:mod:`torchhand.nn.frames`), the pose head with sigmoid joint limits
(:mod:`torchhand.nn.heads`) and the per-hypothesis and winner-takes-all losses (:mod:`torchhand.nn.hypotheses`);
``docs/training.md`` and ``scripts/train_refiner.py`` put them together.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchhand.lazy import lazy_exports

_LAZY = {
    "mixture_nll": "torchhand.nn.loss",
    "mixture_loglik": "torchhand.nn.loss",
    "MixtureLoss": "torchhand.nn.loss",
    "HandRefiner": "torchhand.nn.refiner",
    "RefinerResult": "torchhand.nn.refiner",
    "refiner_config": "torchhand.nn.refiner",
    "BACKWARD_MODES": "torchhand.nn.implicit",
    "rotation_6d_to_matrix": "torchhand.nn.rotations",
    "matrix_to_rotation_6d": "torchhand.nn.rotations",
    "canonical_frame": "torchhand.nn.frames",
    "to_canonical": "torchhand.nn.frames",
    "from_canonical": "torchhand.nn.frames",
    "axis_flips": "torchhand.nn.frames",
    "HEAD_OUTPUTS": "torchhand.nn.heads",
    "PoseHypotheses": "torchhand.nn.heads",
    "PoseHead": "torchhand.nn.heads",
    "bounded_joints": "torchhand.nn.heads",
    "bounded_logits": "torchhand.nn.heads",
    "decode_pose": "torchhand.nn.heads",
    "winner_takes_all": "torchhand.nn.hypotheses",
    "best_hypothesis": "torchhand.nn.hypotheses",
    "hypothesis_keypoints": "torchhand.nn.hypotheses",
    "hypothesis_keypoint_error": "torchhand.nn.hypotheses",
    "hypothesis_nll": "torchhand.nn.hypotheses",
}
__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

if TYPE_CHECKING:
    from torchhand.nn.frames import axis_flips, canonical_frame, from_canonical, to_canonical
    from torchhand.nn.heads import (
        HEAD_OUTPUTS,
        PoseHead,
        PoseHypotheses,
        bounded_joints,
        bounded_logits,
        decode_pose,
    )
    from torchhand.nn.hypotheses import (
        best_hypothesis,
        hypothesis_keypoint_error,
        hypothesis_keypoints,
        hypothesis_nll,
        winner_takes_all,
    )
    from torchhand.nn.implicit import BACKWARD_MODES
    from torchhand.nn.loss import MixtureLoss, mixture_loglik, mixture_nll
    from torchhand.nn.refiner import HandRefiner, RefinerResult, refiner_config
    from torchhand.nn.rotations import matrix_to_rotation_6d, rotation_6d_to_matrix

__all__ = list(_LAZY)
