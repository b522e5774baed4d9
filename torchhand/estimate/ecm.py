"""The ECM loop: E-step, mixing-weight update, constrained M-step, per-element convergence."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from torchhand.errors import ShapeError, check_mask, check_same_device, check_tensor
from torchhand.estimate.mixture import _e_step_kn, _features, _statistics_kn, outlier_log_density, update_log_weights
from torchhand.estimate.mstep import ExactObjective, paper_m_step, prior_weights, segment_shape
from torchhand.hand.model import HandModel, retract_pose
from torchhand.solver import damped_step

__all__ = ["ECMConfig", "ECMInfo", "ecm", "initial_log_weights", "estimate_voxel_size", "WIDE_BASIN"]

#: coarse-to-fine extra variances for a single fit from a rough start: (10 mm)^2 then (5 mm)^2
WIDE_BASIN = (1e-4, 2.5e-5)


@dataclass
class ECMConfig:
    """Settings of :func:`ecm`.

    Attributes:
        method: ``"exact"`` or ``"paper"`` M-step.
        max_iters: EM iteration cap per frame.
        tol: convergence when the log-likelihood changes by less than ``tol`` per voxel ...
        step_tol: ... and no pose parameter moved by more than ``step_tol`` (metres / radians).
        m_iters: Gauss-Newton iterations inside one paper M-step (the exact M-step takes one damped step per
            EM iteration, accepted on the observed-data log-posterior).
        outliers: add the uniform outlier component.
        outlier_weight: its starting mixing weight.
        weight_floor: a segment's weight never falls below this fraction of its volume share.
        prior_weight: pull of the joint angles towards the frame's starting pose (per radian^2).
        relaxation: the exact loop's Gauss-Newton steps are over-relaxed by this factor (a rejected trial
            falls back with more damping), which speeds up EM's linear convergence.
        compact_fraction: the exact loop drops converged frames from its working batch once fewer than this
            fraction of it are still iterating.
        support_weight: extra pull on the joints of a segment with fewer voxels than its volume predicts, per
            missing voxel (see :func:`torchhand.estimate.mstep.prior_weights`).
        extra_variance: isotropic variance (m^2) added to each segment's fixed covariance (voxel noise).
        outlier_density: the outlier component's density in the final stage: ``"box"`` (uniform over the
            voxels' bounding box) or ``"occupied"`` (uniform over the occupied volume, ``1 / (N v^3)``: a segment
            keeps only the voxels it explains better than the data's own density, which makes the fit robust to
            wrist mass and hull bulges, at the price of a narrower basin of convergence).
        outlier_cap: the outlier weight's upper bound (1 = none).
        coarse_to_fine: extra variances (m^2) of stages run first, each to convergence, with the box outlier
            density: blurred segments widen the basin of convergence for far-off starts (``WIDE_BASIN``).
        voxel_size: voxel edge for the occupied density, a number or per frame ``(B,)`` (default: estimated
            from the voxels' spacing, :func:`estimate_voxel_size`).
    """

    method: str = "exact"
    max_iters: int = 30
    tol: float = 1e-2
    step_tol: float = 3e-3
    m_iters: int = 3
    outliers: bool = True
    outlier_weight: float = 0.05
    weight_floor: float = 0.25
    prior_weight: float = 1.0
    support_weight: float = 10.0
    relaxation: float = 1.5
    compact_fraction: float = 0.9
    extra_variance: float = 0.0
    outlier_density: str = "occupied"
    outlier_cap: float = 1.0
    coarse_to_fine: tuple[float, ...] = ()
    voxel_size: float | torch.Tensor | None = None

    def __post_init__(self):
        if self.outlier_density not in ("box", "occupied"):
            raise ValueError(f"ECMConfig.outlier_density: expected 'box' or 'occupied', got {self.outlier_density!r}")
        if self.method not in ("exact", "paper"):
            raise ValueError(f"ECMConfig.method: expected 'exact' or 'paper', got {self.method!r}")


@dataclass
class ECMInfo:
    """Per-frame outcome, all ``(B, ...)`` tensors: iterations, final log-likelihood, converged flags,
    empty-frame flags and the mixing weights ``(B, K)`` (K = 17 with the outlier component)."""

    iterations: torch.Tensor
    loglik: torch.Tensor
    converged: torch.Tensor
    empty: torch.Tensor
    weights: torch.Tensor


def initial_log_weights(model: HandModel, batch: int, outliers: bool, outlier_weight: float = 0.05) -> torch.Tensor:
    """Mixing weights proportional to the segments' volumes (and the outlier weight), as logs ``(B, K)``."""
    v = model.segment_volumes / model.segment_volumes.sum()
    if outliers:
        v = torch.cat([v * (1 - outlier_weight), v.new_tensor([outlier_weight])])
    return v.log().expand(batch, -1).clone()


def _precisions(model: HandModel, R: torch.Tensor, extra_variance: float):
    lam, U = segment_shape(model)
    lam = lam + extra_variance
    Q = R @ U
    P = Q @ torch.diag_embed(1.0 / lam) @ Q.transpose(-1, -2)
    logdet = lam.log().sum(-1).expand(R.shape[0], -1)
    return P, logdet


def ecm(
    model: HandModel,
    points: torch.Tensor,
    mask: torch.Tensor,
    init: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    config: ECMConfig | None = None,
) -> tuple[torch.Tensor, torch.Tensor, ECMInfo]:
    """Fit poses to voxel frames by ECM.

    Args:
        points: ``(B, N, 3)`` voxel centres; mask: ``(B, N)`` bool (padding False).
        init: ``(B, 27)`` starting poses. log_weights: ``(B, K)`` starting log mixing weights (default: by
            volume); K = 17 when ``config.outliers``.

    Returns:
        ``pose (B, 27)`` (within the joint limits), ``log_weights (B, K)`` to carry to the next frame, and an
        :class:`ECMInfo`. A frame without voxels keeps its starting pose and is flagged ``empty``.
    """
    config = config or ECMConfig()
    check_tensor(points, "B N 3", "points")
    check_mask(mask, points)
    check_tensor(init, "B 27", "init")
    check_same_device(points, mask, init, model.lower, names=("points", "mask", "init", "model"))
    B = points.shape[0]
    if init.shape[0] != B:
        raise ShapeError(f"init: expected {B} poses like points, got {init.shape[0]}")
    K = 17 if config.outliers else 16
    if log_weights is None:
        log_weights = initial_log_weights(model, B, config.outliers, config.outlier_weight)
    elif log_weights.shape != (B, K):
        raise ShapeError(f"log_weights: expected shape ({B}, {K}), got {tuple(log_weights.shape)}")
    mask = mask.bool()
    n_valid = mask.sum(1)
    empty = n_valid == 0
    # centre each frame for numerical range (float32 quadratic forms); poses are shifted accordingly
    centre = (points * mask[..., None]).sum(1) / n_valid.clamp(min=1)[:, None]
    pts = (points - centre[:, None]) * mask[..., None]
    pose = model.clamp(init.clone())
    pose[:, :3] = pose[:, :3] - centre
    prior_pose = pose.clone()
    # outlier densities of the stages: uniform over the voxels' bounding box (wide basin), then uniform over
    # the occupied volume (robust: segments keep only voxels they explain better than the data's own density)
    stages = [(None, ev) for ev in config.coarse_to_fine] + [(None, config.extra_variance)]
    if config.outliers:
        box = outlier_log_density(pts, mask)
        final = box
        if config.outlier_density == "occupied":
            vs = estimate_voxel_size(pts, mask) if config.voxel_size is None else config.voxel_size
            final = torch.maximum(box, -torch.log(n_valid.clamp(min=1).to(pts.dtype) * vs**3))
        stages = [(box, ev) for ev in config.coarse_to_fine] + [(final, config.extra_variance)]
    feats = _features(pts)
    floor = initial_log_weights(model, 1, config.outliers, config.outlier_weight)[0].exp() * config.weight_floor
    cap = None
    if config.outliers:
        floor[-1] = 1e-3
        cap = config.outlier_cap if config.outlier_cap < 1 else None
    loop = _loop_exact if config.method == "exact" else _loop_paper
    iters = torch.zeros(B, dtype=torch.long, device=points.device)
    for olog, ev in stages:
        cfg = config if ev == config.extra_variance else dataclasses.replace(config, extra_variance=ev)
        pose, log_weights, loglik, it, converged = loop(
            model, pts, feats, mask, pose, prior_pose, log_weights, olog, floor, cap, empty.clone(), n_valid, cfg
        )
        iters = iters + it
    pose[:, :3] = pose[:, :3] + centre
    pose = torch.where(empty[:, None], model.clamp(init), pose)
    loglik = torch.where(empty, torch.zeros_like(loglik), loglik)
    info = ECMInfo(iters, loglik, converged & ~empty, empty, log_weights.exp())
    return pose, log_weights, info


def estimate_voxel_size(points: torch.Tensor, mask: torch.Tensor, sample: int = 24) -> torch.Tensor:
    """Typical voxel spacing ``(B,)`` of ``points (B, N, 3)``: the median nearest-neighbour distance of a few
    voxels per frame (0.003 for an empty frame)."""
    B, N, _ = points.shape
    if N == 0:
        return points.new_full((B,), 0.003)
    idx = torch.linspace(0, N - 1, min(sample, N), device=points.device).long()
    d = torch.cdist(points[:, idx], points)  # (B, s, N)
    d.masked_fill_(~mask[:, None, :] | (d < 1e-9), float("inf"))  # padding and the voxel itself
    nn = d.amin(-1)
    nn.masked_fill_(~mask[:, idx] | ~torch.isfinite(nn), float("nan"))
    v = nn.nanmedian(-1).values
    return torch.where(torch.isfinite(v), v, torch.full_like(v, 0.003))


def _counts(resp, resp_out):
    counts = resp.sum(-1)
    return counts if resp_out is None else torch.cat([counts, resp_out.sum(-1, keepdim=True)], -1)


def _prior_logpdf(pose, prior_pose, weight):
    """Log of the joint prior ``(B,)``; ``weight`` a number or per joint ``(B, 21)``."""
    return -0.5 * (weight * (pose[:, 6:] - prior_pose[:, 6:]) ** 2).sum(-1)


def _loop_exact(model, pts, feats, mask, pose, prior_pose, log_weights, olog, floor, cap, done, n_valid, config):
    """Levenberg-Marquardt on the EM surrogate, one forward kinematics per iteration.

    Each iteration evaluates the trial pose's E-step; the observed-data log-posterior decides acceptance. An
    accepted trial's sufficient statistics give the exact M-step objective, linearised at the trial with the
    same kinematics; a damped Gauss-Newton step on it proposes the next trial. A rejected trial is retried from
    the last accepted linearisation with more damping, so the objective never decreases.

    Converged elements leave the working set: when fewer than ``compact_fraction`` of it are still active, the
    batch is compacted, so a few hard frames do not keep the whole batch iterating.
    """
    B = pose.shape[0]
    dev, dt = pose.device, pose.dtype
    out_pose, out_lw = pose.clone(), log_weights.clone()
    out_ll = torch.full((B,), -math.inf, dtype=dt, device=dev)
    out_iters = torch.zeros(B, dtype=torch.long, device=dev)
    out_conv = torch.zeros(B, dtype=torch.bool, device=dev)
    W = (~done).nonzero().squeeze(1)
    w = {
        "feats": feats[W], "mask": mask[W], "prior": prior_pose[W], "n_valid": n_valid[W],
        "olog": None if olog is None else olog[W], "pose": pose[W], "pose_acc": pose[W], "lw": log_weights[W],
        "best": torch.full((len(W),), -math.inf, dtype=dt, device=dev),
        "loglik": torch.full((len(W),), -math.inf, dtype=dt, device=dev),
        "lam": torch.full((len(W),), 1e-3, dtype=dt, device=dev),
        "iters": torch.zeros(len(W), dtype=torch.long, device=dev),
        "conv": torch.zeros(len(W), dtype=torch.bool, device=dev),
        "r_acc": None, "J_acc": None,
    }  # fmt: skip

    def write_back():
        out_pose[W], out_lw[W], out_ll[W] = w["pose_acc"], w["lw"], w["loglik"]
        out_iters[W], out_conv[W] = w["iters"], w["conv"]

    for _ in range(config.max_iters if len(W) else 0):
        pose_w, prior_w = w["pose"], w["prior"]
        st = model.state(pose_w, "segments", check=False)
        P, logdet = _precisions(model, st.T_world_segment[..., :3, :3], config.extra_variance)
        resp, resp_out, ll = _e_step_kn(w["feats"], w["mask"], st.means, P, logdet, w["lw"], w["olog"])
        stats = _statistics_kn(w["feats"], resp)
        pw = prior_weights(model, stats.counts, config.prior_weight, config.support_weight)
        obj = ll + _prior_logpdf(pose_w, prior_w, pw)
        active = ~w["conv"]
        accept = active & (obj >= w["best"])
        gain = (obj - w["best"]) / w["n_valid"].clamp(min=1)
        r, J = ExactObjective(model, stats, prior_w, pw, config.extra_variance)(pose_w, st)
        if w["r_acc"] is None:
            w["r_acc"], w["J_acc"] = r, J
        w["r_acc"] = torch.where(accept[:, None], r, w["r_acc"])
        w["J_acc"] = torch.where(accept[:, None, None], J, w["J_acc"])
        w["pose_acc"] = torch.where(accept[:, None], pose_w, w["pose_acc"])
        new_lw = update_log_weights(_counts(resp, resp_out), floor, cap)
        w["lw"] = torch.where(accept[:, None], new_lw, w["lw"])
        w["loglik"] = torch.where(accept, ll, w["loglik"])
        w["best"] = torch.where(accept, obj, w["best"])
        w["lam"] = torch.where(accept, (w["lam"] / 3).clamp(min=1e-7), w["lam"] * 4)
        w["iters"] = w["iters"] + active.long()
        step = damped_step(w["r_acc"], w["J_acc"], w["lam"], w["pose_acc"], model.lower, model.upper)
        small = step.abs().amax(-1) < config.step_tol
        w["conv"] = w["conv"] | (active & ((accept & (gain < config.tol) & small) | (w["lam"] > 1e6)))
        if bool(w["conv"].all()):
            break
        trial = model.clamp(retract_pose(w["pose_acc"], step * config.relaxation))
        w["pose"] = torch.where(w["conv"][:, None], w["pose_acc"], trial)
        still = ~w["conv"]
        if int(still.sum()) < config.compact_fraction * len(W):
            write_back()
            keep = still.nonzero().squeeze(1)
            W = W[keep]
            w = {k: (None if v is None else v[keep]) for k, v in w.items()}
    write_back()
    return out_pose, out_lw, out_ll, out_iters, out_conv


def _loop_paper(model, pts, feats, mask, pose, prior_pose, log_weights, olog, floor, cap, done, n_valid, config):
    """The paper's loop: E-step, then the clamp / extract / project M-step run to its own convergence."""
    B = pose.shape[0]
    dev, dt = pose.device, pose.dtype
    iters = torch.zeros(B, dtype=torch.long, device=dev)
    converged = torch.zeros(B, dtype=torch.bool, device=dev)
    loglik = torch.full((B,), -math.inf, dtype=dt, device=dev)
    for _ in range(config.max_iters):
        st = model.state(pose, check=False)
        P, logdet = _precisions(model, st.T_world_segment[..., :3, :3], config.extra_variance)
        resp, resp_out, ll = _e_step_kn(feats, mask, st.means, P, logdet, log_weights, olog)
        stats = _statistics_kn(feats, resp)
        new_lw = update_log_weights(_counts(resp, resp_out), floor, cap)
        pw = prior_weights(model, stats.counts, config.prior_weight, config.support_weight)
        new_pose, _ = paper_m_step(model, pose, stats, prior_pose, pw, config.m_iters)
        active = ~done
        iters = iters + active.long()
        step = (new_pose - pose).abs().amax(-1)
        dll = (ll - loglik).abs() / n_valid.clamp(min=1)
        conv = active & (dll < config.tol) & (step < config.step_tol)
        pose = torch.where(active[:, None], new_pose, pose)
        log_weights = torch.where(active[:, None], new_lw, log_weights)
        loglik = torch.where(active, ll, loglik)
        converged = converged | conv
        done = done | conv
        if bool(done.all()):
            break
    return pose, log_weights, loglik, iters, converged
