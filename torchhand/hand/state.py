"""What the hand model computes and from what: the posed :class:`HandState`, the shape's :class:`HandGeometry`
(and the cylinder geometry of a shape vector), and :func:`retract_pose`, the pose update on the manifold.

Plain dataclasses and tensor functions; :class:`~torchhand.hand.model.HandModel` fills and uses them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

import torch

from torchhand import so3
from torchhand.hand.shape import shape_geometry
from torchhand.layout import JOINTS, NUM_SEGMENTS, PALM_R, PALM_T

__all__ = ["HandGeometry", "HandState", "Jacobians", "cylinder_geometry", "principal_axes", "retract_pose"]

#: what :meth:`HandModel.state <torchhand.hand.model.HandModel.state>` differentiates: nothing, the keypoints,
#: the segments (means and rotations, what the estimator needs) or all of them
Jacobians = Literal["none", "keypoints", "segments", "all"]


def retract_pose(pose: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Apply an increment ``delta (..., 27)`` to ``pose (..., 27)``; the palm rotation on the manifold.

    ``R <- R exp(delta[3:6])`` (a local increment), translation and joints add.
    """
    out = pose + delta
    rotation = so3.compose_local(pose[..., PALM_R], delta[..., PALM_R])
    return torch.cat([out[..., PALM_T], rotation, out[..., JOINTS]], -1)


@dataclass
class HandState:
    """Everything forward kinematics gives for poses ``(..., 27)``; every field keeps the poses' leading dims.

    Attributes:
        T_world_segment: ``(..., 16, 4, 4)``. means: ``(..., 16, 3)``. covariances: ``(..., 16, 3, 3)``
        (``None`` with ``jacobians="segments"``: the estimator builds its precisions from the rotations).
        keypoints: ``(..., 21, 3)``.
        J_means: ``(..., 16, 3, 27)``, J_rotations: ``(..., 16, 3, 27)`` (world angular velocity per
        parameter), J_keypoints: ``(..., 21, 3, 27)``; ``None`` unless asked for.
    """

    T_world_segment: torch.Tensor
    means: torch.Tensor
    covariances: torch.Tensor | None
    keypoints: torch.Tensor
    J_means: torch.Tensor | None = None
    J_rotations: torch.Tensor | None = None
    J_keypoints: torch.Tensor | None = None

    def reshape(self, *lead: int) -> HandState:
        """The same state with the leading (batch) dims reshaped to ``lead``."""
        tails = {"T_world_segment": 3, "means": 2, "covariances": 3, "keypoints": 2}
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            n = tails.get(f.name, 3)
            out[f.name] = None if v is None else v.reshape(*lead, *v.shape[v.dim() - n :])
        return HandState(**out)


# a pytree node (its fields the children, ``None`` ones empty), so that ``torch.func.vmap``/``jacrev`` and
# ``torch.compile`` take a function returning a HandState (``vmap(model.state)``) like one returning tensors
torch.export.register_dataclass(HandState, serialized_type_name="torchhand.hand.state.HandState")


@dataclass
class HandGeometry:
    """The shape-derived tensors the kinematics use (differentiable in ``shape_vector`` for a learnable shape).

    Attributes:
        chain_offsets: ``(F, 4, 4)`` the fixed transform of each chain frame in its parent's (the joint origins).
        segment_volumes: ``(16,)``. segment_means_local: ``(16, 3)``. segment_covariances_local:
        ``(16, 3, 3)`` (the moments of each segment's uniformly filled solids, in the segment frame).
        cylinder_ends_local: ``(P, 2, 3)`` start and end of each solid cylinder in its segment frame.
        cylinder_radius: ``(P,)``.
    """

    chain_offsets: torch.Tensor
    segment_volumes: torch.Tensor
    segment_means_local: torch.Tensor
    segment_covariances_local: torch.Tensor
    cylinder_ends_local: torch.Tensor
    cylinder_radius: torch.Tensor


def cylinder_geometry(
    vector: torch.Tensor, side: str, frame_names: tuple[str, ...], index: torch.Tensor
) -> HandGeometry:
    """:class:`HandGeometry` of a shape vector ``(52,)`` by :func:`~torchhand.hand.shape.shape_geometry`: the
    moments of each segment's cylinders combined by volume, as :meth:`HandDescription.segment_moments
    <torchhand.hand.urdf.HandDescription.segment_moments>` does. ``frame_names``: the chain's frames (those
    without an offset in the shape get the identity). ``index (P,)``: the segment of each cylinder (the model's
    ``cylinder_segment``, on the vector's device). Differentiable in ``vector`` to any order."""
    offsets, cylinders = shape_geometry(vector, side)
    eye4 = torch.eye(4, dtype=vector.dtype, device=vector.device)
    chain_offsets = torch.stack([offsets.get(name, eye4) for name in frame_names])
    centre = torch.stack([c[1] for c in cylinders])  # (P, 3)
    R = torch.stack([c[2] for c in cylinders])  # (P, 3, 3)
    radius = torch.stack([c[3] for c in cylinders])  # (P,)
    length = torch.stack([c[4] for c in cylinders])
    vol = math.pi * radius * radius * length
    local = torch.diag_embed(torch.stack([radius * radius / 4, radius * radius / 4, length * length / 12], -1))
    C = R @ local @ R.transpose(-1, -2)
    zeros = vector.new_zeros(NUM_SEGMENTS)
    volume = zeros.index_add(0, index, vol)
    mean = vector.new_zeros(NUM_SEGMENTS, 3).index_add(0, index, vol[:, None] * centre) / volume[:, None]
    second = C + centre[:, :, None] * centre[:, None, :]
    second = vector.new_zeros(NUM_SEGMENTS, 3, 3).index_add(0, index, vol[:, None, None] * second)
    cov = second / volume[:, None, None] - mean[:, :, None] * mean[:, None, :]
    half = R[..., 2] * (length / 2)[:, None]
    ends = torch.stack([centre - half, centre + half], 1)
    return HandGeometry(chain_offsets, volume, mean, 0.5 * (cov + cov.transpose(-1, -2)), ends, radius)


def principal_axes(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ascending variances ``(16, 3)`` and principal axes ``(16, 3, 3)`` (columns, proper rotations) of segment
    covariances ``(16, 3, 3)``, decomposed in float64 on the CPU and cast back (no gradient)."""
    variances, U = torch.linalg.eigh(cov.detach().double().cpu())
    U[:, :, 2] *= torch.linalg.det(U).sign()[:, None]
    return variances.to(cov.device, cov.dtype), U.to(cov.device, cov.dtype)
