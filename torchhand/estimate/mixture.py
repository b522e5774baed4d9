"""The observation model: a mixture of the 16 segment Gaussians (plus an optional uniform outlier component).

Pure tensor functions: log-densities, the E-step (responsibilities in log space, padding masked), the
component sufficient statistics, and the mixing-weight update with a floor.

Shapes: B frames, N voxels (padded, with ``mask (B, N)``), K components (16 segments, 17 with the outlier).

The kernels (``voxel_features``, ``log_gaussians_kn``, ``e_step_kn``, ``sufficient_statistics_kn``) work on the
voxels' features ``(B, N, 10)``, computed once per frame, and in the ``(B, K, N)`` layout, where the reductions
over the components are fastest; the estimator's loops call them. ``log_gaussians``, ``e_step`` and
``sufficient_statistics`` are the same kernels on points in the ``(B, N, K)`` layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchhand.layout import NUM_COMPONENTS, NUM_SEGMENTS

__all__ = [
    "Statistics",
    "quadratic_features",
    "voxel_features",
    "log_gaussians_kn",
    "e_step_kn",
    "sufficient_statistics_kn",
    "log_gaussians",
    "e_step",
    "sufficient_statistics",
    "update_log_weights",
    "outlier_log_density",
]

_LOG_2PI = math.log(2 * math.pi)


def quadratic_features(x: torch.Tensor) -> torch.Tensor:
    """``(..., 3) -> (..., 6)``: ``[xx, yy, zz, xy, xz, yz]``."""
    a, b, c = x.unbind(-1)
    return torch.stack([a * a, b * b, c * c, a * b, a * c, b * c], -1)


def _sym_from6(v: torch.Tensor) -> torch.Tensor:
    xx, yy, zz, xy, xz, yz = v.unbind(-1)
    return torch.stack([xx, xy, xz, xy, yy, yz, xz, yz, zz], -1).reshape(*v.shape[:-1], 3, 3)


def log_gaussians(
    points: torch.Tensor, means: torch.Tensor, precisions: torch.Tensor, logdets: torch.Tensor
) -> torch.Tensor:
    """Log-densities ``(B, N, K)`` of ``points (B, N, 3)`` under Gaussians ``means (B, K, 3)``,
    ``precisions (B, K, 3, 3)`` (inverse covariances) and ``logdets (B, K)`` (log det of the covariances).

    The quadratic form is expanded so that all components are one batched matmul:
    ``d^T P d = [x x^T, x, 1] . [P, -2 P mu, mu^T P mu]``. Callers should centre the points (subtract a
    per-frame centroid from points and means) to keep float32 cancellation small. The result is a transposed
    view of a ``(B, K, N)`` tensor (the layout the reductions over K are fastest in).
    """
    return log_gaussians_kn(voxel_features(points), means, precisions, logdets).transpose(1, 2)


def voxel_features(points: torch.Tensor) -> torch.Tensor:
    """``points (B, N, 3) -> (B, N, 10)``: ``[xx, yy, zz, xy, xz, yz, x, y, z, 1]``, the monomials that make a
    Gaussian's log-density and a component's moments linear in the voxel (see :func:`log_gaussians`)."""
    return torch.cat([quadratic_features(points), points, torch.ones_like(points[..., :1])], -1)


def log_gaussians_kn(
    feats: torch.Tensor,
    means: torch.Tensor,
    precisions: torch.Tensor,
    logdets: torch.Tensor,
    log_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """:func:`log_gaussians` from the features ``feats (B, N, 10)`` of :func:`voxel_features`, in the
    ``(B, K, N)`` layout; with ``log_weights (B, K)`` each component's log weight is added."""
    P = precisions
    Pmu = (P @ means[..., None]).squeeze(-1)  # (B, K, 3)
    coef = torch.cat(
        [
            -0.5 * torch.stack([P[..., 0, 0], P[..., 1, 1], P[..., 2, 2]], -1),
            -torch.stack([P[..., 0, 1], P[..., 0, 2], P[..., 1, 2]], -1),
            Pmu,
            -0.5 * ((means * Pmu).sum(-1, keepdim=True) + logdets[..., None] + 3 * _LOG_2PI)
            + (0.0 if log_weights is None else log_weights[..., None]),
        ],
        -1,
    )  # (B, K, 10)
    return coef @ feats.transpose(1, 2)  # (B, K, N)


def outlier_log_density(points: torch.Tensor, mask: torch.Tensor, margin: float = 0.01) -> torch.Tensor:
    """Log of a uniform density ``(B,)`` over each frame's voxel bounding box, grown by ``margin`` metres (a frame
    without voxels, also ``N = 0``, has the box of edge ``2 margin``)."""
    if points.shape[1] == 0:
        return points.new_full(points.shape[:1], -3 * math.log(2 * margin))
    big = torch.finfo(points.dtype).max
    lo = torch.where(mask[..., None], points, big).amin(1)
    hi = torch.where(mask[..., None], points, -big).amax(1)
    extent = (hi - lo).clamp(min=0) + 2 * margin
    extent = torch.where(mask.any(1, keepdim=True), extent, torch.full_like(extent, 2 * margin))
    return -torch.log(extent).sum(-1)


