"""The state an ECM fit carries between iterations: a stage's constants, its frames' data, the outcomes.

A fit runs in stages (the coarse-to-fine extra variances, then the final one), each to convergence. A stage's
frames are a :class:`Frames` (the per-frame data, compacted with the batch; the stage's constants are
:class:`torchhand.estimate.em.Stage`); the exact loop of :mod:`torchhand.estimate.em` iterates an
:class:`ExactState` (the Levenberg-Marquardt state of :mod:`torchhand.solver` plus the mixing weights), the paper
loop a :class:`StageResult`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from torchhand.estimate.likelihood import background_with_forearm
from torchhand.solver import LMState

__all__ = ["Frames", "StageResult", "ExactState", "select_rows"]


@dataclass
class Frames:
    """The data of a batch of frames, fixed during a stage (centred: see :func:`torchhand.estimate.em.ecm`).

    Attributes:
        features: ``(B, N, 10)`` the voxels' :func:`~torchhand.estimate.mixture.voxel_features`.
        mask: ``(B, N)`` bool, the valid voxels.
        prior_pose: ``(B, 27)`` the frames' starting poses, where the joint prior pulls.
        n_valid: ``(B,)`` the number of valid voxels.
        outlier_log: ``(B,)`` the outlier component's log-density in this stage (None without the component).
    """

    features: torch.Tensor
    mask: torch.Tensor
    prior_pose: torch.Tensor
    n_valid: torch.Tensor
    outlier_log: torch.Tensor | None = None

    def background(self, forearm: torch.Tensor | None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The background's log-density, ``outlier_log`` or with the forearm term's parameters ``forearm (B, 13)``
        per voxel ``(B, N)`` (:func:`~torchhand.estimate.likelihood.background_with_forearm`), and the forearm's
        share of it ``(B, N)`` (None without the term)."""
        if forearm is None:
            return self.outlier_log, None
        return background_with_forearm(self.features[..., 6:9], self.outlier_log, forearm)

    def select(self, keep: torch.Tensor) -> Frames:
        """The frames ``keep`` (indices or a bool mask over the batch)."""
        return Frames(**{f.name: select_rows(getattr(self, f.name), keep) for f in dataclasses.fields(self)})


@dataclass
class StageResult:
    """A stage's outcome per frame: pose ``(B, 27)``, log_weights ``(B, K)``, loglik ``(B,)`` (of the accepted
    pose's E-step), iterations ``(B,)``, converged ``(B,)``, the forearm term's parameters ``(B, 13)`` (None
    without it)."""

    pose: torch.Tensor
    log_weights: torch.Tensor
    loglik: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    forearm: torch.Tensor | None = None


@dataclass
class ExactState:
    """The exact loop's iteration state.

    Attributes:
        lm: the Levenberg-Marquardt state over the poses ``(B, 27)``; its cost is minus the observed-data
            log-posterior (log-likelihood plus joint prior), its cache the exact M-step objective linearised at
            the accepted pose.
        log_weights: ``(B, K)`` the mixing weights that the accepted pose's E-step gives.
        loglik: ``(B,)`` the accepted pose's log-likelihood.
        forearm: ``(B, 13)`` the forearm term's parameters that the accepted pose's E-step gives (None without
            the term; :func:`~torchhand.estimate.likelihood.forearm_update`).
    """

    lm: LMState
    log_weights: torch.Tensor
    loglik: torch.Tensor
    forearm: torch.Tensor | None = None

    def select(self, keep: torch.Tensor) -> ExactState:
        """The state of the frames ``keep``."""
        forearm = select_rows(self.forearm, keep)
        return ExactState(self.lm.select(keep), self.log_weights[keep], self.loglik[keep], forearm)


def select_rows(t: torch.Tensor | None, keep: torch.Tensor) -> torch.Tensor | None:
    """``t[keep]`` (rows of the batch: indices or a bool mask), None for None."""
    return None if t is None else t[keep]
