"""Suite ``mismatch``: tracking data that is not the model (issue 13): a realistic hand, a fast fist on a hull.

Two workloads, each seen by ``cameras`` cameras (:func:`~torchhand.observe.cameras.default_rig` at
``resolution`` px, 0.45 m), as filled-solid voxels and as a visual hull (``voxel_size``):

- ``fist``: the default (cylinder) hand closing into a fist in ``fist_closing`` frames, then holding it,
  ``fist_frames`` in all (:func:`~torchhand.hand.motions.fist_closing`);
- ``realistic``: the realistic test hand (:mod:`torchhand.observe.realistic`: tapered capsules, a fleshy
  rounded palm, smooth blends) on the skeleton of a scaled hand (:func:`~benchmarks.calibrate.scaled_hand`,
  seed ``hand_seed``: every length and radius scaled by its own factor in ``1 +- spread``) doing the paper's wave
  of ``wave_frames`` frames. Its keypoints are that skeleton's.

Per data set, the fits (mean / worst keypoint error over the frames, mm; EM iterations and seconds per frame):

- ``optimum``: each frame fitted alone from its true pose and run to convergence (``tol`` and ``step_tol`` 1e-4,
  200 iterations): the per-frame optimum the tracker is measured against; ``optimum@default``: the same at the
  default tolerances, which stop a few iterations from the true pose (the "per-frame optimum" of the issue's
  report, optimistic by up to 2 mm on the realistic hand);
- ``today``: :func:`~torchhand.estimate.tracker.track` with the default ``ECMConfig()``, frame 0 from its true pose;
- ``low-lag``: with ``ECMConfig.low_lag()`` (EM stops on the pose step alone);
- ``restarts``: with ``digit_restarts=True`` (each frame also fitted with each digit reset to rest);
- ``hull-aware`` (hulls only): with the cameras' centres (:mod:`torchhand.estimate.hull`), ``hull-aware +
  low-lag`` and ``hull-aware + low-lag + restarts``;
- on the realistic hand, each with the default hand (``default``), the hand calibrated from the sequence
  (``calibrated``: tracked with the default hand, then :func:`~torchhand.estimate.calibrate.calibrate_shape` on
  10 of the tracked frames, as ``torchhand track --calibrate`` does) and the true skeleton's hand (``true``).

Targets (issue 13, reported, not asserted): the realistic hand tracked with the calibrated shape <= 4 mm mean
(the best tracker), that tracker within 0.5 mm of the per-frame optimum of the same hand, the fist on the hull
<= 4 mm mean (the best tracker) and on filled solids no worse than today's tracker.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import ClassVar

import torch

from benchmarks.calibrate import scaled_hand
from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import check_device, print_table, print_targets
from torchhand.estimate.calibrate import CalibrationConfig, track_and_calibrate
from torchhand.estimate.em import ECMConfig, ecm
from torchhand.estimate.track_config import TrackConfig
from torchhand.estimate.tracker import track
from torchhand.hand.model import HandModel
from torchhand.hand.motions import fist_closing, wave
from torchhand.hand.shape import HandShape
from torchhand.layout import PALM_T
from torchhand.observe import realistic
from torchhand.observe.cameras import default_rig
from torchhand.observe.simulate import SimulationConfig, render_sequence, simulate_voxels, visual_hull

__all__ = ["MismatchBenchConfig", "run", "show", "SUITE", "converged_config"]

TARGET_REALISTIC_MM = 4.0
TARGET_LAG_MM = 0.5
TARGET_FIST_MM = 4.0


def converged_config(**overrides) -> ECMConfig:
    """The per-frame optimum's settings: ``tol = step_tol = 1e-4``, 200 iterations."""
    return ECMConfig(**{"tol": 1e-4, "step_tol": 1e-4, "max_iters": 200, **overrides})


