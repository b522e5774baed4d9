"""Rotations as tensors: skew matrices, the SO(3) exponential and logarithm, axis-angle <-> matrix.

All functions accept any number of leading batch dimensions and keep dtype and device of their inputs.
"""

from __future__ import annotations

import torch

__all__ = ["skew", "exp", "log", "compose_local", "rotation_angle", "kabsch"]


def skew(v: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix ``[v]_x`` of vectors ``v (..., 3)`` -> ``(..., 3, 3)``, so ``[v]_x w = v x w``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def exp(omega: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` of axis-angle vectors ``omega (..., 3)`` (Rodrigues' formula).

    Series expansions near zero keep the result and its gradient finite at ``omega = 0``.
    """
    theta2 = (omega * omega).sum(-1, keepdim=True)
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    # [w]_x^2 = w w^T - |w|^2 I
    K = skew(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    outer = omega[..., :, None] * omega[..., None, :]
    return (1 - b * theta2)[..., None] * eye + a[..., None] * K + b[..., None] * outer


def log(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors ``(..., 3)`` of rotation matrices ``R (..., 3, 3)``, angle in ``[0, pi]``.

    The angle comes from ``atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)`` with a series near zero; where any angle
    exceeds about 150 degrees (the axis is then ill-conditioned in that formula), the batch goes through a unit
    quaternion chosen by its largest component instead, which is stable for every angle including ``pi``. Under
    ``torch.compile`` the quaternion path is always taken (no data-dependent branch, so no graph break).
    """
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1)
    if torch.compiler.is_compiling() or bool((c < -0.85).any()):
        return _log_quaternion(R)
    s2 = 0.5 * v.norm(dim=-1)  # sin(angle)
    angle = torch.atan2(s2, c)
    small = s2 < 1e-6
    factor = torch.where(small, 0.5 + angle * angle / 12, angle / (2 * torch.where(small, torch.ones_like(s2), s2)))
    return v * factor[..., None]


def _log_quaternion(R: torch.Tensor) -> torch.Tensor:
    """:func:`log` through a unit quaternion (stable near ``pi``)."""
    m = R
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # four candidate quaternions (w, x, y, z) scaled by 4*q_k; pick the best-conditioned one
    qw = torch.stack(
        [1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1
    )
    qx = torch.stack(
        [m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0],
         m[..., 0, 2] + m[..., 2, 0]], -1)  # fmt: skip
    qy = torch.stack(
        [m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
         m[..., 1, 2] + m[..., 2, 1]], -1)  # fmt: skip
    qz = torch.stack(
        [m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
         1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)  # fmt: skip
    cands = torch.stack([qw, qx, qy, qz], -2)  # (..., 4, 4)
    diag = torch.stack(
        [1 + trace, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
         1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)  # fmt: skip
    best = diag.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)  # w >= 0 -> angle in [0, pi]
    w = q[..., 0].clamp(max=1.0)
    v = q[..., 1:]
    s = v.norm(dim=-1)
    angle = 2.0 * torch.atan2(s, w)
    small = s < 1e-7
    # angle / s -> 2 / w for small s (w ~ 1)
    factor = torch.where(small, 2.0 / w.clamp(min=1e-12), angle / torch.where(small, torch.ones_like(s), s))
    return v * factor[..., None]


def compose_local(omega: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Axis-angle of ``exp(omega) @ exp(delta)``: a local (body-frame) increment on the rotation manifold."""
    both = exp(torch.stack([omega, delta]))  # one exponential for the two
    return log(both[0] @ both[1])


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Angle in radians ``(...)`` of rotation matrices ``(..., 3, 3)``."""
    return log(R).norm(dim=-1)


def kabsch(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None):
    """Rigid transform ``(R, t)`` minimising ``sum_i w_i |R src_i + t - dst_i|^2``.

    Args:
        src, dst: ``(..., M, 3)``. weights: optional ``(..., M)``.

    Returns:
        ``R (..., 3, 3)`` (a proper rotation) and ``t (..., 3)``.
    """
    if weights is None:
        weights = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device)
    w = weights / weights.sum(-1, keepdim=True).clamp(min=1e-12)
    mu_s = (w[..., None] * src).sum(-2)
    mu_d = (w[..., None] * dst).sum(-2)
    A = ((dst - mu_d[..., None, :]) * w[..., None]).transpose(-1, -2) @ (src - mu_s[..., None, :])
    U, _, Vh = torch.linalg.svd(A)
    d = torch.det(U @ Vh).sign()
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = U @ D @ Vh
    return R, mu_d - (R @ mu_s[..., None]).squeeze(-1)
