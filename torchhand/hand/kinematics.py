"""Batched kinematics of the hand on tensors: the palm transform and point Jacobians of the articulated chain.

The palm pose (translation ``c`` and axis-angle ``omega``, world frame) is applied outside the URDF chain,
because pytorch-kinematics has no floating base. Jacobians take the palm rotation as a local increment:
``R_palm <- R_palm exp(delta)``.
"""

from __future__ import annotations

import numpy as np
import torch

from torchhand import so3
from torchhand.layout import NUM_PALM, NUM_PARAMS, PALM_R, PALM_T

__all__ = ["palm_transform", "moving_joint_table", "point_jacobian"]


def palm_transform(pose: torch.Tensor) -> torch.Tensor:
    """World transform of the palm ``(..., 4, 4)`` from poses ``(..., D)``."""
    T = torch.zeros(*pose.shape[:-1], 4, 4, dtype=pose.dtype, device=pose.device)
    T[..., :3, :3] = so3.exp(pose[..., PALM_R])
    T[..., :3, 3] = pose[..., PALM_T]
    T[..., 3, 3] = 1.0
    return T


def moving_joint_table(moved_by: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Compact form of an ``(M, 21)`` mask: joint indices ``(M, W)`` and validity ``(M, W)``, W = max count.

    Padding entries point at a dummy joint, index ``NUM_JOINTS`` (21).
    """
    counts = moved_by.sum(1).astype(int)
    W = max(1, int(counts.max()))
    idx = np.full((moved_by.shape[0], W), moved_by.shape[1], dtype=np.int64)
    for m, row in enumerate(moved_by):
        js = np.flatnonzero(row)
        idx[m, : len(js)] = js
    return idx, idx < moved_by.shape[1]


def point_jacobian(
    points: torch.Tensor,
    joint_idx: torch.Tensor,
    axes: torch.Tensor,
    origins: torch.Tensor,
    R_palm: torch.Tensor,
    centre: torch.Tensor,
) -> torch.Tensor:
    """Jacobian ``(B, M, 3, 27)`` of world points attached to the hand.

    Args:
        points: ``(B, M, 3)`` world positions.
        joint_idx: ``(M, W)`` indices of the joints that move each point (:func:`moving_joint_table`), padded
            with the dummy index 21.
        axes: ``(B, 21, 3)`` joint axes in world. origins: ``(B, 21, 3)`` points on the axes.
        R_palm: ``(B, 3, 3)`` palm rotation. centre: ``(B, 3)`` palm centre.

    For a revolute joint with world axis ``a`` through ``o``, ``dp/dtheta = a x (p - o)``; the palm
    translation is the identity and the local rotation increment gives ``(R_palm e_k) x (p - c)``.
    """
    B, M, _ = points.shape
    W = joint_idx.shape[1]
    J = points.new_zeros(B, M, 3, NUM_PARAMS + 1)  # one extra column for the dummy joint
    J[..., PALM_T] = torch.eye(3, dtype=points.dtype, device=points.device)
    J[..., PALM_R] = -so3.skew(points - centre[:, None, :]) @ R_palm[:, None]
    pad = axes.new_zeros(B, 1, 3)
    a = torch.cat([axes, pad], 1)[:, joint_idx]  # (B, M, W, 3); the dummy joint has a zero axis
    o = torch.cat([origins, pad], 1)[:, joint_idx]
    cross = torch.linalg.cross(a, points[:, :, None, :] - o, dim=-1)  # (B, M, W, 3)
    index = (joint_idx + NUM_PALM).expand(B, M, W)[:, :, None, :].expand(B, M, 3, W)
    J.scatter_(-1, index, cross.transpose(-1, -2))
    return J[..., :NUM_PARAMS]
