"""Tracking: S sequences x T frames, batched over the sequences, each frame started from the previous one."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from tqdm.auto import tqdm

from torchhand import so3
from torchhand.errors import ShapeError, check_mask, check_same_device, check_tensor
from torchhand.estimate.ecm import ECMConfig, ecm, estimate_voxel_size
from torchhand.hand.model import HandModel
from torchhand.layout import NUM_KEYPOINTS, NUM_PARAMS, PALM_R

__all__ = ["TrackResult", "track", "predict_constant_velocity"]


@dataclass
class TrackResult:
    """Per-frame results, each ``(S, T, ...)``: pose ``(S, T, 27)``, keypoints ``(S, T, 21, 3)``, loglik,
    iterations, converged and empty flags ``(S, T)``, mixing weights ``(S, T, K)``."""

    pose: torch.Tensor
    keypoints: torch.Tensor
    loglik: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    empty: torch.Tensor
    weights: torch.Tensor

    def sequence(self, s: int) -> TrackResult:
        """The result of sequence ``s`` alone (leading dim kept as 1)."""
        return TrackResult(*(getattr(self, f)[s : s + 1] for f in self.__dataclass_fields__))


def predict_constant_velocity(model: HandModel, prev: torch.Tensor, prev2: torch.Tensor) -> torch.Tensor:
    """Constant-velocity prediction ``(B, 27)`` from the two previous poses; rotation on the manifold."""
    pred = 2 * prev - prev2
    R1, R2 = so3.exp(prev[:, PALM_R]), so3.exp(prev2[:, PALM_R])
    pred[:, PALM_R] = so3.log(R1 @ R2.transpose(-1, -2) @ R1)
    return model.clamp(pred)


def track(
    model: HandModel,
    points: torch.Tensor,
    mask: torch.Tensor,
    init_pose: torch.Tensor | None = None,
    init_keypoints: torch.Tensor | None = None,
    config: ECMConfig | None = None,
    velocity: bool = True,
    progress: bool = False,
) -> TrackResult:
    """Track S sequences of T voxel frames together.

    Args:
        points: ``(S, T, N, 3)`` voxel centres, padded; mask: ``(S, T, N)`` bool. Sequences of different
            lengths are padded with empty frames (mask all False), which keep the previous pose and are flagged.
        init_pose: ``(S, 27)`` pose of frame 0's start; or init_keypoints: ``(S, 21, 3)``, fitted by
            :meth:`HandModel.fit_keypoints`.
        config: the ECM settings. velocity: start each frame from a constant-velocity prediction of the two
            previous poses (``False``: from the previous pose, the paper's warm start). progress: show a progress
            bar over frames.

    Returns:
        A :class:`TrackResult`. Every pose lies within the joint limits.
    """
    check_tensor(points, "S T N 3", "points")
    check_mask(mask, points)
    check_same_device(points, mask, model.lower, names=("points", "mask", "model"))
    S, T = points.shape[:2]
    if (init_pose is None) == (init_keypoints is None):
        raise ValueError("track: give exactly one of init_pose (S, 27) or init_keypoints (S, 21, 3)")
    if init_pose is not None:
        check_tensor(init_pose, f"S {NUM_PARAMS}", "init_pose")
        if init_pose.shape[0] != S:
            raise ShapeError(f"init_pose: expected {S} poses (one per sequence), got {init_pose.shape[0]}")
        pose = model.clamp(init_pose.to(points.dtype))
    else:
        check_tensor(init_keypoints, f"S {NUM_KEYPOINTS} 3", "init_keypoints")
        if init_keypoints.shape[0] != S:
            raise ShapeError(f"init_keypoints: expected {S} sets, got {init_keypoints.shape[0]}")
        pose = model.fit_keypoints(init_keypoints.to(points.dtype))
    config = config or ECMConfig()
    if config.outliers and config.outlier_density == "occupied" and config.voxel_size is None:
        # the voxel spacing is a property of the sequence: estimate it once, from each sequence's frame 0
        config = dataclasses.replace(config, voxel_size=estimate_voxel_size(points[:, 0], mask[:, 0].bool()))
    log_weights = None
    prev2 = None
    out = {k: [] for k in ("pose", "loglik", "iterations", "converged", "empty", "weights")}
    for t in tqdm(range(T), desc="tracking", unit="frame", disable=not progress, leave=False):
        start = pose
        if velocity and prev2 is not None:
            start = predict_constant_velocity(model, pose, prev2)
        new_pose, new_lw, info = ecm(model, points[:, t], mask[:, t], start, log_weights, config)
        # an empty frame keeps the previous pose (not the prediction) and its weights
        new_pose = torch.where(info.empty[:, None], pose, new_pose)
        if log_weights is not None:
            new_lw = torch.where(info.empty[:, None], log_weights, new_lw)
        prev2, pose, log_weights = pose, new_pose, new_lw
        out["pose"].append(pose)
        out["loglik"].append(info.loglik)
        out["iterations"].append(info.iterations)
        out["converged"].append(info.converged)
        out["empty"].append(info.empty)
        out["weights"].append(info.weights)
    stacked = {k: torch.stack(v, 1) for k, v in out.items()}
    kp = model.keypoints(stacked["pose"])
    return TrackResult(keypoints=kp, **stacked)
