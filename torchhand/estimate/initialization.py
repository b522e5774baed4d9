"""Initialisation without a given start: a batched multi-start over frames x hypotheses.

:func:`initialize` fits every frame of ``points (B, N, 3)``, ``mask (B, N)`` from H starting hypotheses at once
and keeps, per frame, the fit with the best log-posterior. The hypotheses combine

* palm orientations from the voxel cloud: its principal axes matched to those of the hand's mixture in each
  finger configuration, with the four sign choices (``"principal"``) and the 20 other axis orders and signs
  (``"order"``, the 24 proper signed permutations in all), a spread of rotations about the matched axes
  (``"spread"``), and a coarse uniform cover of SO(3) as a fallback (``"uniform"``,
  :func:`torchhand.hand.prior.uniform_rotations` with a fixed seed);
* finger configurations from the modes of the pose prior (:class:`torchhand.hand.prior.PosePrior`: open,
  relaxed, fist, pinch, point, cylindrical, spherical);
* the palm centre placed so that the hypothesis' mixture mean falls on the voxels' centroid;
* optional ``extra`` starts given by the caller (the tracker's motion prediction when it re-initialises a lost
  frame), which skip the first stage and always reach the last.

The fit runs in stages, each one batched call over all frames x hypotheses, cutting hypotheses early:

1. *screen*, on a fixed subsample of ``screen_voxels`` voxels per frame: every hypothesis is scored at its
   start by one E-step (:func:`score_hypotheses`: blurred segments, no Jacobians); the ``screen_keep`` best per
   frame run ``screen_iters`` coarse ECM iterations (:func:`~torchhand.estimate.em.ecm`, extra variance
   ``screen_variance``, box outlier density, no forearm term: fitted to a hypothesis far off, the term would
   explain the voxels it misses);
2. *refine*: the ``keep`` best (log-likelihood per voxel) run the coarse-to-fine ECM stages
   (``ECMConfig.coarse_to_fine``, default :data:`~torchhand.estimate.em.WIDE_BASIN`) on ``refine_voxels``
   voxels (no forearm term either);
3. *final*: the ``finalists`` best run the final ECM stage (the given ``ECMConfig``) on all voxels, with tight
   tolerances; the best log-posterior (the final log-likelihood, minus ``prior_weight`` times the pose prior's
   energy) among the fits not ``lost`` (:attr:`~torchhand.estimate.em.ECMInfo.lost`: a segment without the
   voxels its volume predicts) wins, or among all when every one is lost.

``side="auto"`` runs both hands (the model and its mirror image) and keeps, per frame, the side whose best
fit is not lost, or scores higher when neither (or both) is.

Autograd is cut off on purpose: the result is a starting point (a discrete choice among fits), computed under
``torch.no_grad``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass

import torch

from torchhand import so3
from torchhand.errors import ModelError, ShapeError, check_mask, check_same_device, check_tensor
from torchhand.estimate.em import (
    WIDE_BASIN,
    ECMConfig,
    ECMInfo,
    check_model_dtype,
    ecm,
)
from torchhand.estimate.likelihood import estimate_voxel_size, initial_log_weights
from torchhand.estimate.mixture import log_gaussians_kn, outlier_log_density, voxel_features
from torchhand.estimate.mstep import segment_shape
from torchhand.estimate.stages import select_rows
from torchhand.hand.model import HandModel
from torchhand.hand.prior import MODES, PosePrior, uniform_rotations
from torchhand.hand.shape import HandShape
from torchhand.layout import NUM_PARAMS, PALM_R, PALM_T

__all__ = ["InitConfig", "InitInfo", "initialize", "hypotheses", "mirror_model", "HYPOTHESIS_KINDS"]

#: the kinds of hypotheses, in the order of :attr:`InitInfo.kinds` codes
HYPOTHESIS_KINDS = ("principal", "order", "spread", "uniform", "extra")


@dataclass
class InitConfig:
    """Settings of :func:`initialize`.

    Attributes:
        modes: names of the pose prior's modes to start the fingers from (default: all of
            :data:`torchhand.hand.prior.MODES`).
        orders: add the 20 other axis orders and signs (``"order"`` hypotheses) to the four principal ones.
        spread_deg: angles (deg) of the rotations about each matched principal axis, both senses, around the
            four principal hypotheses (``"spread"``; ``()`` for none).
        uniform: rotations of the coarse uniform cover of SO(3) per mode (``"uniform"``; 0 for none).
        screen_voxels: voxels per frame (a fixed, evenly strided subsample) of the screening stage.
        screen_variance: the screening stage's extra variance (m^2).
        screen_keep: hypotheses per frame that, after the one-E-step look at all of them
            (:func:`score_hypotheses`), run ``screen_iters`` coarse ECM iterations on the subsample.
        screen_iters: ECM iterations of the screening stage.
        keep: hypotheses per frame that go on to the coarse-to-fine fit (extra starts come on top).
        refine_voxels: voxels per frame (subsample) of the coarse-to-fine stage; refine_iters: its iteration cap
            per coarse stage.
        finalists: the best refined fits per frame that run the final fit on all voxels.
        final_tol, final_step_tol: the final fit's convergence tolerances (at most those of ``ecm``): tighter
            than the tracker's, so a far-started fit ends where a close-started one does.
        prior_weight: weight of the pose prior's energy in the score (0: the log-likelihood alone).
        seed: of the uniform cover.
        ecm: settings of the final fit; its ``coarse_to_fine`` stages run first (default: ``WIDE_BASIN``, when
            the given config has none). None: ``ECMConfig()``; in the tracker (``TrackConfig.init``), the tracking
            ECM settings ``TrackConfig.ecm``.
    """

    modes: tuple[str, ...] | None = None
    orders: bool = True
    spread_deg: tuple[float, ...] = (35.0,)
    uniform: int = 16
    screen_voxels: int = 160
    screen_iters: int = 4
    screen_keep: int = 48
    screen_variance: float = WIDE_BASIN[0]
    keep: int = 4
    refine_voxels: int = 512
    refine_iters: int = 15
    finalists: int = 2
    final_tol: float = 1e-3
    final_step_tol: float = 5e-4
    prior_weight: float = 0.0
    seed: int = 0
    ecm: ECMConfig | None = None

    def __post_init__(self):
        if self.modes is not None:
            unknown = [m for m in self.modes if m not in MODES]
            if unknown or not self.modes:
                raise ValueError(f"InitConfig.modes: expected some of {MODES}, got {self.modes!r}")
        for name in (
            "screen_voxels",
            "screen_iters",
            "screen_keep",
            "keep",
            "refine_voxels",
            "refine_iters",
            "finalists",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"InitConfig.{name}: expected an integer >= 1, got {v!r}")
        if isinstance(self.uniform, bool) or not isinstance(self.uniform, int) or self.uniform < 0:
            raise ValueError(f"InitConfig.uniform: expected an integer >= 0, got {self.uniform!r}")
        if not (self.prior_weight >= 0 and math.isfinite(self.prior_weight)):
            raise ValueError(f"InitConfig.prior_weight: expected a number >= 0, got {self.prior_weight!r}")
        if not (self.screen_variance > 0):
            raise ValueError(f"InitConfig.screen_variance: expected a variance > 0, got {self.screen_variance!r}")

    def final_config(self) -> ECMConfig:
        """The ECM settings of the refining stage (``ecm``, with ``WIDE_BASIN`` stages if it has none)."""
        cfg = self.ecm or ECMConfig()
        return cfg if cfg.coarse_to_fine else dataclasses.replace(cfg, coarse_to_fine=WIDE_BASIN)


@dataclass
class InitInfo:
    """What :func:`initialize` did, per frame and hypothesis (the per-hypothesis table).

    Attributes:
        starts: ``(B, H, 27)`` the starting poses of the hypotheses (of the winning side's model).
        kinds: ``(H,)`` long, the kind of each hypothesis (index into :data:`HYPOTHESIS_KINDS`).
        modes: ``(H,)`` long, the prior mode it starts the fingers from (-1 for an extra start).
        screen_scores: ``(B, H)`` log-likelihood per voxel after the screening stage (``+inf`` for extra starts,
            which skip it).
        kept: ``(B, L)`` long, the hypotheses refined (the ``keep`` best, then the extra starts).
        refined: ``(B, L, 27)`` their fitted poses. refined_scores: ``(B, L)`` their log-posteriors.
        best: ``(B,)`` long, the winning hypothesis (index into H).
        side: per frame, ``"right"`` or ``"left"`` (the winning model's side).
        side_scores: ``{side: (B,)}`` the best score of each side tried.
        ecm: the :class:`~torchhand.estimate.em.ECMInfo` of the winning fits ``(B, ...)``.
    """

    starts: torch.Tensor
    kinds: torch.Tensor
    modes: torch.Tensor
    screen_scores: torch.Tensor
    kept: torch.Tensor
    refined: torch.Tensor
    refined_scores: torch.Tensor
    best: torch.Tensor
    side: list[str]
    side_scores: dict[str, torch.Tensor]
    ecm: ECMInfo

    def table(self, b: int) -> list[dict]:
        """Frame ``b``'s hypotheses as rows: index, kind, mode, screen score, refined score (None if not refined),
        winner."""
        refined = dict(zip(self.kept[b].tolist(), self.refined_scores[b].tolist()))
        best = int(self.best[b])
        rows = []
        for h in range(self.kinds.shape[0]):
            m = int(self.modes[h])
            rows.append(
                {
                    "hypothesis": h,
                    "kind": HYPOTHESIS_KINDS[int(self.kinds[h])],
                    "mode": MODES[m] if m >= 0 else None,
                    "screen_score": float(self.screen_scores[b, h]),
                    "refined_score": refined.get(h),
                    "winner": h == best,
                }
            )
        return rows


def _signed_permutations(dtype, device) -> torch.Tensor:
    """The 24 proper rotations ``(24, 3, 3)`` that permute and flip the axes; the 4 diagonal ones first."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            P = torch.zeros(3, 3, dtype=torch.float64)
            for i, j in enumerate(perm):
                P[i, j] = signs[i]
            if torch.linalg.det(P) > 0:
                mats.append(P)
    return torch.stack(mats).to(device, dtype)  # identity permutation first: its 4 sign choices lead


def _axes(cov: torch.Tensor) -> torch.Tensor:
    """Principal axes ``(..., 3, 3)`` (columns, ascending variance) of covariances ``(..., 3, 3)``, a proper
    rotation (computed in float64)."""
    _, E = torch.linalg.eigh(cov.double())
    E = E.clone()
    E[..., 2] = E[..., 2] * torch.linalg.det(E).sign()[..., None]
    return E.to(cov.dtype)


def _mixture_moments(model: HandModel, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean ``(M, 3)`` and covariance ``(M, 3, 3)`` of the hand's solid volume at poses ``(M, 27)`` (volume
    weighted mixture of the segments' moments)."""
    means, covs = model.gaussians(pose)
    w = model.segment_volumes / model.segment_volumes.sum()
    mu = (w[:, None] * means).sum(-2)
    d = means - mu[:, None]
    cov = (w[:, None, None] * (covs + d[..., :, None] * d[..., None, :])).sum(-3)
    return mu, cov


def _cloud_moments(points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centroid ``(B, 3)`` and covariance ``(B, 3, 3)`` of masked voxels."""
    m = mask.to(points.dtype)[..., None]
    n = m.sum(1).clamp(min=1)
    c = (points * m).sum(1) / n
    d = (points - c[:, None]) * m
    return c, d.transpose(1, 2) @ d / n[..., None]


def hypotheses(
    model: HandModel, points: torch.Tensor, mask: torch.Tensor, config: InitConfig | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The starting hypotheses of :func:`initialize` (see the module doc).

    Args:
        points: ``(B, N, 3)``, mask: ``(B, N)`` bool, in the model's dtype and on its device.

    Returns:
        ``starts (B, H, 27)`` (within the joint limits), ``kinds (H,)`` and ``modes (H,)`` long (see
        :class:`InitInfo`).
    """
    config = config or InitConfig()
    dt, dev = model.dtype, model.device
    B = points.shape[0]
    prior = PosePrior(model)
    names = config.modes or MODES
    mode_idx = torch.tensor([MODES.index(m) for m in names], device=dev)
    mode_pose = prior.mode_poses()[mode_idx]  # (M, 27)
    M = mode_pose.shape[0]
    mu_m, cov_m = _mixture_moments(model, mode_pose)
    E_m = _axes(cov_m)  # (M, 3, 3)
    c, cov = _cloud_moments(points, mask.bool())
    E = _axes(cov)  # (B, 3, 3)
    P = _signed_permutations(dt, dev)
    if not config.orders:
        P = P[:4]
    # data axes E P  <->  model axes E_m: R = E P E_m^T
    R_list = [E[:, None, None] @ P[None, None] @ E_m[None, :, None].transpose(-1, -2)]  # (B, M, p, 3, 3)
    kinds = [torch.tensor([0] * 4 + [1] * (P.shape[0] - 4), device=dev)]
    # the spread: about each matched principal axis (model frame), both senses, around the 4 principal ones
    base = R_list[0][:, :, :4]  # (B, M, 4, 3, 3)
    spreads = []
    for deg in config.spread_deg:
        for axis in range(3):
            for sense in (1.0, -1.0):
                omega = E_m[:, :, axis] * math.radians(deg) * sense  # (M, 3)
                spreads.append(so3.exp(omega)[None, :, None])  # body-frame rotation (1, M, 1, 3, 3)
    if spreads:
        S = torch.cat([base @ s for s in spreads], 2)  # (B, M, 4 * 6 * n, 3, 3)
        R_list.append(S)
        kinds.append(torch.full((S.shape[2],), 2, device=dev))
    if config.uniform:
        g = torch.Generator().manual_seed(config.seed)
        U = so3.exp(uniform_rotations(config.uniform, g).to(dev, dt))  # (n, 3, 3)
        R_list.append(U[None, None].expand(B, M, -1, 3, 3))
        kinds.append(torch.full((config.uniform,), 3, device=dev))
    R = torch.cat(R_list, 2)  # (B, M, Hr, 3, 3)
    Hr = R.shape[2]
    starts = mode_pose[None, :, None].expand(B, M, Hr, NUM_PARAMS).clone()
    starts[..., PALM_R] = so3.log(R)
    # palm centre: the rotated mixture mean on the centroid, t + R mu_m = c
    starts[..., PALM_T] = c[:, None, None] - (R @ mu_m[None, :, None, :, None]).squeeze(-1)
    kind = torch.cat(kinds).repeat(M)
    modes = mode_idx.repeat_interleave(Hr)
    return model.clamp(starts.reshape(B, M * Hr, NUM_PARAMS)), kind, modes


def mirror_model(model: HandModel) -> HandModel:
    """The other side's hand of ``model`` (its dtype and device); only for the default hand's shape.

    Raises:
        ModelError: the model is not the default hand (give the other side's model to :func:`initialize`).
    """
    if model.urdf != HandShape().to_urdf(model.side):
        raise ModelError(
            "side='auto': the model is not the default hand, so its mirror image is unknown; pass the other "
            "side's model as other=HandModel.from_shape(shape, side=...)"
        )
    other = "left" if model.side == "right" else "right"
    return HandModel(side=other, dtype=model.dtype).to(model.device)


def _subsample(points: torch.Tensor, mask: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """An evenly strided subsample of at most ``n`` valid voxels per frame: ``(B, n, 3)``, ``(B, n)``."""
    B, N, _ = points.shape
    if N <= n:
        return points, mask
    count = mask.sum(1, keepdim=True)  # (B, 1)
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)  # valid voxels first, in order
    j = torch.arange(n, device=points.device)[None]
    pick = (j * count.clamp(min=1) // n).clamp(max=N - 1)  # strided over the valid ones
    idx = order.gather(1, pick)
    sub_mask = j < count
    return points.gather(1, idx[..., None].expand(-1, -1, 3)), sub_mask & mask.gather(1, idx)


def score_hypotheses(
    model: HandModel, points: torch.Tensor, mask: torch.Tensor, starts: torch.Tensor, extra_variance: float
) -> torch.Tensor:
    """Log-likelihood per voxel ``(B, H)`` of each frame's voxels ``points (B, N, 3)``, ``mask (B, N)`` under the
    mixture at each hypothesis ``starts (B, H, 27)``: segments blurred by ``extra_variance`` (m^2), mixing
    weights by volume, the uniform outlier component over the voxels' bounding box. One forward kinematics of
    all hypotheses, no Jacobians: the cheap first look of :func:`initialize`."""
    B, H, _ = starts.shape
    c = (points * mask[..., None]).sum(1) / mask.sum(1).clamp(min=1)[:, None]
    pts = (points - c[:, None]) * mask[..., None]
    pose = starts.clone()
    pose[..., PALM_T] = pose[..., PALM_T] - c[:, None]
    st = model.state(pose.reshape(B * H, NUM_PARAMS), check=False)
    lam, U = segment_shape(model)
    lam = lam + extra_variance
    Q = st.T_world_segment[..., :3, :3] @ U
    P = Q @ torch.diag_embed(1.0 / lam) @ Q.transpose(-1, -2)
    logdet = lam.log().sum(-1).expand(B * H, -1)
    lw = initial_log_weights(model, B * H, True)
    K = lam.shape[0]
    # (B, H * K, 10) coefficients against the frame's (B, N, 10) features: no copy of the voxels per hypothesis
    feats = voxel_features(pts)
    # the coefficient rows of log_gaussians_kn: apply it to the 10 unit features to read them off
    eye = torch.eye(feats.shape[-1], dtype=feats.dtype, device=feats.device).expand(B * H, -1, -1)
    coef = log_gaussians_kn(eye, st.means, P, logdet, lw[:, :K])  # (B*H, K, 10)
    logp = (coef.reshape(B, H * K, -1) @ feats.transpose(1, 2)).reshape(B, H, K, -1)  # (B, H, K, N)
    out = (outlier_log_density(pts, mask)[:, None] + lw[:, K].reshape(B, H))[..., None, None]  # (B, H, 1, 1)
    ll = torch.logsumexp(torch.cat([logp, out.expand(B, H, 1, logp.shape[-1])], 2), 2)  # (B, H, N)
    return (ll * mask[:, None]).sum(-1) / mask.sum(1).clamp(min=1)[:, None]


def _run_side(
    model: HandModel,
    points: torch.Tensor,
    mask: torch.Tensor,
    voxel_size: torch.Tensor,
    config: InitConfig,
    extra: torch.Tensor | None,
    prior: PosePrior | None,
) -> dict:
    B, N, _ = points.shape
    starts, kinds, modes = hypotheses(model, points, mask, config)
    H = starts.shape[1]
    # 1. screening on a subsample of each frame: every hypothesis scored at its start (one E-step), the best
    # ``screen_keep`` run a few coarse ECM iterations
    sp, sm = _subsample(points, mask, config.screen_voxels)
    n_sub = sm.sum(1).clamp(min=1)
    S = sp.shape[1]
    screen = score_hypotheses(model, sp, sm, starts, config.screen_variance)  # (B, H)
    screen = screen.nan_to_num(nan=-math.inf)
    G = min(config.screen_keep, H)
    look = screen.topk(G, dim=1).indices  # (B, G)
    screen_cfg = dataclasses.replace(
        config.final_config(), coarse_to_fine=(), extra_variance=config.screen_variance, outlier_density="box",
        max_iters=config.screen_iters, sparse_fraction=0.0, voxel_size=voxel_size.repeat_interleave(G),
        forearm=False,  # far-off hypotheses: a free forearm term would explain the voxels they miss
    )  # fmt: skip
    spose, _, sinfo = ecm(
        model,
        sp[:, None].expand(B, G, S, 3).reshape(B * G, S, 3),
        sm[:, None].expand(B, G, S).reshape(B * G, S),
        starts.gather(1, look[..., None].expand(-1, -1, NUM_PARAMS)).reshape(B * G, NUM_PARAMS),
        config=screen_cfg,
    )
    moved = (sinfo.loglik.reshape(B, G) / n_sub[:, None]).nan_to_num(nan=-math.inf)
    screen = screen.scatter(1, look, moved)  # the looked-at hypotheses carry their score after the iterations
    starts = starts.clone()
    starts.scatter_(1, look[..., None].expand(-1, -1, NUM_PARAMS), spose.reshape(B, G, NUM_PARAMS))
    L = min(config.keep, H)
    kept = look.gather(1, moved.topk(L, dim=1).indices)  # (B, L)
    chosen = starts.gather(1, kept[..., None].expand(-1, -1, NUM_PARAMS))
    if extra is not None:
        E = extra.shape[1]
        chosen = torch.cat([chosen, model.clamp(extra)], 1)
        kept = torch.cat([kept, torch.arange(H, H + E, device=kept.device).expand(B, E)], 1)
        starts = torch.cat([starts, model.clamp(extra)], 1)
        kinds = torch.cat([kinds, torch.full((E,), 4, device=kinds.device)])
        modes = torch.cat([modes, torch.full((E,), -1, device=modes.device)])
        screen = torch.cat([screen, screen.new_full((B, E), math.inf)], 1)
    L = chosen.shape[1]
    # 2. refining: the coarse-to-fine fit of the kept hypotheses on a larger subsample
    rp, rm = _subsample(points, mask, config.refine_voxels)
    R_ = rp.shape[1]
    refine_cfg = dataclasses.replace(
        config.final_config(), sparse_fraction=0.0, voxel_size=voxel_size.repeat_interleave(L),
        outlier_density="box", max_iters=config.refine_iters, extra_variance=config.final_config().coarse_to_fine[-1],
        coarse_to_fine=config.final_config().coarse_to_fine[:-1], forearm=False,
    )  # fmt: skip
    pose, _, info = ecm(
        model,
        rp[:, None].expand(B, L, R_, 3).reshape(B * L, R_, 3),
        rm[:, None].expand(B, L, R_).reshape(B * L, R_),
        chosen.reshape(B * L, NUM_PARAMS),
        config=refine_cfg,
    )
    score = info.loglik
    if prior is not None and config.prior_weight > 0:
        score = score - config.prior_weight * prior.energy(pose)
    score = score.reshape(B, L)
    pose = pose.reshape(B, L, NUM_PARAMS)
    rows = torch.arange(B, device=points.device)
    F = min(config.finalists, L)
    fin = score.topk(F, dim=1).indices  # (B, F)
    # 3. the final fit of the finalists on all voxels, with the final settings
    base = config.final_config()
    final_cfg = dataclasses.replace(
        base, coarse_to_fine=(), voxel_size=voxel_size.repeat_interleave(F),
        tol=min(base.tol, config.final_tol), step_tol=min(base.step_tol, config.final_step_tol),
    )  # fmt: skip
    fpose, _, info = ecm(
        model,
        points[:, None].expand(B, F, N, 3).reshape(B * F, N, 3),
        mask[:, None].expand(B, F, N).reshape(B * F, N),
        pose.gather(1, fin[..., None].expand(-1, -1, NUM_PARAMS)).reshape(B * F, NUM_PARAMS),
        config=final_cfg,
    )
    fscore = info.loglik
    if prior is not None and config.prior_weight > 0:
        fscore = fscore - config.prior_weight * prior.energy(fpose)
    fscore = fscore.reshape(B, F)
    fpose = fpose.reshape(B, F, NUM_PARAMS)
    # the best-scoring finalist among those not lost (ECMInfo.lost: the voxels do not support the hand), if any
    lost = info.lost.reshape(B, F)
    w = torch.where(lost & (~lost).any(1, keepdim=True), -math.inf, fscore).argmax(1)
    win = fin[rows, w]  # index into the L refined
    flat = rows * F + w
    win_info = ECMInfo(*(select_rows(getattr(info, f.name), flat) for f in dataclasses.fields(ECMInfo)))
    pose = pose.clone()
    pose[rows, win] = fpose[rows, w]
    score = score.clone()
    score[rows, win] = fscore[rows, w]
    return {
        "pose": fpose[rows, w],
        "score": fscore[rows, w],
        "starts": starts,
        "kinds": kinds,
        "modes": modes,
        "screen": screen,
        "kept": kept,
        "refined": pose,
        "refined_scores": score,
        "best": kept[rows, win],
        "ecm": win_info,
    }


@torch.no_grad()
def initialize(
    model: HandModel,
    points: torch.Tensor,
    mask: torch.Tensor,
    config: InitConfig | None = None,
    side: str = "model",
    other: HandModel | None = None,
    extra: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, InitInfo]:
    """Fit frames without a starting pose: a batched multi-start (see the module doc).

    Args:
        model: the hand. points: ``(B, N, 3)`` voxel centres, mask: ``(B, N)`` bool, in the model's dtype and on
            its device.
        config: the hypotheses and stages (:class:`InitConfig`).
        side: ``"model"`` (the model's side) or ``"auto"``: also fit the mirror image (``other``, default
            :func:`mirror_model`) and keep the side that scores higher per frame.
        other: the other side's model for ``side="auto"`` (same dtype and device).
        extra: ``(B, E, 27)`` further starting poses per frame (for example a motion prediction), refined
            without screening; with ``side="auto"`` they are tried with ``model`` only.

    Returns:
        ``poses (B, 27)`` (within the joint limits of the winning side's model), ``scores (B,)`` (the winning
        fits' log-posteriors; 0 for a frame without voxels, whose pose is then meaningless) and an
        :class:`InitInfo`.

    Raises:
        ShapeError, DTypeError, DeviceError: inputs of the wrong shape, dtype or device. ValueError: an unknown
        ``side``. ModelError: ``side="auto"`` with a non-default hand and no ``other``.
    """
    config = config or InitConfig()
    check_tensor(points, "B N 3", "points")
    check_mask(mask, points)
    check_same_device(points, mask, model.lower, names=("points", "mask", "model"))
    check_model_dtype(model, points=points)
    if side not in ("model", "auto"):
        raise ValueError(f"side: expected 'model' or 'auto', got {side!r}")
    B = points.shape[0]
    if extra is not None:
        check_tensor(extra, f"B E {NUM_PARAMS}", "extra")
        if extra.shape[0] != B:
            raise ShapeError(f"extra: expected starts for {B} frames like points, got {extra.shape[0]}")
        check_same_device(extra, model.lower, names=("extra", "model"))
        check_model_dtype(model, extra=extra)
    if points.shape[1] == 0:
        points, mask = points.new_zeros(B, 1, 3), mask.new_zeros(B, 1)
    mask = mask.bool()
    voxel_size = config.final_config().voxel_size
    if voxel_size is None:
        voxel_size = estimate_voxel_size(points, mask)
    voxel_size = torch.as_tensor(voxel_size, dtype=points.dtype, device=points.device).expand(B).clone()
    prior = PosePrior(model) if config.prior_weight > 0 else None
    sides = [(model, extra, prior)]
    if side == "auto":
        if other is None:
            other = mirror_model(model)
        check_same_device(other.lower, model.lower, names=("other", "model"))
        if other.dtype != model.dtype:
            raise ModelError(f"other: expected the model's dtype {model.dtype}, got {other.dtype}")
        sides.append((other, None, PosePrior(other) if config.prior_weight > 0 else None))
    runs = [(m.side, _run_side(m, points, mask, voxel_size, config, x, p)) for m, x, p in sides]
    name, out = runs[0]
    side_scores = {n: r["score"] for n, r in runs}
    labels = [name] * B
    if len(runs) == 2:
        other_name, o = runs[1]
        # the side whose fit is not lost, else the higher score
        a_lost, b_lost = out["ecm"].lost, o["ecm"].lost
        use = torch.where(a_lost == b_lost, o["score"] > out["score"], a_lost)  # (B,)
        labels = [other_name if u else name for u in use.tolist()]
        out = _merge(out, o, use)
    info = InitInfo(
        starts=out["starts"],
        kinds=out["kinds"],
        modes=out["modes"],
        screen_scores=out["screen"],
        kept=out["kept"],
        refined=out["refined"],
        refined_scores=out["refined_scores"],
        best=out["best"],
        side=labels,
        side_scores=side_scores,
        ecm=out["ecm"],
    )
    return out["pose"], out["score"], info


def _merge(a: dict, b: dict, use_b: torch.Tensor) -> dict:
    """Per frame, ``b``'s entries where ``use_b (B,)`` else ``a``'s; per-hypothesis tables of different sizes
    (``a`` may hold extra starts) are padded (``-inf`` scores, index -1)."""

    def pick(x, y, fill):
        if x.shape[1:] != y.shape[1:]:
            pad = list(y.shape)
            pad[1] = x.shape[1] - y.shape[1]
            y = torch.cat([y, y.new_full(pad, fill)], 1)
        u = use_b.reshape(-1, *([1] * (x.dim() - 1)))
        return torch.where(u, y, x)

    out = dict(a)
    out["pose"] = torch.where(use_b[:, None], b["pose"], a["pose"])
    out["score"] = torch.where(use_b, b["score"], a["score"])
    out["best"] = torch.where(use_b, b["best"], a["best"])
    out["starts"] = pick(a["starts"], b["starts"], 0.0)
    out["screen"] = pick(a["screen"], b["screen"], -math.inf)
    out["kept"] = pick(a["kept"], b["kept"], -1)
    out["refined"] = pick(a["refined"], b["refined"], 0.0)
    out["refined_scores"] = pick(a["refined_scores"], b["refined_scores"], -math.inf)
    # the fits' outcomes row by row (a field one side has not, the forearm term's parameters, is left out)
    fields = [(getattr(a["ecm"], f.name), getattr(b["ecm"], f.name)) for f in dataclasses.fields(ECMInfo)]
    out["ecm"] = ECMInfo(*(None if x is None or y is None else pick(x, y, 0) for x, y in fields))
    return out
