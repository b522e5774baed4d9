"""The refiner's gradient contract: how gradients pass through a converged ECM fit.

The refined pose ``x*`` of :class:`~torchhand.nn.refiner.HandRefiner` minimises the observed-data negative
log-posterior :func:`negative_log_posterior`

``F(x; points, x0, shape) = mixture_nll(x, points) + 1/2 sum_j w_j (q_j - q0_j)^2 [+ s * prior.energy(x)]``

(the voxels' mixture likelihood with the outlier component, the estimator's joint prior tying the joint angles
``q`` to the start ``x0`` with the per-joint weights ``w``, and optionally a :class:`~torchhand.hand.prior.PosePrior`).
The mixing weights, the per-joint weights ``w`` and the voxel size of the outlier density are held at the values of
the converged fit (:class:`PosteriorConstants`, constants of the data: no gradient flows through them).

Backward modes (``HandRefiner(backward=...)``):

- ``"none"``: the fit runs under ``torch.no_grad``; outputs are detached, no graph is recorded whatever the inputs.
- ``"implicit"``: the ECM solution is polished by damped Newton steps on ``F`` (exact Hessian by double backward)
  to a stationary point, where the implicit function theorem gives ``dx*/dtheta = -H^-1 d(grad_x F)/dtheta`` for
  ``theta`` = the points, the start ``x0`` (through the joint tie) and the model's learnable shape
  (``HandModel(learnable_shape=True)``). It is applied as one Newton step ``x* - H^-1 grad_x F(x*, theta)`` with
  ``x*`` and ``H`` detached (:func:`implicit_step`): the value is ``x*`` (the gradient there is ~0) and autograd
  gives exactly the implicit derivative. Joint angles on a limit (an active bound) get no gradient.
  ``hessian="gauss-newton"`` uses the exact M-step's ``J^T J`` instead (cheaper, approximate: its error is
  measured by ``torchhand bench --suite refiner``).
- ``"unroll"``: autograd through the last ``k`` ECM iterations (:func:`~torchhand.estimate.em.ecm_step`), run
  from the detached converged fit: truncated back-propagation, its graph memory grows with ``k``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torchhand.estimate.em import ECMConfig, ecm_step
from torchhand.estimate.likelihood import background_log_density, joint_prior_logpdf, segment_precisions
from torchhand.estimate.mixture import e_step_kn, sufficient_statistics_kn, voxel_features
from torchhand.estimate.mstep import ExactObjective, prior_weights
from torchhand.hand.model import HandModel
from torchhand.layout import PALM_T
from torchhand.nn.loss import mixture_nll

__all__ = [
    "BACKWARD_MODES",
    "HESSIANS",
    "PosteriorConstants",
    "posterior_constants",
    "negative_log_posterior",
    "hessian",
    "gauss_newton_hessian",
    "newton_polish",
    "implicit_step",
    "unrolled_steps",
]

#: the gradient contract's modes
BACKWARD_MODES = ("none", "implicit", "unroll")
#: the implicit mode's Hessians
HESSIANS = ("exact", "gauss-newton")


@dataclass
class PosteriorConstants:
    """What the refined objective holds fixed (detached), per frame.

    Attributes:
        log_weights: ``(B, K)`` the converged fit's log mixing weights.
        joint_weights: ``(B, 21)`` the joint prior's weights at the converged pose (``prior_weight`` plus the
            support term of :func:`~torchhand.estimate.mstep.prior_weights`).
        voxel_size: ``(B,)`` the voxel edge of the occupied outlier density.
        config: the ECM settings (``outliers``, ``outlier_density``, ``extra_variance`` of the final stage).
    """

    log_weights: torch.Tensor
    joint_weights: torch.Tensor
    voxel_size: torch.Tensor
    config: ECMConfig


def negative_log_posterior(
    model: HandModel,
    pose: torch.Tensor,
    points: torch.Tensor,
    mask: torch.Tensor,
    init_pose: torch.Tensor,
    constants: PosteriorConstants,
    prior=None,
    prior_scale: float = 1.0,
) -> torch.Tensor:
    """``F (B,)`` of the module doc at ``pose (B, 27)`` for ``points (B, N, 3)``, ``mask (B, N)`` and the start
    ``init_pose (B, 27)`` (its joint angles clamped into the limits, as :func:`~torchhand.estimate.em.ecm`
    does); differentiable twice in all of them and in the model's shape."""
    cfg = constants.config
    nll = mixture_nll(
        model, pose, points, mask, constants.log_weights, outliers=cfg.outliers,
        outlier_density=cfg.density, voxel_size=constants.voxel_size, extra_variance=cfg.extra_variance,
    )  # fmt: skip
    tie = -joint_prior_logpdf(pose, model.clamp(init_pose), constants.joint_weights)
    out = nll + tie
    if prior is not None:
        out = out + prior_scale * prior.energy(pose)
    return out


