"""The model of the data, defined once: what the voxels' likelihood under the hand is made of.

Every caller builds its objective from these pieces: the ECM loops and :func:`~torchhand.estimate.em.ecm_step`,
:func:`torchhand.nn.mixture_nll` and the implicit gradients, health, initialisation and calibration.

- The *segments*: 16 Gaussians, posed by the kinematics, their precisions from :func:`segment_precisions`
  (:mod:`torchhand.estimate.mixture` has the E-step kernels that evaluate them).
- The *background* (the outlier component): :func:`background_log_density`, uniform over the voxels' bounding box
  grown by 1 cm (``"box"``, the paper's), or at least the data's own density ``1 / (N v^3)`` (``"occupied"``,
  with the voxel edge ``v`` from :func:`estimate_voxel_size` unless given).
- The *mixing weights*: :func:`initial_log_weights` (proportional to the segments' volumes, the background at
  its starting weight) and their floor, :func:`mixing_weight_floor` (a fraction of each segment's volume share,
  :data:`OUTLIER_WEIGHT_FLOOR` for the background).
- The *joint prior*: :func:`joint_prior_logpdf`, a quadratic pull of the joint angles towards the frame's start.
- The voxel size the occupied density and the sparse flag need: :func:`estimate_voxel_size`,
  :func:`expected_voxels`.
- The fit's *quality*: :func:`segment_support` (each segment's voxels over those its volume predicts) and
  :func:`fit_quality` (the least supported segment's support), with :data:`LOST_QUALITY` the level below which a
  fit is lost.

``docs/likelihood.md`` has the measurements behind these choices (which background density, the quality signal).

Shapes: ``B`` frames, ``N`` voxels, ``K`` components (16 segments, 17 with the background).
"""

from __future__ import annotations

import torch

from torchhand.estimate.mixture import outlier_log_density
from torchhand.hand.model import HandModel
from torchhand.layout import JOINTS

__all__ = [
    "segment_precisions",
    "gaussian_precisions",
    "OUTLIER_DENSITIES",
    "OUTLIER_WEIGHT_FLOOR",
    "background_log_density",
    "initial_log_weights",
    "mixing_weight_floor",
    "joint_prior_logpdf",
    "estimate_voxel_size",
    "expected_voxels",
    "DIFFUSE_SPREAD",
    "LOST_QUALITY",
    "segment_support",
    "fit_quality",
]

#: the background's densities: uniform over the voxels' bounding box (the paper's), over at least twice the
#: occupied volume (the default), or over at least the occupied volume
OUTLIER_DENSITIES = ("box", "diffuse", "occupied")

#: ``"diffuse"``: the background spreads the voxels over at least this many times the volume they occupy
DIFFUSE_SPREAD = 2.0

#: the background's mixing-weight floor (the segments' floor is a fraction of their volume share)
OUTLIER_WEIGHT_FLOOR = 1e-3


def segment_precisions(
    model: HandModel, rotations: torch.Tensor, extra_variance: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Precisions ``(B, 16, 3, 3)`` and log-determinants ``(B, 16)`` of the posed segments' covariances.

    ``Sigma_k = R_k (C_k + v I) R_k^T`` for the segment rotations ``rotations (B, 16, 3, 3)``, the model's local
    covariances ``C_k`` (``model.segment_covariances_local``) and the extra variance ``v`` (m^2), so ``P_k = R_k
    (C_k + v I)^-1 R_k^T``; the inverse and the log-determinant come from a Cholesky factor of the 16 local ``3 x 3``
    matrices, differentiable (twice) in a learnable shape. Every caller's Gaussians (the ECM loops, the loss, the
    implicit gradients, health, calibration) come from here.
    """
    C_inv, logdet = gaussian_precisions(model.segment_covariances_local.to(rotations.dtype), extra_variance)
    P = rotations @ C_inv @ rotations.transpose(-1, -2)
    return P, logdet.expand(rotations.shape[0], -1)


def gaussian_precisions(covariances: torch.Tensor, extra_variance: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The inverse ``(..., 3, 3)`` and log-determinant ``(...)`` of ``covariances + v I`` (``(..., 3, 3)``), from a
    Cholesky factor (differentiable twice): the segments' Gaussians of :func:`segment_precisions`, and of a caller
    that has the posed covariances (calibration's)."""
    C = covariances + extra_variance * torch.eye(3, dtype=covariances.dtype, device=covariances.device)
    L = torch.linalg.cholesky(C)
    return torch.cholesky_inverse(L), 2 * torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)


