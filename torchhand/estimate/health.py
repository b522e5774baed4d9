"""Failure detection for the tracker: a per-frame health score and the decision that a frame is lost.

A frame's fit is judged from one E-step of the fitted pose under a fixed reference mixture (:func:`fit_terms`:
mixing weights by volume, segments slightly blurred, the outlier component uniform over the voxels' bounding
box; the fit's own log-likelihood is no good sign, its outlier density may be the data's own and its weights
adapt), by three signs, each against the sequence's running level (an exponential moving average over the
frames judged healthy, so that the kind of data sets the level: filled solids, visual hulls, clutter):

* the *deficit* of the log-likelihood per voxel, ``level - loglik / n`` (nats per voxel), against
  ``max_deficit``;
* the *outlier share* (the outlier component's share of the voxels: those no segment explains), its excess
  over the level against ``max_outlier``;
* the segments *without support* (their share of the voxels below ``support_fraction`` of their volume
  share), the excess of their count over the level against ``max_unsupported``.

The health score is ``1 - max(0, deficit / max_deficit, excess outliers / max_outlier, excess unsupported /
max_unsupported)``: 1 for a frame at the sequence's level, 0 at the first threshold reached; a frame is *lost*
when its score is below 0. Frames not fitted (empty or sparse), and the first fitted frame of a sequence (no
level yet), have score 1 and are not lost; frames not fitted and lost frames leave the level unchanged.

Measured on the 50-frame wave (3 mm filled solids, float32): clean frames stay within 0.01 nats per voxel of
their level, outlier share below 0.02, no segment unsupported; fits 5 to 12 cm off after a jump of the hand
score 0.45 to 1.3 nats per voxel lower, with outlier shares of 0.07 to 0.18 and 2 to 11 segments unsupported.

Everything is batched over sequences ``(S,)`` and stays on the tensors' device (no host sync).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchhand.estimate.likelihood import initial_log_weights, segment_precisions
from torchhand.estimate.mixture import e_step_kn, outlier_log_density, voxel_features
from torchhand.hand.model import HandModel
from torchhand.layout import NUM_PARAMS, PALM_T

__all__ = ["HealthConfig", "FrameHealth", "HealthMonitor", "fit_terms", "frame_health"]


@dataclass
class HealthConfig:
    """Thresholds of the health score (see the module doc).

    Attributes:
        max_deficit: nats per voxel below the running level at which a frame is lost.
        max_outlier: outlier share above its running level at which a frame is lost.
        max_unsupported: segments without support, above their running level, at which a frame is lost.
        support_fraction: a segment is without support when its share of the voxels is below this fraction
            of its volume share.
        window: frames of the running level's moving average (its weight ``1 / window``; the first healthy
            frames are averaged plainly until there are ``window`` of them).
        extra_variance: the blur (m^2) of the reference mixture of :func:`fit_terms`.
    """

    max_deficit: float = 0.25
    max_outlier: float = 0.05
    max_unsupported: float = 2.5
    support_fraction: float = 0.3
    window: int = 10
    extra_variance: float = 2.5e-5

    def __post_init__(self):
        for name in ("max_deficit", "max_outlier", "max_unsupported", "support_fraction", "extra_variance"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"HealthConfig.{name}: expected a positive number, got {v!r}")
        for name in ("window",):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"HealthConfig.{name}: expected an integer >= 1, got {v!r}")


@dataclass
class FrameHealth:
    """One frame's health, per sequence ``(S,)``.

    Attributes:
        loglik_per_voxel: the reference log-likelihood per voxel (0 for a frame not fitted).
        deficit: the running level minus it (0 while there is no level yet, and for a frame not fitted).
        outlier_share: the reference outlier component's share of the voxels (0 for a frame not fitted).
        unsupported: long, the segments without support.
        score: the health score (1 for a frame not judged). lost: bool, ``score < 0``.
    """

    loglik_per_voxel: torch.Tensor
    deficit: torch.Tensor
    outlier_share: torch.Tensor
    unsupported: torch.Tensor
    score: torch.Tensor
    lost: torch.Tensor


def fit_terms(
    model: HandModel, points: torch.Tensor, mask: torch.Tensor, pose: torch.Tensor, extra_variance: float = 2.5e-5
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The terms the health score is made of, from one E-step of the fitted ``pose (S, 27)`` on its frame's
    voxels ``points (S, N, 3)``, ``mask (S, N)``, with a fixed reference mixture (mixing weights by volume, the
    segments blurred by ``extra_variance``, the outlier component uniform over the voxels' bounding box): unlike
    the fit's own log-likelihood (whose outlier density may be the data's own, and whose weights adapt), these
    drop when the hand is lost.

    Returns:
        ``loglik_per_voxel (S,)``, ``outlier_share (S,)`` (the outlier component's share of the voxels) and
        ``support (S, 16)`` (each segment's share of the voxels over its volume share: about 1 when the hand
        is where the voxels are).
    """
    S = points.shape[0]
    mask = mask.bool()
    n = mask.sum(1).clamp(min=1)
    c = (points * mask[..., None]).sum(1) / n[:, None]
    pts = (points - c[:, None]) * mask[..., None]
    p = pose.clone()
    p[:, PALM_T] = p[:, PALM_T] - c
    st = model.state(p.reshape(S, NUM_PARAMS), check=False)
    P, logdet = segment_precisions(model, st.T_world_segment[..., :3, :3], extra_variance)
    lw = initial_log_weights(model, S, True)
    resp, resp_out, ll = e_step_kn(voxel_features(pts), mask, st.means, P, logdet, lw, outlier_log_density(pts, mask))
    nf = n.to(points.dtype)
    share = model.segment_volumes / model.segment_volumes.sum()
    support = resp.sum(-1) / nf[:, None] / share
    return ll / nf, resp_out.sum(-1) / nf, support


