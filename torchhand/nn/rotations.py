"""The continuous 6D rotation representation for networks that predict orientations.

A rotation matrix is represented by its first two columns, ``(..., 6)`` (Zhou et al., "On the continuity of
rotation representations in neural networks", CVPR 2019). Any two linearly independent 3-vectors map back to a
proper rotation by Gram-Schmidt, so a network's raw output needs no constraint and the map is continuous, unlike
axis-angle or quaternions near their cuts. Every function accepts any number of leading dims ``...`` and keeps
the dtype and device of its input; both maps are differentiable (``tests/test_nn_rotations.py`` gradchecks them).
"""

from __future__ import annotations

import torch
from torch import nn

from torchhand.errors import check_tensor

__all__ = ["rotation_6d_to_matrix", "matrix_to_rotation_6d"]


def rotation_6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` from 6D vectors ``x (..., 6)`` by Gram-Schmidt.

    With ``a1 = x[..., :3]`` and ``a2 = x[..., 3:]``: ``b1 = a1 / |a1|``, ``b2`` the normalised part of ``a2``
    orthogonal to ``b1``, ``b3 = b1 x b2``; the columns of the result are ``b1 b2 b3`` (orthonormal, determinant
    +1). ``a1`` and ``a2`` must be linearly independent (parallel or zero vectors give a degenerate matrix); the
    shape and dtype are checked, the values are not.

    Raises:
        ShapeError, DTypeError: unless ``x`` is a floating-point tensor of shape ``(..., 6)``.
    """
    check_tensor(x, "... 6", "x", finite=False)
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = nn.functional.normalize(a1, dim=-1)
    b2 = nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    return torch.stack([b1, b2, torch.linalg.cross(b1, b2)], -1)


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """The 6D vectors ``(..., 6)`` of rotation matrices ``R (..., 3, 3)``: the first column, then the second.

    ``rotation_6d_to_matrix(matrix_to_rotation_6d(R)) == R`` for every rotation ``R`` (up to rounding).

    Raises:
        ShapeError, DTypeError: unless ``R`` is a floating-point tensor of shape ``(..., 3, 3)``.
    """
    check_tensor(R, "... 3 3", "R", finite=False)
    return torch.cat([R[..., :, 0], R[..., :, 1]], -1)
