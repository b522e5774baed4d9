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
- The *forearm*: part of the background, a Gaussian below the wrist (:func:`forearm_start`) whose share, mean
  and covariance are fitted with the pose (:func:`forearm_update`), so that a forearm's dense voxels are
  explained as what they are and do not pull the palm (:func:`background_with_forearm`).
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

import math

import torch

from torchhand.estimate.mixture import e_step_kn, outlier_log_density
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
    "pose_quality",
    "FOREARM_START",
    "FOREARM_STD_RANGE",
    "FOREARM_ANCHOR",
    "FOREARM_SHARE_START",
    "FOREARM_PARAMS",
    "forearm_start",
    "background_with_forearm",
    "forearm_update",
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


def pose_quality(
    model: HandModel,
    features: torch.Tensor,
    mask: torch.Tensor,
    pose: torch.Tensor,
    log_weights: torch.Tensor,
    background: torch.Tensor | None,
    extra_variance: float,
    voxel_size: float | torch.Tensor,
) -> torch.Tensor:
    """:func:`fit_quality` ``(B,)`` of ``pose (B, 27)`` from one E-step on the voxels' features ``(B, N, 10)``
    (:func:`~torchhand.estimate.mixture.voxel_features`), ``mask (B, N)``, with ``log_weights (B, K)``, the
    background's log-density (``(B,)``, per voxel ``(B, N)``, or None without it) and the segments blurred by
    ``extra_variance``."""
    st = model.state(pose, "none", check=False)
    P, logdet = segment_precisions(model, st.T_world_segment[..., :3, :3], extra_variance)
    resp, _, _ = e_step_kn(features, mask, st.means, P, logdet, log_weights, background)
    return fit_quality(model, resp.sum(-1), mask.sum(-1), voxel_size)


# ---------------------------------------------------------------------------------------------- the forearm
#: the forearm term's start below the wrist keypoint along the palm's axis, and its standard deviations along and
#: across that axis (m): about the forearm's first 6 cm
FOREARM_START = (0.035, 0.017, 0.012)
#: the range of the forearm Gaussian's standard deviations (m): never as thin as a finger, never wider than 4 cm
FOREARM_STD_RANGE = (0.006, 0.04)
#: the forearm's centre stays at least this far beyond the wrist keypoint along the palm's axis (m)
FOREARM_ANCHOR = 0.01
#: the forearm's starting share of the background
FOREARM_SHARE_START = 0.5
#: the forearm term's parameters per frame: mean (3), covariance (9, row-major), log of its share of the background
FOREARM_PARAMS = 13

_LOG_2PI = math.log(2 * math.pi)


def forearm_start(model: HandModel, pose: torch.Tensor) -> torch.Tensor:
    """The forearm term's starting parameters ``(B, 13)`` at ``pose (B, 27)``: a Gaussian centred
    :data:`FOREARM_START` below the wrist keypoint along the palm's ``-y`` axis (the forearm's direction with the
    wrist straight), at :data:`FOREARM_SHARE_START` of the background."""
    st = model.state(pose, "none", check=False)
    R = st.T_world_segment[:, 0, :3, :3]
    centre, along, across = FOREARM_START
    m = st.keypoints[:, 0] - centre * R[..., :, 1]
    S = R @ torch.diag(pose.new_tensor([across**2, along**2, across**2])) @ R.transpose(-1, -2)
    share = pose.new_full((pose.shape[0], 1), math.log(FOREARM_SHARE_START))
    return torch.cat([m, S.reshape(-1, 9), share], -1)


def _forearm_parts(forearm: torch.Tensor):
    return forearm[:, :3], forearm[:, 3:12].reshape(-1, 3, 3), forearm[:, 12]


def background_with_forearm(
    points: torch.Tensor, uniform_log: torch.Tensor, forearm: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The background's log-density per voxel ``(B, N)`` with the forearm term: the mixture ``(1 - a) u + a
    N(x; m, S)`` of the uniform density ``u`` (``uniform_log (B,)``, :func:`background_log_density`) and the forearm
    Gaussian (``forearm (B, 13)``: ``m``, ``S``, ``log a``), at ``points (B, N, 3)``; and the forearm's share of it
    ``(B, N)`` (the responsibility of the forearm within the background). Differentiable in the points and the
    parameters."""
    m, S, log_a = _forearm_parts(forearm)
    L = torch.linalg.cholesky(S)
    z = torch.linalg.solve_triangular(L, (points - m[:, None]).transpose(1, 2), upper=False)  # (B, 3, N)
    half_logdet = torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)
    f = log_a[:, None] - 0.5 * (z * z).sum(1) - half_logdet[:, None] - 1.5 * _LOG_2PI
    total = torch.logaddexp(uniform_log[:, None] + torch.log1p(-log_a.exp())[:, None], f)
    return total, (f - total).exp()


def forearm_update(
    points: torch.Tensor,
    forearm_resp: torch.Tensor,
    background_resp: torch.Tensor,
    wrist: torch.Tensor,
    palm_y: torch.Tensor,
    forearm: torch.Tensor,
) -> torch.Tensor:
    """The forearm term's conditional maximisation ``(B, 13)``: its share of the background, mean and covariance
    from the voxels' forearm responsibilities ``forearm_resp (B, N)`` (the background's ``background_resp (B, N)``
    times the forearm's share of it), the covariance's standard deviations held within :data:`FOREARM_STD_RANGE`
    and the centre at least :data:`FOREARM_ANCHOR` beyond the ``wrist (B, 3)`` along ``-palm_y (B, 3)`` (the
    palm's axis), so that the term describes what lies beyond the wrist and never a part of the hand. A frame
    whose forearm explains fewer than 3 voxels keeps its mean and covariance."""
    m0, S0, _ = _forearm_parts(forearm)
    n_f = forearm_resp.sum(-1)
    share = (n_f / background_resp.sum(-1).clamp(min=1e-12)).clamp(1e-3, 0.999)
    m = (forearm_resp[..., None] * points).sum(1) / n_f.clamp(min=1e-12)[:, None]
    d = points - m[:, None]
    S = torch.einsum("bn,bni,bnj->bij", forearm_resp, d, d) / n_f.clamp(min=1e-12)[:, None, None]
    lam, V = torch.linalg.eigh(0.5 * (S + S.transpose(-1, -2)).double())
    lo, hi = FOREARM_STD_RANGE
    S = (V @ torch.diag_embed(lam.clamp(lo**2, hi**2)) @ V.transpose(-1, -2)).to(points.dtype)
    beyond = ((m - wrist) * -palm_y).sum(-1)
    m = m + (FOREARM_ANCHOR - beyond).clamp(min=0)[:, None] * -palm_y
    ok = n_f > 3
    m = torch.where(ok[:, None], m, m0)
    S = torch.where(ok[:, None, None], S, S0)
    return torch.cat([m, S.reshape(-1, 9), share.log()[:, None]], -1)