@torch.no_grad()
def posterior_constants(
    model: HandModel,
    pose: torch.Tensor,
    points: torch.Tensor,
    mask: torch.Tensor,
    log_weights: torch.Tensor,
    config: ECMConfig,
    voxel_size: torch.Tensor,
) -> PosteriorConstants:
    """The :class:`PosteriorConstants` of a converged fit ``pose (B, 27)``, ``log_weights (B, K)``: the per-joint
    weights from the E-step's counts at ``pose`` (as the estimator's loop computes them)."""
    centre = (points * mask[..., None]).sum(1) / mask.sum(1).clamp(min=1)[:, None]
    pts = (points - centre[:, None]) * mask[..., None]
    shifted = torch.cat([pose[:, PALM_T] - centre, pose[:, 3:]], -1)
    st = model.state(shifted, "none", check=False)
    P, logdet = segment_precisions(model, st.T_world_segment[..., :3, :3], config.extra_variance)
    olog = background_log_density(pts, mask, config.density, voxel_size) if config.outliers else None
    resp, _, _ = e_step_kn(voxel_features(pts), mask, st.means, P, logdet, log_weights, olog)
    counts = sufficient_statistics_kn(voxel_features(pts), resp).counts
    pw = prior_weights(model, counts, config.prior_weight, config.support_weight)
    return PosteriorConstants(log_weights.detach(), pw.detach(), voxel_size.detach(), config)


