"""Losses of several pose hypotheses per sample, and the winner-takes-all loss that trains them.

A point cloud in its principal-axes frame leaves the hand's orientation ambiguous up to the sign flips of the
axes (:func:`torchhand.nn.axis_flips`); a head with H hypotheses (:class:`torchhand.nn.PoseHead`) covers them,
and the winner-takes-all loss (:func:`winner_takes_all`: the best hypothesis' loss plus a small share of the
mean, so that no hypothesis is left untrained) trains each on the samples it explains best. The per-hypothesis
losses:

- :func:`hypothesis_keypoint_error`: the mean keypoint distance to label keypoints (supervised);
- :func:`hypothesis_nll`: :func:`torchhand.nn.mixture_nll` of the voxels per valid voxel (self-supervised: no
  label is read), which also picks the hypothesis at test time (:func:`best_hypothesis`).

Both move the data into each hypothesis' palm frame (points ``R^T (q - t)``) and use its pose with the palm at the
origin (:meth:`~torchhand.nn.PoseHypotheses.local_pose`): the losses are invariant under a rigid motion of hand
and data, and the rotation needs no logarithm inside the graph.

Shapes: ``...`` leading dims (B samples), H hypotheses, N points (padded, ``mask``), J = 21 keypoints.
"""

from __future__ import annotations

import torch

from torchhand.errors import ShapeError, TorchhandError, check_mask, check_shape, check_tensor
from torchhand.hand.model import HandModel
from torchhand.layout import NUM_KEYPOINTS, NUM_PARAMS
from torchhand.nn.heads import PoseHypotheses
from torchhand.nn.loss import mixture_nll

__all__ = [
    "winner_takes_all",
    "best_hypothesis",
    "hypothesis_keypoints",
    "hypothesis_keypoint_error",
    "hypothesis_nll",
]

_REDUCTIONS = ("mean", "sum", "none")


def winner_takes_all(losses: torch.Tensor, relax: float = 0.05, reduction: str = "mean") -> torch.Tensor:
    """The relaxed winner-takes-all loss of per-hypothesis losses ``losses (..., H)``:
    ``min_h L_h + relax * mean_h L_h`` per sample.

    ``reduction``: ``"none"`` gives ``(...)``; ``"mean"`` / ``"sum"`` reduce over the samples to a scalar, as
    ``amin.mean() + relax * losses.mean()`` (the same value as the mean of the per-sample losses). The gradient
    reaches the best hypothesis of each sample fully and every hypothesis by ``relax / H``.

    Raises:
        ShapeError, DTypeError: unless ``losses`` is a floating-point tensor with at least one dim;
        TorchhandError: for an unknown ``reduction``.
    """
    check_tensor(losses, "... H", "losses", finite=False)
    if reduction not in _REDUCTIONS:
        raise TorchhandError(f"reduction: expected one of {_REDUCTIONS}, got {reduction!r}")
    best = losses.amin(-1)
    if reduction == "mean":
        return best.mean() + relax * losses.mean()
    if reduction == "sum":
        return best.sum() + relax * losses.mean(-1).sum()
    return best + relax * losses.mean(-1)


def best_hypothesis(losses: torch.Tensor) -> torch.Tensor:
    """The index ``(...)`` (long) of the lowest of ``losses (..., H)``, for :meth:`PoseHypotheses.select`."""
    check_tensor(losses, "... H", "losses", finite=False)
    return losses.argmin(-1)


def _flat(hyp: PoseHypotheses) -> tuple[tuple[int, ...], torch.Tensor]:
    if not isinstance(hyp, PoseHypotheses):
        raise TorchhandError(f"hypotheses: expected PoseHypotheses, got {type(hyp).__name__}")
    lead = tuple(hyp.joints.shape[:-1])
    return lead, hyp.local_pose().reshape(-1, NUM_PARAMS)


def hypothesis_keypoints(model: HandModel, hyp: PoseHypotheses) -> torch.Tensor:
    """Keypoints ``(..., 21, 3)`` of hypotheses with leading dims ``(...)`` in their working frame:
    ``R k + t`` for the keypoints ``k`` of the local pose (differentiable forward kinematics)."""
    lead, pose = _flat(hyp)
    local = model.keypoints(pose).reshape(*lead, NUM_KEYPOINTS, 3)
    return local @ hyp.R.transpose(-1, -2) + hyp.t[..., None, :]


def hypothesis_keypoint_error(model: HandModel, hyp: PoseHypotheses, keypoints: torch.Tensor) -> torch.Tensor:
    """The mean keypoint distance (m) ``(..., H)`` of ``(..., H)`` hypotheses to ``keypoints (..., 21, 3)`` (the
    same frame as the hypotheses).

    Raises:
        ShapeError, DTypeError: unless ``keypoints`` is a floating-point ``(..., 21, 3)`` tensor whose leading dims
        are the hypotheses' without H.
    """
    check_tensor(keypoints, f"... {NUM_KEYPOINTS} 3", "keypoints", finite=False)
    lead = tuple(hyp.joints.shape[:-2])
    if tuple(keypoints.shape[:-2]) != lead:
        raise ShapeError(f"keypoints: expected leading dims {lead} like the hypotheses', got {tuple(keypoints.shape)}")
    kp = hypothesis_keypoints(model, hyp)
    return (kp - keypoints[..., None, :, :]).norm(dim=-1).mean(-1)


def hypothesis_nll(
    model: HandModel,
    hyp: PoseHypotheses,
    points: torch.Tensor,
    mask: torch.Tensor,
    extra_variance: float = 0.0,
    **nll_options,
) -> torch.Tensor:
    """:func:`torchhand.nn.mixture_nll` per valid voxel ``(..., H)`` of ``(..., H)`` hypotheses for the voxels
    ``points (..., N, 3)``, ``mask (..., N)`` (bool) in their working frame.

    Each hypothesis sees the voxels moved into its palm frame, ``R^T (q - t)``, against its pose with the palm at
    the origin. ``extra_variance`` (m^2) blurs the loss (wider basin, e.g. coarse to fine over training);
    ``nll_options`` go to :func:`~torchhand.nn.mixture_nll` as they are. The number of valid voxels only
    normalises (clamped at 1); a sample without valid voxels gives 0.

    Raises:
        ShapeError, DTypeError: for points or mask of the wrong shape or dtype, or leading dims unlike the
        hypotheses' without H.
    """
    check_tensor(points, "... N 3", "points", finite=False)
    check_mask(mask, points)
    lead = tuple(hyp.joints.shape[:-2])
    if tuple(points.shape[:-2]) != lead:
        raise ShapeError(f"points: expected leading dims {lead} like the hypotheses', got {tuple(points.shape)}")
    H = check_shape(hyp.joints, "... H 21", "joints")["H"]
    _, pose = _flat(hyp)
    local = (points[..., None, :, :] - hyp.t[..., None, :]) @ hyp.R  # rows are (R^T (q - t))^T
    m = mask[..., None, :].expand(*lead, H, -1).reshape(-1, mask.shape[-1])
    nll = mixture_nll(
        model, pose, local.reshape(-1, points.shape[-2], 3), m, extra_variance=extra_variance, **nll_options
    )
    return nll.reshape(*lead, H) / mask.sum(-1, keepdim=True).clamp(min=1).to(nll.dtype)
