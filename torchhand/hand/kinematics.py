"""Batched kinematics of the hand on tensors: the chain's forward kinematics, the palm transform, point
Jacobians of the articulated chain, and :func:`posed_state` (segment frames, Gaussians, keypoints and their
Jacobians from the chain's frames: the body of ``HandModel.state``).

The palm pose (translation ``c`` and axis-angle ``omega``, world frame) is applied outside the URDF chain,
because pytorch-kinematics has no floating base. Jacobians take the palm rotation as a local increment:
``R_palm <- R_palm exp(delta)``.

:func:`chain_transforms` is the chain's forward kinematics in plain tensor operations (no in-place writes, no
``autograd.Function``, no data-dependent control flow), so that ``torch.compile(fullgraph=True)``,
``torch.func.vmap``/``jacrev`` and second derivatives go through it. It runs the same floating-point operations
in the same order as pytorch-kinematics' ``forward_kinematics_tensor`` (0.10) and gives bit-identical
transforms; the topology comes from the chain pytorch-kinematics parsed (:class:`torchhand.hand.urdf.KinematicChain`).
"""

from __future__ import annotations

import numpy as np
import torch

from torchhand import so3
from torchhand.hand.state import HandState
from torchhand.layout import JOINTS, NUM_KEYPOINTS, NUM_PALM, NUM_PARAMS, NUM_SEGMENTS, PALM_R, PALM_T

__all__ = [
    "axis_angle_transforms",
    "chain_transforms",
    "palm_transform",
    "moving_joint_table",
    "point_jacobian",
    "posed_state",
]


def _homogeneous(R: torch.Tensor, t: torch.Tensor | None = None) -> torch.Tensor:
    """``[[R, t], [0, 1]] (..., 4, 4)`` of rotations ``R (..., 3, 3)`` and translations ``t (..., 3)`` (zero
    when ``None``), built without in-place writes (so ``vmap`` and double backward go through it)."""
    col = torch.zeros_like(R[..., :1]) if t is None else t[..., :, None]
    bottom = torch.cat([torch.zeros_like(R[..., :1, :]), torch.ones_like(R[..., :1, :1])], -1)  # (..., 1, 4)
    return torch.cat([torch.cat([R, col], -1), bottom], -2)


def palm_transform(pose: torch.Tensor) -> torch.Tensor:
    """World transform of the palm ``(..., 4, 4)`` from poses ``(..., D)``."""
    return _homogeneous(so3.exp(pose[..., PALM_R]), pose[..., PALM_T])


