"""Benchmark inputs shared by the suites: seeded random hand frames with voxels and perturbed starting poses.

Shapes: ``B`` frames, ``N`` voxels (padded), ``D = 27`` pose parameters, ``J = 21`` keypoints.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from torchhand import so3
from torchhand.eval.metrics import mean_keypoint_error
from torchhand.hand.model import HandModel
from torchhand.layout import JOINTS, NUM_JOINTS, PALM_R, PALM_T
from torchhand.observe.voxels import fill_cylinders

__all__ = ["Perturbation", "Frames", "RandomFrames", "benchmark_frames", "keypoint_error_mm"]


@dataclass
class Perturbation:
    """How far the starting poses are from the truth (seeded, per frame).

    Attributes:
        joints: every joint angle moves by ``+-joints`` rad (random sign), then is clamped into its limits.
        translation: std of the palm translation offset (m, per axis).
        rotation: std of the palm rotation offset (rad, per axis, a local increment).
    """

    joints: float = 0.1
    translation: float = 0.003
    rotation: float = 0.05


@dataclass
class Frames:
    """Benchmark frames: true and starting poses ``(B, 27)``, voxels ``points (B, N, 3)``, ``mask (B, N)``."""

    truth: torch.Tensor
    init: torch.Tensor
    points: torch.Tensor
    mask: torch.Tensor
    voxel_size: float

    @property
    def batch(self) -> int:
        return self.truth.shape[0]


def benchmark_frames(
    model: HandModel,
    batch: int,
    voxel_size: float,
    seed: int = 0,
    perturbation: Perturbation | None = None,
    margin: float = 0.1,
    palm_translation: float = 0.02,
    palm_rotation: float = 0.5,
) -> Frames:
    """``batch`` random in-limit hand poses, their filled-cylinder voxels and perturbed starting poses.

    Poses and perturbations come from a CPU generator seeded with ``seed`` (the poses do not depend on
    ``voxel_size``) and are moved to the model's device, where the voxels are filled.
    """
    p = perturbation or Perturbation()
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    truth = model.random_pose(batch, generator=g, margin=margin).cpu().to(f64)
    noise = torch.randn(batch, 4, 3, generator=g, dtype=f64)  # palm placement (t, r), then their offsets
    signs = torch.randint(0, 2, (batch, NUM_JOINTS), generator=g).to(f64) * 2 - 1
    truth[:, PALM_T] = noise[:, 0] * palm_translation
    truth[:, PALM_R] = noise[:, 1] * palm_rotation
    init = truth.clone()
    init[:, PALM_T] += noise[:, 2] * p.translation
    init[:, PALM_R] = so3.compose_local(truth[:, PALM_R], noise[:, 3] * p.rotation)
    init[:, JOINTS] += signs * p.joints
    truth = truth.to(model.device, model.dtype)
    init = model.clamp(init.to(model.device, model.dtype))
    start, end, radius, segment = model.cylinders(truth)
    points, mask, _ = fill_cylinders(start, end, radius, segment, voxel_size)
    return Frames(truth, init, points, mask, voxel_size)


@dataclass
class RandomFrames:
    """The settings of :func:`benchmark_frames` (seed, start perturbation, joint-limit margin in rad, palm
    placement std in m and rad), held by the suites that fit random frames."""

    seed: int = 0
    perturbation: Perturbation = field(default_factory=Perturbation)
    margin: float = 0.1
    palm_translation: float = 0.02
    palm_rotation: float = 0.5

    def make(self, model: HandModel, batch: int, voxel_size: float) -> Frames:
        """:func:`benchmark_frames` with these settings."""
        return benchmark_frames(
            model, batch, voxel_size, self.seed, self.perturbation, self.margin, self.palm_translation,
            self.palm_rotation,
        )  # fmt: skip


def keypoint_error_mm(model: HandModel, pose: torch.Tensor, truth_keypoints: torch.Tensor) -> torch.Tensor:
    """Mean keypoint error per frame ``(B,)`` in millimetres of poses ``(B, 27)`` against ``(B, 21, 3)``."""
    return mean_keypoint_error(model.keypoints(pose), truth_keypoints) * 1e3