def background_log_density(
    points: torch.Tensor,
    mask: torch.Tensor,
    density: str = "box",
    voxel_size: float | torch.Tensor | None = None,
    box: torch.Tensor | None = None,
) -> torch.Tensor:
    """Log of the background (outlier) density ``(B,)`` of ``points (B, N, 3)``, ``mask (B, N)``.

    ``density="box"``: uniform over each frame's voxel bounding box grown by 1 cm
    (:func:`~torchhand.estimate.mixture.outlier_log_density`; ``box`` is that value when the caller has it).
    ``"diffuse"``: the larger of the box density and ``1 / (s N v^3)``, uniform over :data:`DIFFUSE_SPREAD` (``s``)
    times the volume the frame's ``N`` valid voxels of edge ``v`` occupy (``v`` a number or ``(B,)``; None:
    :func:`estimate_voxel_size` of the detached points, a property of the data rather than a function to
    differentiate). ``"occupied"``: the same with ``s = 1``, the data's own density (it describes a filled hand as
    well as the segments do: with it the fit's likelihood does not peak at the hand). Differentiable in
    ``points`` through the box.
    """
    if density not in OUTLIER_DENSITIES:
        raise ValueError(f"outlier density: expected one of {OUTLIER_DENSITIES}, got {density!r}")
    if box is None:
        box = outlier_log_density(points, mask)
    if density == "box":
        return box
    if voxel_size is None:
        voxel_size = estimate_voxel_size(points.detach(), mask)
    n = mask.sum(-1).clamp(min=1).to(points.dtype)
    spread = DIFFUSE_SPREAD if density == "diffuse" else 1.0
    return torch.maximum(box, -torch.log(spread * n * voxel_size**3))


def initial_log_weights(model: HandModel, batch: int, outliers: bool, outlier_weight: float = 0.05) -> torch.Tensor:
    """Mixing weights proportional to the segments' volumes (and the outlier weight), as logs ``(B, K)``."""
    v = model.segment_volumes / model.segment_volumes.sum()
    if outliers:
        v = torch.cat([v * (1 - outlier_weight), v.new_tensor([outlier_weight])])
    return v.log().expand(batch, -1).clone()


def mixing_weight_floor(model: HandModel, outliers: bool, outlier_weight: float, fraction: float) -> torch.Tensor:
    """The mixing weights' floor ``(K,)``: ``fraction`` of each segment's volume share (of
    :func:`initial_log_weights`), and :data:`OUTLIER_WEIGHT_FLOOR` for the background (K = 17 with ``outliers``)."""
    floor = initial_log_weights(model, 1, outliers, outlier_weight)[0].exp() * fraction
    if outliers:
        floor = torch.cat([floor[:-1], floor.new_tensor([OUTLIER_WEIGHT_FLOOR])])
    return floor


def joint_prior_logpdf(pose: torch.Tensor, prior_pose: torch.Tensor, weight) -> torch.Tensor:
    """Log of the joint prior ``(B,)`` (up to its constant): ``-1/2 sum_j w_j (q_j - q0_j)^2`` over the 21 joint
    angles of ``pose (B, 27)`` and ``prior_pose (B, 27)``; ``weight`` a number or per joint ``(B, 21)``. The
    exact M-step minimises the same term as the residuals ``sqrt(w_j) (q_j - q0_j)``
    (:class:`~torchhand.estimate.mstep.ExactObjective`)."""
    return -0.5 * (weight * (pose[:, JOINTS] - prior_pose[:, JOINTS]) ** 2).sum(-1)