def e_step(
    points: torch.Tensor,
    mask: torch.Tensor,
    means: torch.Tensor,
    precisions: torch.Tensor,
    logdets: torch.Tensor,
    log_weights: torch.Tensor,
    outlier_logdensity: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Responsibilities and log-likelihood.

    Args:
        points: ``(B, N, 3)``, mask: ``(B, N)`` bool. means, precisions, logdets: the 16 Gaussians.
        log_weights: ``(B, K)`` log mixing weights, K = 16, or 17 with the outlier component last.
        outlier_logdensity: ``(B,)`` log density of the uniform outlier component (needed when K = 17), or per
            voxel ``(B, N)`` (the background with the forearm term).

    Returns:
        responsibilities ``(B, N, K)`` (rows of padded voxels are zero) and the log-likelihood ``(B,)``
        summed over the valid voxels. Both are differentiable in every input (see :func:`e_step_kn`); the
        differentiable loss of a pipeline is :func:`torchhand.nn.mixture_nll`.
    """
    resp, resp_out, loglik = e_step_kn(
        voxel_features(points), mask, means, precisions, logdets, log_weights, outlier_logdensity
    )
    if resp_out is not None:
        resp = torch.cat([resp, resp_out[:, None]], 1)
    return resp.transpose(1, 2), loglik


def e_step_kn(
    feats: torch.Tensor,
    mask: torch.Tensor,
    means: torch.Tensor,
    precisions: torch.Tensor,
    logdets: torch.Tensor,
    log_weights: torch.Tensor,
    outlier_logdensity: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """:func:`e_step` from the features ``feats (B, N, 10)`` of :func:`voxel_features`, in the ``(B, K, N)``
    layout (no checks: the estimator's loops call it).

    The work runs in place on its own temporaries where autograd records nothing (the estimator's loops, under
    ``torch.no_grad``); when grad mode is on and an input requires grad, the same operations run out of place,
    so responsibilities and log-likelihood are differentiable (the same values, bit for bit).

    Returns the segment responsibilities ``(B, 16, N)``, the outlier responsibilities ``(B, N)`` (None without
    the outlier component) and the log-likelihood ``(B,)``.
    """
    inputs = (feats, means, precisions, logdets, log_weights, outlier_logdensity)
    inplace = not (torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in inputs))
    logp = log_gaussians_kn(feats, means, precisions, logdets, log_weights[:, :NUM_SEGMENTS])  # (B, 16, N)
    top = logp.amax(1)  # (B, N)
    out = None
    if log_weights.shape[-1] == NUM_COMPONENTS:
        if outlier_logdensity is None:
            raise ValueError(f"e_step: {NUM_COMPONENTS} weights need outlier_logdensity")
        if outlier_logdensity.dim() == 2:  # per voxel (B, N): the background with the forearm term
            out = outlier_logdensity + log_weights[:, NUM_SEGMENTS, None]
        else:
            out = (outlier_logdensity + log_weights[:, NUM_SEGMENTS])[:, None].expand_as(top)
        top = torch.maximum(top, out)
    # clamped: keeps exp out of slow float32 denormals
    if inplace:
        p = logp.sub_(top[:, None]).clamp_(min=-80.0).exp_()
    else:
        p = logp.sub(top[:, None]).clamp(min=-80.0).exp()
    total = p.sum(1)
    if out is not None:
        p_out = (out - top).clamp(min=-80.0).exp()
        total = total + p_out
    loglik = ((top + total.log()) * mask).sum(-1)
    scale = mask / total
    resp = p.mul_(scale[:, None]) if inplace else p.mul(scale[:, None])
    resp_out = None if out is None else p_out * scale
    return resp, resp_out, loglik


@dataclass
class Statistics:
    """Sufficient statistics of the 16 segment components.

    Attributes: counts ``(B, K)`` (sum of responsibilities), means ``(B, K, 3)`` (weighted means),
    scatter ``(B, K, 3, 3)`` (weighted scatter about the weighted mean, not divided by the count).
    """

    counts: torch.Tensor
    means: torch.Tensor
    scatter: torch.Tensor


def sufficient_statistics(points: torch.Tensor, resp: torch.Tensor, eps: float = 1e-9) -> Statistics:
    """Counts, weighted means and scatter of the first 16 components from ``resp (B, N, K)``."""
    return sufficient_statistics_kn(voxel_features(points), resp.transpose(1, 2)[:, :NUM_SEGMENTS], eps)


def sufficient_statistics_kn(feats: torch.Tensor, resp_kn: torch.Tensor, eps: float = 1e-9) -> Statistics:
    """:func:`sufficient_statistics` from the features ``feats (B, N, 10)`` of :func:`voxel_features` and the
    responsibilities in the ``(B, K, N)`` layout (the first 16 components are used)."""
    m = resp_kn[:, :NUM_SEGMENTS] @ feats  # (B, K, 10): second moments, first moments, counts in one matmul
    counts = m[..., 9]
    means = m[..., 6:9] / counts.clamp(min=eps)[..., None]
    scatter = _sym_from6(m[..., :6]) - counts[..., None, None] * means[..., :, None] * means[..., None, :]
    scatter = 0.5 * (scatter + scatter.transpose(-1, -2))
    return Statistics(counts, means, scatter)


def update_log_weights(
    counts: torch.Tensor, floor: torch.Tensor | float, outlier_cap: float | None = None
) -> torch.Tensor:
    """Mixing weights from component counts ``(B, K)``, each at least ``floor`` (``(K,)`` or a number),
    renormalised; returned as logs. With ``outlier_cap`` the last (outlier) weight is at most that."""
    total = counts.sum(-1, keepdim=True).clamp(min=1e-12)
    w = counts / total
    if outlier_cap is not None:
        seg = w[..., :-1]
        out = w[..., -1:].clamp(max=outlier_cap)
        w = torch.cat([seg / seg.sum(-1, keepdim=True).clamp(min=1e-12) * (1 - out), out], -1)
    w = torch.maximum(w, torch.as_tensor(floor, dtype=counts.dtype, device=counts.device))
    return torch.log(w / w.sum(-1, keepdim=True))