def hessian(fn, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Value ``(B,)``, gradient ``(B, D)`` and exact Hessian ``(B, D, D)`` of a per-frame objective ``fn(x)`` at
    ``x (B, D)`` by double backward (``fn`` must keep the frames independent). Detached results."""
    with torch.enable_grad():
        x = x.detach().requires_grad_()
        f = fn(x)
        (g,) = torch.autograd.grad(f.sum(), x, create_graph=True)
        D = x.shape[-1]
        eye = torch.eye(D, dtype=x.dtype, device=x.device)[:, None, :].expand(D, *x.shape)
        (H,) = torch.autograd.grad(g, x, eye, is_grads_batched=True)
    H = H.transpose(0, 1)
    return f.detach(), g.detach(), 0.5 * (H + H.transpose(-1, -2)).detach()


@torch.no_grad()
def gauss_newton_hessian(
    model: HandModel, pose: torch.Tensor, points: torch.Tensor, mask: torch.Tensor, constants: PosteriorConstants
) -> torch.Tensor:
    """The exact M-step's Gauss-Newton matrix ``J^T J (B, 27, 27)`` at ``pose`` (responsibilities from the
    constants' mixing weights): the curvature of the EM surrogate, an approximation of ``F``'s Hessian (it lacks
    the missing-information term)."""
    cfg = constants.config
    centre = (points * mask[..., None]).sum(1) / mask.sum(1).clamp(min=1)[:, None]
    pts = (points - centre[:, None]) * mask[..., None]
    x = torch.cat([pose[:, PALM_T] - centre, pose[:, 3:]], -1)
    st = model.state(x, "segments", check=False)
    P, logdet = segment_precisions(model, st.T_world_segment[..., :3, :3], cfg.extra_variance)
    feats = voxel_features(pts)
    olog = background_log_density(pts, mask, cfg.density, constants.voxel_size) if cfg.outliers else None
    resp, _, _ = e_step_kn(feats, mask, st.means, P, logdet, constants.log_weights, olog)
    stats = sufficient_statistics_kn(feats, resp)
    _, J = ExactObjective(model, stats, x, constants.joint_weights, cfg.extra_variance)(x, st)
    return J.transpose(-1, -2) @ J


def _free(x, g, lower, upper):
    tol = 1e-9 * (1 + x.abs())
    fixed = ((x <= lower + tol) & (g > 0)) | ((x >= upper - tol) & (g < 0))
    return (~fixed).to(x.dtype)


def _solve(H, g, free, damping=None):
    """``H_ff^-1 g_f`` per frame on the free coordinates (0 on the fixed ones); ``damping (B,)`` adds
    ``damping * (diag + eps)`` (Marquardt). A matrix that is not positive definite gets more damping."""
    Hf = H * free[:, :, None] * free[:, None, :] + torch.diag_embed(1 - free)
    diag = torch.diagonal(Hf, dim1=-2, dim2=-1)
    lam = torch.zeros_like(diag[:, 0]) if damping is None else damping
    for _ in range(8):
        A = Hf + torch.diag_embed(lam[:, None] * (diag.abs() + 1e-12))
        L, info = torch.linalg.cholesky_ex(A)
        bad = info > 0
        if not bool(bad.any()):
            break
        lam = torch.where(bad, torch.where(lam > 0, lam * 10, torch.full_like(lam, 1e-6)), lam)
    return torch.cholesky_solve((g * free)[..., None], L).squeeze(-1) * free, L


@torch.no_grad()
def newton_polish(
    fn, x: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, iters: int = 4, tol: float | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Damped Newton on a per-frame objective ``fn (B, 27) -> (B,)`` from ``x``, within the limits.

    Each iteration takes the exact Hessian (:func:`hessian`), a Newton step on the free parameters (those on a
    limit with the gradient pushing outwards are held) and halves it until ``fn`` does not rise (at most 10
    times, else the frame keeps its point). A frame has converged once its step is below ``tol`` (default: 1e-10
    in float64, 1e-4 in float32) or no shortened step lowers ``fn`` by more than ten roundings of it (a minimum
    to the precision ``fn`` is computed with); all stop once every frame has. Returns ``x (B, 27)``,
    ``converged (B,)`` and the iterations ``(B,)``.
    """
    tol = tol if tol is not None else (1e-10 if x.dtype == torch.float64 else 1e-4)
    ftol = 10 * torch.finfo(x.dtype).eps
    B = x.shape[0]
    converged = torch.zeros(B, dtype=torch.bool, device=x.device)
    iterations = torch.zeros(B, dtype=torch.long, device=x.device)
    lam = torch.zeros(B, dtype=x.dtype, device=x.device)
    for _ in range(iters):
        f, g, H = hessian(fn, x)
        free = _free(x, g, lower, upper)
        step, _ = _solve(H, g, free, lam)
        step = torch.where(converged[:, None], torch.zeros_like(step), step)
        t = torch.ones(B, dtype=x.dtype, device=x.device)
        accepted = torch.zeros(B, dtype=torch.bool, device=x.device)
        for _ in range(10):
            trial = torch.minimum(torch.maximum(x - t[:, None] * step, lower), upper)
            ok = fn(trial) <= f + 1e-12 * f.abs()
            accepted = accepted | ok
            x = torch.where((ok & ~converged)[:, None] & (t[:, None] > 0), trial, x)
            t = torch.where(ok, torch.zeros_like(t), t * 0.5)
            if bool((t == 0).all()):
                break
        moved = (step.abs() * (~converged)[:, None]).amax(-1)
        iterations = iterations + (~converged).long()
        # no decrease along the step, even 1000x shortened, or one within the rounding of fn: a minimum to the
        # precision fn is computed with
        flat = (f - fn(x)) <= ftol * f.abs()
        converged = converged | (moved < tol) | ~accepted | flat
        if bool(converged.all()):
            break
    return x, converged, iterations


def implicit_step(
    fn, x_star: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, H: torch.Tensor | None = None
) -> torch.Tensor:
    """``x* - H^-1 grad_x fn(x*)`` with ``x*`` and ``H`` detached: the value of ``x* (B, 27)`` (a stationary point
    of ``fn``) with the implicit function theorem's derivative with respect to everything ``fn`` depends on.

    ``fn (B, 27) -> (B,)`` is the objective with its dependencies attached to the graph (points, start pose,
    shape). ``H (B, 27, 27)``: the Hessian to use (default: the exact one at ``x*``). Coordinates on an active
    bound get no gradient.
    """
    x_star = x_star.detach()
    if H is None:
        _, g0, H = hessian(fn, x_star)
    else:
        with torch.enable_grad():
            xs = x_star.clone().requires_grad_()
            (g0,) = torch.autograd.grad(fn(xs).sum(), xs)
    free = _free(x_star, g0, lower, upper)
    with torch.enable_grad():
        xs = x_star.clone().requires_grad_()
        (g,) = torch.autograd.grad(fn(xs).sum(), xs, create_graph=True)
    _, L = _solve(H.detach(), g0, free)
    delta = torch.cholesky_solve((g * free)[..., None], L).squeeze(-1) * free
    return x_star - delta


def unrolled_steps(
    model: HandModel,
    points: torch.Tensor,
    mask: torch.Tensor,
    init_pose: torch.Tensor,
    pose: torch.Tensor,
    log_weights: torch.Tensor,
    config: ECMConfig,
    voxel_size: torch.Tensor,
    steps: int,
    damping: float = 1e-3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``steps`` ECM iterations (:func:`~torchhand.estimate.em.ecm_step`, final stage) from the detached fit
    ``pose (B, 27)``, ``log_weights (B, K)``, recorded by autograd: the pose ``(B, 27)`` and log weights after
    them, differentiable in ``points``, ``init_pose`` (the joint prior pulls towards it) and the model's shape."""
    centre = (points * mask[..., None]).sum(1) / mask.sum(1).clamp(min=1)[:, None]
    pts = (points - centre[:, None]) * mask[..., None]
    feats = voxel_features(pts)
    olog = background_log_density(pts, mask, config.density, voxel_size) if config.outliers else None
    prior_pose = model.clamp(init_pose)
    prior_pose = torch.cat([prior_pose[:, PALM_T] - centre, prior_pose[:, 3:]], -1)
    x = torch.cat([pose[:, PALM_T].detach() - centre, pose[:, 3:].detach()], -1)
    lw = log_weights.detach()
    for _ in range(steps):
        x, lw, _ = ecm_step(model, feats, mask, x, lw, prior_pose, olog, config, damping)
    return torch.cat([x[:, PALM_T] + centre, x[:, 3:]], -1), lw