@dataclass
class MismatchBenchConfig(SuiteConfig):
    """Settings of the ``mismatch`` suite (see the module); ``occupancy_iters`` of the calibrations
    (:class:`~torchhand.estimate.calibrate.CalibrationConfig`)."""

    cameras: tuple[int, ...] = (6, 8)
    resolution: int = 256
    voxel_size: float = 0.003
    fist_frames: int = 12
    fist_closing: int = 8
    wave_frames: int = 30
    hand_seed: int = 1
    spread: float = 0.15
    calibration_frames: int = 10
    occupancy_iters: int = 300
    QUICK: ClassVar[dict] = {"cameras": (8,), "resolution": 96, "fist_frames": 3, "fist_closing": 3,
                             "wave_frames": 5, "calibration_frames": 3, "voxel_size": 0.006,
                             "occupancy_iters": 5}  # fmt: skip

    def __post_init__(self) -> None:
        check_positive(self, ints=("cameras", "resolution", "fist_frames", "fist_closing", "wave_frames",
                                   "calibration_frames", "occupancy_iters"), floats=("voxel_size",))  # fmt: skip
        if self.fist_closing > self.fist_frames:
            raise ValueError(f"fist_closing: expected at most fist_frames={self.fist_frames}, got {self.fist_closing}")
        if self.wave_frames < 5:
            raise ValueError(f"wave_frames: expected at least 5 (the wave's five digits), got {self.wave_frames}")