def axis_angle_transforms(axes: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Rotations by ``theta (...)`` about unit ``axes (..., 3)`` as homogeneous transforms ``(..., 4, 4)``.

    ``R = c I + (1 - c) k k^T + s [k]_x`` entry by entry, in the order pytorch-kinematics computes it.
    """
    c = torch.cos(theta)
    one_minus_c = 1 - c
    s = torch.sin(theta)
    kx, ky, kz = torch.unbind(axes, -1)
    rows = (
        (c + kx * kx * one_minus_c, kx * ky * one_minus_c - kz * s, kx * kz * one_minus_c + ky * s),
        (ky * kx * one_minus_c + kz * s, c + ky * ky * one_minus_c, ky * kz * one_minus_c - kx * s),
        (kz * kx * one_minus_c - ky * s, kz * ky * one_minus_c + kx * s, c + kz * kz * one_minus_c),
    )
    R = torch.stack([torch.stack(r, -1) for r in rows], -2)
    return _homogeneous(R)


def chain_transforms(
    theta: torch.Tensor,
    axes: torch.Tensor,
    offsets: torch.Tensor,
    is_revolute: torch.Tensor,
    frame_joint: tuple[int, ...],
    parent: tuple[int, ...],
    levels: tuple[tuple[int, ...], ...],
) -> torch.Tensor:
    """Forward kinematics of a tree of revolute and fixed joints: ``T_root_frame (F, B, 4, 4)``, frames first.

    Args:
        theta: ``(B, n)`` joint angles. axes: ``(n, 3)`` unit joint axes in the child frames.
        offsets: ``(F, 4, 4)`` fixed transform of each frame in its parent's (the joint origin).
        is_revolute: ``(F,)`` bool, whether a revolute joint moves the frame (else it is fixed to its parent).
        frame_joint: per frame the index of its joint (any index, e.g. 0, for fixed frames).
        parent: per frame the index of its parent frame (-1 for the root).
        levels: frame indices by depth, the root's level first (every frame's parent in an earlier level).

    Each frame is ``T_root_parent @ offset @ R(axis, theta)``; the frames of one level are one batched matmul.
    Differentiable by plain autograd (any order) in ``theta``, ``axes`` and ``offsets``.
    """
    B = theta.shape[0]
    F = offsets.shape[0]
    rev = axis_angle_transforms(axes.unsqueeze(0).expand(B, -1, -1), theta)  # (B, n, 4, 4)
    per_frame = rev[:, list(frame_joint)].permute(1, 0, 2, 3)  # (F, B, 4, 4)
    eye = torch.eye(4, dtype=theta.dtype, device=theta.device)
    joint = torch.where(is_revolute.reshape(-1, 1, 1, 1), per_frame, eye.reshape(1, 1, 4, 4).expand(F, B, 4, 4))
    local = offsets.unsqueeze(1) @ joint  # (F, B, 4, 4)
    starts = [level[0] for level in levels]
    if all(tuple(range(s, s + len(level))) == level for s, level in zip(starts, levels)) and starts[0] == 0:
        # frames numbered level by level (pytorch-kinematics numbers them breadth-first): one block per level,
        # each parent in the block before
        blocks = [local[: len(levels[0])]]
        for d in range(1, len(levels)):
            s, n = starts[d], len(levels[d])
            rows = [parent[i] - starts[d - 1] for i in levels[d]]
            blocks.append(blocks[-1][rows] @ local[s : s + n])
        return torch.cat(blocks)
    T: list[torch.Tensor | None] = [None] * F
    for i in levels[0]:
        T[i] = local[i]
    for level in levels[1:]:
        idx = list(level)
        world = torch.stack([T[parent[i]] for i in idx]) @ local[idx]
        for k, i in enumerate(idx):
            T[i] = world[k]
    return torch.stack(T)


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
    J = J.scatter(-1, index, cross.transpose(-1, -2))  # out of place: torch.func.vmap has a rule for it
    return J[..., :NUM_PARAMS]


def posed_state(
    pose: torch.Tensor,
    T_root_frames: torch.Tensor,
    means_local: torch.Tensor,
    covariances_local: torch.Tensor,
    joint_axes: torch.Tensor,
    point_joints: torch.Tensor,
    segment_moved_by: torch.Tensor,
    jacobians: str = "none",
) -> HandState:
    """The :class:`~torchhand.hand.state.HandState` of poses ``(B, 27)`` from their chain's forward kinematics.

    Args:
        pose: ``(B, 27)``; its palm transform (:func:`palm_transform`) places the chain in the world.
        T_root_frames: ``(B, 16 + 21 + 21, 4, 4)`` the chain's frames in its root: the 16 segments, the 21
            keypoint frames, then each joint's child frame (in :data:`~torchhand.layout.JOINT_NAMES` order).
        means_local: ``(16, 3)``, covariances_local: ``(16, 3, 3)`` the segment moments in the segment frames.
        joint_axes: ``(21, 3)`` the joint axes in their child frames. point_joints: ``(16 + 21, W)`` the joints
            that move each segment mean and keypoint (:func:`moving_joint_table`). segment_moved_by: ``(16, 21)``
            1 where a joint moves a segment.
        jacobians: ``"none"``, ``"keypoints"``, ``"segments"`` (no covariances) or ``"all"``
            (:data:`~torchhand.hand.state.Jacobians`).
    """
    K, J = NUM_SEGMENTS, NUM_KEYPOINTS
    T_palm = palm_transform(pose)[:, None]
    T_all = T_palm @ T_root_frames
    T_seg, T_kp, T_j = T_all[:, :K], T_all[:, K : K + J], T_all[:, K + J :]
    R = T_seg[..., :3, :3]
    means = (R @ means_local[..., None]).squeeze(-1) + T_seg[..., :3, 3]
    covs = None if jacobians == "segments" else R @ covariances_local @ R.transpose(-1, -2)
    keypoints = T_kp[..., :3, 3]
    st = HandState(T_seg, means, covs, keypoints)
    if jacobians == "none":
        return st
    axes = (T_j[..., :3, :3] @ joint_axes[..., None]).squeeze(-1)
    origins = T_j[..., :3, 3]
    R_palm, c = T_palm[:, 0, :3, :3], pose[:, PALM_T]
    if jacobians == "keypoints":
        st.J_keypoints = point_jacobian(keypoints, point_joints[K:], axes, origins, R_palm, c)
        return st
    if jacobians == "segments":
        st.J_means = point_jacobian(means, point_joints[:K], axes, origins, R_palm, c)
    else:
        points = torch.cat([means, keypoints], 1)
        Jp = point_jacobian(points, point_joints, axes, origins, R_palm, c)
        st.J_means, st.J_keypoints = Jp[:, :K], Jp[:, K:]
    Jr = pose.new_zeros(pose.shape[0], K, 3, NUM_PARAMS)
    Jr[..., PALM_R] = R_palm[:, None]
    Jr[..., JOINTS] = (axes[:, None] * segment_moved_by[None, :, :, None]).transpose(-1, -2)
    st.J_rotations = Jr
    return st