def frame_health(
    model: HandModel,
    points: torch.Tensor,
    mask: torch.Tensor,
    pose: torch.Tensor,
    fitted: torch.Tensor,
    level: torch.Tensor,
    has_level: torch.Tensor,
    config: HealthConfig | None = None,
) -> FrameHealth:
    """The health of the fits ``pose (S, 27)`` of one frame per sequence (see the module doc).

    Args:
        points: ``(S, N, 3)``, mask: ``(S, N)``: the frame's voxels. fitted: ``(S,)`` bool, the frame was fitted
            (not empty or sparse). level: ``(S, 3)`` the running levels of the log-likelihood per voxel, the
            outlier share and the unsupported segments; has_level: ``(S,)`` bool, whether there are levels yet.
    """
    config = config or HealthConfig()
    llv, outlier, support = fit_terms(model, points, mask, pose, config.extra_variance)
    zero = torch.zeros_like(llv)
    unsupported = torch.where(fitted, (support < config.support_fraction).sum(-1), 0)
    llv, outlier = torch.where(fitted, llv, zero), torch.where(fitted, outlier, zero)
    judged = fitted & has_level
    deficit = torch.where(judged, level[:, 0] - llv, zero)
    excess_out = torch.where(judged, outlier - level[:, 1], zero)
    excess_uns = torch.where(judged, unsupported.to(llv.dtype) - level[:, 2], zero)
    badness = torch.stack(
        [
            deficit / config.max_deficit,
            excess_out / config.max_outlier,
            excess_uns / config.max_unsupported,
        ]
    ).amax(0)
    score = torch.where(judged, 1.0 - badness.clamp(min=0), torch.ones_like(badness))
    return FrameHealth(llv, deficit, outlier, unsupported, score, score < 0)


class HealthMonitor:
    """The running level of S sequences and the health of each new frame (see the module doc).

    ``monitor.check(...)`` gives a frame's :class:`FrameHealth`; ``monitor.update(health, healthy)`` folds the
    frames judged healthy into the level.
    """

    def __init__(self, model: HandModel, S: int, config: HealthConfig | None = None):
        self.model = model
        self.config = config or HealthConfig()
        self.level = torch.zeros(S, 3, dtype=model.dtype, device=model.device)
        self.count = torch.zeros(S, dtype=model.dtype, device=model.device)

    def check(self, points: torch.Tensor, mask: torch.Tensor, pose: torch.Tensor, fitted: torch.Tensor):
        """:func:`frame_health` of one frame's fits ``pose (S, 27)`` against the current level."""
        c = self.config
        return frame_health(self.model, points, mask, pose, fitted, self.level, self.count > 0, c)

    def update(self, health: FrameHealth, healthy: torch.Tensor) -> None:
        """Fold ``health.loglik_per_voxel`` of the sequences ``healthy (S,)`` into the level."""
        n = self.count + healthy.to(self.count.dtype)
        rate = 1.0 / n.clamp(min=1, max=self.config.window)
        terms = torch.stack([health.loglik_per_voxel, health.outlier_share, health.unsupported.to(n.dtype)], -1)
        new = self.level + rate[:, None] * (terms - self.level)
        self.level = torch.where(healthy[:, None], new, self.level)
        self.count = n
