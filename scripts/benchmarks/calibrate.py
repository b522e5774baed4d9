"""Suite ``calibrate``: hand-shape calibration (:func:`torchhand.estimate.calibrate.calibrate_shape`) on scaled hands.

Workload (issue 13): ``hands`` hands, each the default hand with every segment length and radius scaled by its own
factor, uniform in ``[1 - spread, 1 + spread]`` (CPU generator seeded with ``seed + i``); a random motion of
``motion_frames`` frames (:func:`~torchhand.hand.motions.random_motion`) as filled-solid voxels
(:func:`~torchhand.observe.simulate.simulate_voxels`, ``voxel_size``); calibration from the default hand on
``frames`` of them with the true poses given (``start="true"``; ``"tracked"``: from the poses of tracking with
the default hand), fitted to ``data_term`` (default: the occupancy). Per hand: the lengths' and radii's mean and
worst absolute errors (mm) after calibration and of the default hand, and the mean keypoint error of tracking all
frames (frame 0 from its true pose) with the true, the calibrated and the default hand, with the ratio
calibrated / true.

Targets (issue 13, reported, not asserted): lengths within 2 mm, radii within 1 mm (worst over the hand's 15
each), tracking with the calibrated hand within 1.2x of tracking with the true hand.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import ClassVar

import torch

from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import check_device, print_table, print_targets
from torchhand.errors import TorchhandError
from torchhand.estimate.calibrate import DATA_TERMS, CalibrationConfig, calibrate_shape
from torchhand.estimate.tracker import track
from torchhand.hand.model import HandModel
from torchhand.hand.motions import random_motion
from torchhand.hand.shape import HandShape
from torchhand.observe.simulate import SimulationConfig, simulate_voxels

__all__ = ["CalibrateBenchConfig", "run", "show", "scaled_hand", "SUITE"]

TARGET_LENGTH_MM = 2.0
TARGET_RADIUS_MM = 1.0
TARGET_TRACKING_RATIO = 1.2


@dataclass
class CalibrateBenchConfig(SuiteConfig):
    """Settings of the ``calibrate`` suite: ``hands`` scaled hands (seeds ``seed + i``), scale ``spread``,
    ``motion_frames`` frames each at ``voxel_size``, calibration on ``frames`` of them from ``start`` poses
    (``"true"``: the true poses, the issue's setting; ``"tracked"``: those of tracking the sequence with the
    default hand, what ``torchhand calibrate`` starts from) fitted to ``data_term``
    with ``rounds`` and ``shape_iters`` (the mixture rounds) and ``occupancy_iters`` (the occupancy stage)
    (:class:`~torchhand.estimate.calibrate.CalibrationConfig`)."""

    hands: int = 3
    seed: int = 1
    spread: float = 0.15
    motion_frames: int = 40
    frames: int = 10
    voxel_size: float = 0.003
    data_term: str = "occupancy"
    start: str = "true"
    rounds: int = 2
    shape_iters: int = 100
    occupancy_iters: int = 300
    QUICK: ClassVar[dict] = {"hands": 1, "motion_frames": 20}

    def __post_init__(self) -> None:
        check_positive(self, ints=("hands", "motion_frames", "frames", "rounds", "shape_iters", "occupancy_iters"),
                       floats=("voxel_size",))  # fmt: skip
        if self.start not in ("true", "tracked"):
            raise TorchhandError(f"start: expected 'true' or 'tracked', got {self.start!r}")
        if self.data_term not in DATA_TERMS:
            raise TorchhandError(
                f"CalibrateBenchConfig.data_term: expected one of {DATA_TERMS}, got {self.data_term!r}"
            )


def scaled_hand(seed: int, spread: float = 0.15) -> HandShape:
    """The default hand with each segment length and radius scaled by its own factor in ``[1 - spread, 1 +
    spread]`` (a seeded CPU generator)."""
    g = torch.Generator().manual_seed(seed)
    v = HandShape().to_vector()
    v[:30] = v[:30] * (1 - spread + 2 * spread * torch.rand(30, generator=g, dtype=torch.float64))
    return HandShape.from_vector(v, name=f"scaled_{seed}")


def _track(shape: HandShape, points, mask, poses, truth_kp, dev) -> tuple[float, torch.Tensor]:
    """The mean keypoint error (mm) of tracking every frame with ``shape`` (frame 0 from its true pose), and the
    tracked poses ``(T, 27)``."""
    model = HandModel.from_shape(shape).to(dev)
    res = track(model, points[None], mask[None], init_pose=poses[:1])
    return float((res.keypoints[0] - truth_kp).norm(dim=-1).mean()) * 1e3, res.pose[0]


def run(config: CalibrateBenchConfig) -> dict:
    """One row per hand: calibration errors, tracking errors, time; the targets over all hands."""
    dev = check_device(config.device)
    rows = []
    for i in range(config.hands):
        true = scaled_hand(config.seed + i, config.spread)
        mt = HandModel.from_shape(true).to(dev)
        poses = random_motion(mt, config.motion_frames, seed=config.seed + i).to(dev)
        points, mask, _ = simulate_voxels(mt, poses, SimulationConfig(voxel_size=config.voxel_size))
        cfg = CalibrationConfig(frames=config.frames, data_term=config.data_term, rounds=config.rounds,
                                shape_iters=config.shape_iters, occupancy_iters=config.occupancy_iters)  # fmt: skip
        with torch.no_grad():
            truth_kp = mt.keypoints(poses)
        e_def, tracked = _track(HandShape(), points, mask, poses, truth_kp, dev)
        t0 = time.perf_counter()
        start = poses if config.start == "true" else tracked
        shape, info = calibrate_shape(HandModel().to(dev), points, mask, poses=start, config=cfg)
        seconds = time.perf_counter() - t0
        ref = true.to_vector()
        err = (shape.to_vector() - ref).abs() * 1e3
        err0 = (HandShape().to_vector() - ref).abs() * 1e3
        e_true, _ = _track(true, points, mask, poses, truth_kp, dev)
        e_cal, _ = _track(shape, points, mask, poses, truth_kp, dev)
        rows.append({
            "hand": true.name, "frames": len(info.frames), "calibrate_s": seconds,
            "length_mean_mm": err[:15].mean().item(), "length_max_mm": err[:15].max().item(),
            "radius_mean_mm": err[15:30].mean().item(), "radius_max_mm": err[15:30].max().item(),
            "default_length_max_mm": err0[:15].max().item(), "default_radius_max_mm": err0[15:30].max().item(),
            "track_true_mm": e_true, "track_calibrated_mm": e_cal, "track_default_mm": e_def,
            "track_ratio": e_cal / e_true,
        })  # fmt: skip
    targets = {
        f"length_max_mm<{TARGET_LENGTH_MM:g}": all(r["length_max_mm"] < TARGET_LENGTH_MM for r in rows),
        f"radius_max_mm<{TARGET_RADIUS_MM:g}": all(r["radius_max_mm"] < TARGET_RADIUS_MM for r in rows),
        f"track_ratio<{TARGET_TRACKING_RATIO:g}": all(r["track_ratio"] < TARGET_TRACKING_RATIO for r in rows),
    }
    return {"rows": rows, "targets": targets, "start": config.start, "data_term": config.data_term}


def show(result: dict) -> None:
    cols = ["hand", "frames", "calibrate_s", "length_mean_mm", "length_max_mm", "default_length_max_mm",
            "radius_mean_mm", "radius_max_mm", "default_radius_max_mm", "track_true_mm", "track_calibrated_mm",
            "track_default_mm", "track_ratio"]  # fmt: skip
    start = result.get("start", "true")
    given = "true poses given" if start == "true" else "from the poses tracked with the default hand"
    print_table(result["rows"], cols, title=f"\nshape calibration of scaled hands ({given})")
    print_targets(result["targets"], "targets (issue 13)")


SUITE = Suite("calibrate", "hand-shape calibration of randomly scaled hands: shape errors, tracking with it",
              CalibrateBenchConfig, run, show)  # fmt: skip
