"""Batched damped Gauss-Newton (Levenberg-Marquardt) with box limits and per-element convergence.

Written once and used by inverse kinematics (:meth:`HandModel.fit_keypoints`) and by both ECM M-steps. Every
batch element has its own damping, step acceptance and convergence: a hard element neither stops nor slows the
decisions of the others.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

__all__ = ["SolverInfo", "gauss_newton", "damped_step"]

ResidualFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
RetractFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class SolverInfo:
    """Per-element outcome of :func:`gauss_newton`; all fields are ``(B,)`` tensors."""

    iterations: torch.Tensor
    cost: torch.Tensor
    converged: torch.Tensor
    damping: torch.Tensor


def _add(x: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    return x + dx


def damped_step(
    r: torch.Tensor,
    J: torch.Tensor,
    damping: torch.Tensor,
    x: torch.Tensor | None = None,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
) -> torch.Tensor:
    """One Levenberg-Marquardt step ``dx (B, D)`` for residuals ``r (B, M)`` with Jacobian ``J (B, M, D)``.

    Solves ``(J^T J + damping (diag(J^T J) + eps)) dx = -J^T r`` by Cholesky. Parameters that sit on a limit
    with the gradient pushing them outwards are held fixed for the step (a projected Newton active set).
    """
    g = (J.transpose(-1, -2) @ r[..., None]).squeeze(-1)
    H = J.transpose(-1, -2) @ J
    return damped_step_normal(H, g, damping, x, lower, upper)


def damped_step_normal(
    H: torch.Tensor,
    g: torch.Tensor,
    damping: torch.Tensor,
    x: torch.Tensor | None = None,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
) -> torch.Tensor:
    """:func:`damped_step` from the normal equations ``H (B, D, D)``, gradient ``g (B, D)``."""
    D = g.shape[-1]
    diag = torch.diagonal(H, dim1=-2, dim2=-1)
    eps = 1e-9 * diag.mean(-1, keepdim=True).clamp(min=1e-30) + 1e-30
    Hd = H + torch.diag_embed(damping[:, None] * (diag + eps) + eps)
    if x is not None and lower is not None and upper is not None:
        tol = 1e-9 * (1 + x.abs())
        fixed = ((x <= lower + tol) & (g > 0)) | ((x >= upper - tol) & (g < 0))
        free = (~fixed).to(H.dtype)
        Hd = Hd * free[:, :, None] * free[:, None, :] + torch.diag_embed(1 - free)
        g = g * free
    L, info = torch.linalg.cholesky_ex(Hd)
    bad = info > 0
    if bool(bad.any()):  # not positive definite in floating point: fall back to a gradient step
        eye = torch.eye(D, dtype=H.dtype, device=H.device)
        L = torch.where(bad[:, None, None], eye * (diag.abs().max(-1).values[:, None, None] + 1).sqrt(), L)
    return -torch.cholesky_solve(g[..., None], L).squeeze(-1)


def gauss_newton(
    fn: ResidualFn,
    x0: torch.Tensor,
    retract: RetractFn | None = None,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
    max_iters: int = 50,
    damping: float = 1e-3,
    rtol: float = 1e-7,
    atol: float = 0.0,
    step_tol: float = 1e-9,
    max_damping: float = 1e8,
    cost_tol: float = 0.0,
    damping_down: float = 3.0,
    damping_up: float = 4.0,
) -> tuple[torch.Tensor, SolverInfo]:
    """Minimise ``0.5 |r(x)|^2`` per batch element from ``x0 (B, D)``.

    Args:
        fn: ``x (B, D) -> (r (B, M), J (B, M, D))``, residuals and their Jacobian with respect to the local
            increment that ``retract`` applies.
        retract: ``(x, dx) -> x'`` applies an increment (default ``x + dx``); use it for manifold parameters.
        lower, upper: ``(D,)`` limits (``+-inf`` where unbounded); every iterate is clamped into them.
        max_iters: iteration cap. damping: initial Marquardt damping.
        rtol, atol: an accepted step that lowers the cost by less than ``rtol * cost + atol`` ends the element.
        step_tol: an element also ends when its step norm falls below this.
        max_damping: an element whose damping passes this without progress is at a minimum and ends.
        cost_tol: an element whose cost falls to this is done (the residual is as small as it needs to be).
        damping_down, damping_up: factors applied to the damping after an accepted / a rejected step.

    Returns:
        ``x (B, D)`` and a :class:`SolverInfo`. A step is only accepted when it does not raise the cost, so the
        returned cost never exceeds the starting one.
    """
    retract = retract or _add
    B = x0.shape[0]

    def clamp(x):
        if lower is None:
            return x
        return torch.maximum(torch.minimum(x, upper), lower)

    x = clamp(x0)
    r, J = fn(x)
    cost = 0.5 * (r * r).sum(-1)
    lam = torch.full((B,), damping, dtype=x.dtype, device=x.device)
    done = torch.zeros(B, dtype=torch.bool, device=x.device)
    iters = torch.zeros(B, dtype=torch.long, device=x.device)
    done = done | (cost <= cost_tol)
    for _ in range(max_iters):
        dx = damped_step(r, J, lam, x, lower, upper)
        x_new = clamp(retract(x, dx))
        r_new, J_new = fn(x_new)
        cost_new = 0.5 * (r_new * r_new).sum(-1)
        active = ~done
        accept = active & (cost_new <= cost) & torch.isfinite(cost_new)
        iters = iters + active.long()
        small = (cost - cost_new) <= rtol * cost + atol
        tiny_step = dx.norm(dim=-1) < step_tol
        x = torch.where(accept[:, None], x_new, x)
        r = torch.where(accept[:, None], r_new, r)
        J = torch.where(accept[:, None, None], J_new, J)
        cost = torch.where(accept, cost_new, cost)
        lam = torch.where(accept, (lam / damping_down).clamp(min=1e-9), lam * damping_up)
        done = done | (accept & (small | tiny_step)) | (active & (lam > max_damping)) | (active & tiny_step)
        done = done | (cost <= cost_tol)
        if bool(done.all()):
            break
    return x, SolverInfo(iterations=iters, cost=cost, converged=done, damping=lam)