def expected_voxels(model: HandModel, voxel_size: float | torch.Tensor) -> torch.Tensor:
    """The number of voxels of edge ``voxel_size`` (a number or per frame ``(B,)``) that fill the hand's volume:
    ``model.segment_volumes.sum() / voxel_size**3`` (a number or ``(B,)``)."""
    return model.segment_volumes.sum() / torch.as_tensor(voxel_size, dtype=model.dtype, device=model.device) ** 3


def estimate_voxel_size(points: torch.Tensor, mask: torch.Tensor, sample: int = 24) -> torch.Tensor:
    """Typical voxel spacing ``(B,)`` of ``points (B, N, 3)``, ``mask (B, N)``: the median nearest-neighbour
    distance of a few voxels per frame (0.003 for an empty frame).

    Each frame is first shifted by its centroid rounded to whole metres: ``cdist`` expands the distances as
    ``|x|^2 + |y|^2 - 2 x.y``, which in float32 cancels badly far from the origin (at 100 m the estimate was 10x
    too large). The shift is exact in floating point where it matters and zero within half a metre of the
    origin, where the estimate is the one of the unshifted voxels (bit for bit, so results there are unchanged).
    """
    B, N, _ = points.shape
    if N == 0:
        return points.new_full((B,), 0.003)
    mask = mask.bool()
    n = mask.sum(1).clamp(min=1)[:, None]
    offset = ((points * mask[..., None]).sum(1) / n).round()  # (B, 3)
    points = points - offset[:, None]
    idx = torch.linspace(0, N - 1, min(sample, N), device=points.device).long()
    d = torch.cdist(points[:, idx], points)  # (B, s, N)
    d.masked_fill_(~mask[:, None, :] | (d < 1e-9), float("inf"))  # padding and the voxel itself
    nn = d.amin(-1)
    nn.masked_fill_(~mask[:, idx] | ~torch.isfinite(nn), float("nan"))
    v = nn.nanmedian(-1).values
    return torch.where(torch.isfinite(v), v, torch.full_like(v, 0.003))


#: a fitted frame whose :func:`fit_quality` is below this is ``lost``
LOST_QUALITY = 0.4


def segment_support(
    model: HandModel, counts: torch.Tensor, n_valid: torch.Tensor, voxel_size: float | torch.Tensor
) -> torch.Tensor:
    """Each segment's support ``(B, 16)``: its voxels (the E-step's ``counts (B, 16)``) over the voxels its volume
    share predicts of the hand, capped at 1.

    The hand's voxels are taken as the fewer of the frame's ``n_valid (B,)`` voxels and the number its volume
    predicts at ``voxel_size`` (:func:`expected_voxels`): clutter or a hull's phantom volume add voxels the hand
    does not hold, and where the voxel size is underestimated (jittered voxels look closer together) the
    prediction is too large and the frame's own count is the better bound.
    """
    share = model.segment_volumes / model.segment_volumes.sum()
    expected = expected_voxels(model, voxel_size)
    hand = torch.minimum(n_valid.to(counts.dtype), torch.as_tensor(expected, dtype=counts.dtype, device=counts.device))
    return (counts / (hand.clamp(min=1)[..., None] * share)).clamp(max=1.0)


def fit_quality(
    model: HandModel, counts: torch.Tensor, n_valid: torch.Tensor, voxel_size: float | torch.Tensor
) -> torch.Tensor:
    """The fit's quality ``(B,)`` in ``[0, 1]``, higher is better: the support of its least supported segment
    (:func:`segment_support`). 1 when every segment holds the voxels its volume predicts; a fit off the voxels,
    or with a digit where there are none, has a segment that explains few voxels and scores near 0. A fit is
    ``lost`` below :data:`LOST_QUALITY`."""
    return segment_support(model, counts, n_valid, voxel_size).amin(-1)