def _error_mm(model: HandModel, keypoints: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    return (keypoints - truth).norm(dim=-1).mean(-1) * 1e3  # (T,)


def _row(data: str, fit: str, hand: str, err: torch.Tensor, iterations: torch.Tensor, seconds: float) -> dict:
    T = err.numel()
    return {"data": data, "fit": fit, "hand": hand, "mean_mm": float(err.mean()), "max_mm": float(err.max()),
            "iters_per_frame": float(iterations.float().mean()), "s_per_frame": seconds / T}  # fmt: skip


def _fits(data: str, hand: str, model: HandModel, truth_model: HandModel, poses, points, mask, centers) -> list[dict]:
    """The optimum and tracker rows of one data set fitted with ``model`` (``centers``: the hull's cameras)."""
    kp = truth_model.keypoints(poses)
    rows = []
    # the per-frame optimum starts from the true joint angles posed on the fitted hand's skeleton
    for name, cfg in (("optimum", converged_config()), ("optimum@default", ECMConfig())):
        t0 = time.perf_counter()
        fit, _, info = ecm(model, points, mask, poses, config=cfg)
        rows.append(_row(data, name, hand, _error_mm(model, model.keypoints(fit), kp), info.iterations,
                         time.perf_counter() - t0))  # fmt: skip
    low = ECMConfig.low_lag()
    variants = [
        ("today", TrackConfig()),
        ("low-lag", TrackConfig(ecm=low)),
        ("restarts", TrackConfig(digit_restarts=True)),
    ]
    if centers is not None:
        variants += [
            ("hull-aware", TrackConfig(hull_aware=True)),
            ("hull-aware + low-lag", TrackConfig(ecm=low, hull_aware=True)),
            ("hull-aware + low-lag + restarts", TrackConfig(ecm=low, hull_aware=True, digit_restarts=True)),
        ]
    for name, cfg in variants:
        t0 = time.perf_counter()
        hull = {"camera_centers": centers} if cfg.hull_aware else {}
        res = track(model, points[None], mask[None], init_pose=poses[:1], config=cfg, **hull)
        rows.append(_row(data, name, hand, _error_mm(model, res.keypoints[0], kp), res.iterations[0],
                         time.perf_counter() - t0))  # fmt: skip
    return rows


def _hull(silhouettes, cams, dtype, voxel_size):
    points, mask, _ = visual_hull(silhouettes, cams.to(dtype=dtype), voxel_size)
    return points, mask


def _calibrated(model: HandModel, points, mask, poses, frames: int, centers, iters: int) -> tuple[HandModel, float]:
    """Track with ``model``, calibrate on ``frames`` tracked frames (as ``track --calibrate``); the calibrated
    hand's model and the calibration's seconds."""
    t0 = time.perf_counter()
    shape, _ = track_and_calibrate(
        model, points[None], mask[None], poses[:1], config=TrackConfig(hull_aware=centers is not None),
        camera_centers=centers, calibration=CalibrationConfig(frames=frames, occupancy_iters=iters),
    )  # fmt: skip
    return HandModel.from_shape(shape).to(model.device), time.perf_counter() - t0


def run(config: MismatchBenchConfig) -> dict:
    """The rows of every data set and fit; the targets over them."""
    dev = check_device(config.device)
    rows: list[dict] = []
    calibration = []
    model = HandModel().to(dev)
    fist = fist_closing(model, config.fist_frames, config.fist_closing)
    true_shape = scaled_hand(config.hand_seed, config.spread)
    true_model = HandModel.from_shape(true_shape).to(dev)
    waving = wave(true_model, config.wave_frames)
    vs = config.voxel_size
    solid_points, solid_mask, _ = simulate_voxels(model, fist, SimulationConfig(voxel_size=vs))
    rows += _fits("fist solid", "default", model, model, fist, solid_points, solid_mask, None)
    r_points, r_mask, _ = realistic.realistic_voxels(true_model, waving, vs)
    for hand, m in (("default", model), ("true", true_model)):
        rows += _fits("realistic solid", hand, m, true_model, waving, r_points, r_mask, None)
    cal_model, seconds = _calibrated(
        model, r_points, r_mask, waving, config.calibration_frames, None, config.occupancy_iters
    )
    calibration.append({"data": "realistic solid", "seconds": seconds})
    rows += _fits("realistic solid", "calibrated", cal_model, true_model, waving, r_points, r_mask, None)
    for C in config.cameras:
        cams = default_rig(C, 0.45, config.resolution, center=fist[:, PALM_T].mean(0).double().cpu(), device=dev)
        points, mask = _hull(render_sequence(model, fist, cams), cams, fist.dtype, vs)
        centers = cams.centers().to(fist.dtype)
        rows += _fits(f"fist hull {C} cams", "default", model, model, fist, points, mask, centers)
        cams = default_rig(C, 0.45, config.resolution, center=waving[:, PALM_T].mean(0).double().cpu(), device=dev)
        points, mask = _hull(realistic.render_realistic(true_model, waving, cams), cams, waving.dtype, vs)
        centers = cams.centers().to(waving.dtype)
        data = f"realistic hull {C} cams"
        for hand, m in (("default", model), ("true", true_model)):
            rows += _fits(data, hand, m, true_model, waving, points, mask, centers)
        cal_model, seconds = _calibrated(
            model, points, mask, waving, config.calibration_frames, centers, config.occupancy_iters
        )
        calibration.append({"data": data, "seconds": seconds})
        rows += _fits(data, "calibrated", cal_model, true_model, waving, points, mask, centers)
    return {"rows": rows, "calibration": calibration, "true_hand": true_shape.to_dict(),
            "targets": _targets(rows)}  # fmt: skip


def _best_tracker(rows: list[dict], data: str, hand: str) -> dict:
    trackers = [r for r in rows if r["data"] == data and r["hand"] == hand and not r["fit"].startswith("optimum")]
    return min(trackers, key=lambda r: r["mean_mm"])


def _get(rows: list[dict], data: str, hand: str, fit: str) -> dict:
    return next(r for r in rows if r["data"] == data and r["hand"] == hand and r["fit"] == fit)


def _targets(rows: list[dict]) -> dict[str, bool]:
    out = {}
    realistic_sets = sorted({r["data"] for r in rows if r["data"].startswith("realistic")})
    for data in realistic_sets:
        best = _best_tracker(rows, data, "calibrated")
        out[f"{data}: calibrated, {best['fit']} <= {TARGET_REALISTIC_MM:g} mm"] = best["mean_mm"] <= TARGET_REALISTIC_MM
        optimum = _get(rows, data, "calibrated", "optimum")["mean_mm"]
        out[f"{data}: calibrated, {best['fit']} within {TARGET_LAG_MM:g} mm of the optimum"] = (
            best["mean_mm"] - optimum <= TARGET_LAG_MM
        )
    for data in sorted({r["data"] for r in rows if r["data"].startswith("fist hull")}):
        best = _best_tracker(rows, data, "default")
        out[f"{data}: {best['fit']} <= {TARGET_FIST_MM:g} mm"] = best["mean_mm"] <= TARGET_FIST_MM
    today = _get(rows, "fist solid", "default", "today")["mean_mm"]
    low = _get(rows, "fist solid", "default", "low-lag")["mean_mm"]
    out["fist solid: low-lag no worse than today"] = low <= today
    return out


def show(result: dict) -> None:
    cols = ["data", "hand", "fit", "mean_mm", "max_mm", "iters_per_frame", "s_per_frame"]
    print_table(result["rows"], cols, title="\ntracking data that is not the model (keypoint error, mm)")
    print_table(result["calibration"], ["data", "seconds"], title="\ncalibrations (track + calibrate_shape)")
    true = HandShape.from_dict(result["true_hand"])
    print(f"realistic hand: {true.name}, hand length {true.hand_length * 1e3:.1f} mm")
    print_targets(result["targets"], "targets (issue 13)")


SUITE = Suite("mismatch", "a realistic hand and a fast fist on visual hulls: optimum, today's and the new trackers",
              MismatchBenchConfig, run, show)  # fmt: skip
