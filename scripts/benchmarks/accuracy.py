"""Suite ``accuracy``: the estimator's accuracy on the paper's wave and its convergence basin, both M-steps.

Every row is measured for both M-steps in the one run. Tracking starts each frame from a constant-velocity
prediction for ``exact`` (the tracker's default) and from the previous estimate for ``paper`` (the paper's
protocol; :func:`benchmarks.ecm.track_with_protocol`), frame 0 from the true pose. Keypoint error = mean
Euclidean distance over the 21 keypoints (:func:`torchhand.eval.metrics.mean_keypoint_error`); joint-angle error
over the 21 joint angles. Times are single synchronised runs (:func:`benchmarks.timing.timed_once`): they
are context, the ``ecm`` suite measures speed.

Sections:

1. ``wave_cylinders``: the wave (:func:`torchhand.hand.motions.wave`, first ``frames`` of 50) as filled-cylinder
   voxels at ``voxel_size``; also the static drift (mean angle error of the digits that do not move).
2. ``wave_hull``: silhouettes from ``hull_cameras`` cameras, carved into a conservative visual hull (one pixel of
   dilation), with the hull's IoU against the filled volume and the fraction of it the hull contains.
3. ``wave_outliers_wrist``: 10% clutter voxels and a wrist blob, with and without the outlier component.
4. ``basin``: single frames of ``basin_trials`` random poses, starts perturbed at each of ``basin_scales``
   (scale 1: joints up to 20 deg, palm rotation up to 30 deg, translation up to 2 cm),
   ``ECMConfig(coarse_to_fine=WIDE_BASIN)``; success = final error <= ``success_mm``. With ``out_dir``, the
   success curves are drawn to ``bench_<device>_basin.png``.

Targets (reported, not asserted; ``exact``): wave mean <= 2 mm, worst frame <= 5 mm, joint angles <= 3 deg,
static drift <= 1 deg; 8-camera hull mean <= 5 mm; outliers and wrist <= 4 mm; basin success >= 90% at scale 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch

from benchmarks.ecm import METHODS, track_with_protocol
from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import check_device, print_table, print_targets, timed_once
from benchmarks.workloads import keypoint_error_mm
from torchhand.errors import TorchhandError
from torchhand.estimate.em import WIDE_BASIN, ECMConfig, ecm
from torchhand.eval.metrics import joint_angle_errors
from torchhand.hand import motions
from torchhand.hand.model import HandModel
from torchhand.layout import DIGITS, JOINTS, NUM_JOINTS, PALM_R, PALM_T
from torchhand.observe.cameras import default_rig
from torchhand.observe.sfs import points_to_occupancy
from torchhand.observe.simulate import SimulationConfig, render_sequence, simulate_voxels, visual_hull
from torchhand.so3 import compose_local

__all__ = ["AccuracyBenchConfig", "wave_metrics", "run", "show", "SUITE"]

DEG = 180.0 / math.pi
#: the wave's length: the suite tracks its first ``frames`` frames
WAVE_FRAMES = 50
#: the start perturbation at basin scale 1: joint angle (deg), palm rotation (deg), palm translation (m)
BASIN_UNIT = (20.0, 30.0, 0.02)


@dataclass
class AccuracyBenchConfig(SuiteConfig):
    """Settings of the ``accuracy`` suite.

    Attributes:
        frames: frames of the 50-frame wave to track (sections 1-3).
        voxel_size: of the simulated voxels and the hull (m).
        hull_cameras: rig sizes of section 2.
        outliers, noise_seed: clutter fraction and seed of section 3 (with a wrist blob).
        basin_trials, basin_scales, basin_seed, success_mm: section 4.
    """

    frames: int = WAVE_FRAMES
    voxel_size: float = 0.003
    hull_cameras: tuple[int, ...] = (4, 8)
    outliers: float = 0.10
    noise_seed: int = 3
    basin_trials: int = 200
    basin_scales: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
    basin_seed: int = 4
    success_mm: float = 5.0

    QUICK: ClassVar[dict] = {"frames": 10, "basin_trials": 40, "basin_scales": (0.5, 1.0)}

    def __post_init__(self) -> None:
        check_positive(self, ints=("frames", "basin_trials"), floats=("voxel_size", "basin_scales", "success_mm"))
        if not 3 <= self.frames <= WAVE_FRAMES:
            raise TorchhandError(f"frames: expected 3 to {WAVE_FRAMES}, got {self.frames}")
        if any(int(c) != c or c < 2 for c in self.hull_cameras):
            raise TorchhandError(f"hull_cameras: expected integers >= 2, got {list(self.hull_cameras)}")


def wave_metrics(model: HandModel, pose: torch.Tensor, truth: torch.Tensor, iterations, seconds: float) -> dict:
    """Accuracy of tracked poses ``(T, 27)`` of the first ``T`` frames of the 50-frame wave against the truth
    ``(T, 27)``: mean and worst-frame keypoint error (mm), mean joint-angle error and static drift (deg: the
    digits that do not move in a frame), mean iterations, ms per frame."""
    err = keypoint_error_mm(model, pose, model.keypoints(truth))
    ang = joint_angle_errors(pose, truth) * DEG  # (T, 21)
    moving = motions.wave_moving_digit(WAVE_FRAMES)[: truth.shape[0]]
    drift = []
    for t in range(truth.shape[0]):
        for d, name in enumerate(DIGITS):
            if d != int(moving[t]):
                drift.append(ang[t, [j - JOINTS.start for j in motions.DIGIT_JOINTS[name]]].mean())
    return {
        "kp_mean_mm": err.mean().item(),
        "kp_worst_frame_mm": err.max().item(),
        "angle_mean_deg": ang.mean().item(),
        "static_drift_deg": torch.stack(drift).mean().item(),
        "iterations": iterations.float().mean().item(),
        "ms_per_frame": seconds / truth.shape[0] * 1e3,
    }


def _track(model, points, mask, truth, method, dev, outliers=True) -> dict:
    res, sec = timed_once(lambda: track_with_protocol(model, points, mask, truth[:1], method, outliers), dev)
    return wave_metrics(model, res.pose[0], truth, res.iterations, sec)


def _basin(model: HandModel, config: AccuracyBenchConfig, dev: torch.device) -> tuple[list[dict], dict]:
    n = config.basin_trials
    g = torch.Generator().manual_seed(config.basin_seed)
    truth = model.random_pose(n, generator=g, margin=0.05).cpu()
    truth[:, PALM_T] = torch.randn(n, 3, generator=g) * 0.03
    truth[:, PALM_R] = torch.randn(n, 3, generator=g) * 0.5
    truth = truth.to(dev)
    pts, mask, _ = simulate_voxels(model, truth, SimulationConfig(voxel_size=config.voxel_size))
    u_joint = torch.rand(n, NUM_JOINTS, generator=g) * 2 - 1
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    u_rot = torch.rand(n, 1, generator=g)
    direction = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    u_trans = torch.rand(n, 1, generator=g)
    kt = model.keypoints(truth)
    joint_deg, rot_deg, trans_m = BASIN_UNIT
    rows, success = [], {m: [] for m in METHODS}
    for s in config.basin_scales:
        start = truth.clone()
        start[:, JOINTS] += (s * math.radians(joint_deg) * u_joint).to(dev)
        start[:, PALM_R] = compose_local(truth[:, PALM_R], (s * math.radians(rot_deg) * u_rot * axis).to(dev))
        start[:, PALM_T] += (s * trans_m * u_trans * direction).to(dev)
        start = model.clamp(start)
        for method in METHODS:
            cfg = ECMConfig(method=method, coarse_to_fine=WIDE_BASIN)
            (est, _, info), sec = timed_once(lambda c=cfg, x=start: ecm(model, pts, mask, x, config=c), dev)
            err = keypoint_error_mm(model, est, kt)
            rate = (err <= config.success_mm).float().mean().item()
            success[method].append(rate)
            rows.append(
                {
                    "scale": s,
                    "max_joint_deg": joint_deg * s,
                    "max_rot_deg": rot_deg * s,
                    "max_trans_cm": trans_m * 100 * s,
                    "method": method,
                    "success_rate": rate,
                    "median_err_mm": err.median().item(),
                    "iterations": info.iterations.float().mean().item(),
                    "ms_per_frame": sec / n * 1e3,
                }
            )
    return rows, success


def _plot_basin(config: AccuracyBenchConfig, success: dict, path: Path) -> None:
    from torchhand.eval.plots import plot_success

    joint_deg, rot_deg, trans_m = BASIN_UNIT
    plot_success(
        [joint_deg * s for s in config.basin_scales],
        {f"{m} M-step": success[m] for m in METHODS},
        path,
        xlabel=f"max start error per joint (deg); palm rotation x{rot_deg / joint_deg:g} deg, "
        f"translation x{trans_m * 1e3 / joint_deg:g} mm",
        title=f"success (<= {config.success_mm:g} mm) of {config.basin_trials} single-frame fits",
    )


def _pick(rows: list[dict], **match) -> dict | None:
    return next((r for r in rows if all(r.get(k) == v for k, v in match.items())), None)


def _targets(out: dict) -> dict:
    def test(row, key, bound, above=False):
        return None if row is None else (row[key] >= bound if above else row[key] <= bound)

    wave = _pick(out["wave_cylinders"], method="exact")
    hull8 = _pick(out["wave_hull"], cameras=8, method="exact")
    noisy = _pick(out["wave_outliers_wrist"], method="exact", outlier_component=True)
    basin = _pick(out["basin"]["rows"], scale=1.0, method="exact")
    return {
        "1_wave_mean_le_2mm": test(wave, "kp_mean_mm", 2),
        "1_wave_worst_le_5mm": test(wave, "kp_worst_frame_mm", 5),
        "1_wave_angle_le_3deg": test(wave, "angle_mean_deg", 3),
        "1_static_drift_le_1deg": test(wave, "static_drift_deg", 1),
        "2_hull8_mean_le_5mm": test(hull8, "kp_mean_mm", 5),
        "3_outliers_wrist_le_4mm": test(noisy, "kp_mean_mm", 4),
        "4_basin_success_ge_90pct": test(basin, "success_rate", 0.9, above=True),
    }


def run(config: AccuracyBenchConfig) -> dict:
    """Sections 1-4 as row lists, the targets, and the basin figure's path (``None`` without ``out_dir``)."""
    dev = check_device(config.device)
    model = HandModel().to(dev)
    gt = motions.wave(model, WAVE_FRAMES)[: config.frames]
    sim = SimulationConfig(voxel_size=config.voxel_size)
    out: dict = {"dtype": str(model.dtype).removeprefix("torch."), "frames": config.frames}

    # 1. clean filled-cylinder voxels
    pts, mask, _ = simulate_voxels(model, gt, sim)
    out["wave_cylinders"] = [{"method": m, **_track(model, pts[None], mask[None], gt, m, dev)} for m in METHODS]

    # 2. silhouettes -> conservative visual hull -> tracker; hull IoU against the filled volume
    rows = []
    for cams in config.hull_cameras:
        rig = default_rig(cams, dtype=model.dtype, device=dev)
        sil = render_sequence(model, gt, rig)
        hull, hmask, grid = visual_hull(sil, rig, config.voxel_size, dilate=1)
        filled = points_to_occupancy(pts, mask, grid)
        occ = points_to_occupancy(hull, hmask, grid)
        iou = ((occ & filled).sum() / (occ | filled).sum()).item()
        contained = ((occ & filled).sum() / filled.sum()).item()
        for m in METHODS:
            metrics = _track(model, hull.to(model.dtype)[None], hmask[None], gt, m, dev)
            rows.append({"cameras": cams, "method": m, "hull_iou": iou, "hull_contains": contained, **metrics})
    out["wave_hull"] = rows

    # 3. outlier voxels and a wrist blob, with and without the outlier component
    noisy = SimulationConfig(voxel_size=config.voxel_size, outliers=config.outliers, wrist=True, seed=config.noise_seed)
    pts3, mask3, _ = simulate_voxels(model, gt, noisy)
    out["wave_outliers_wrist"] = [
        {"method": m, "outlier_component": o, **_track(model, pts3[None], mask3[None], gt, m, dev, o)}
        for m in METHODS
        for o in (True, False)
    ]

    # 4. convergence basin
    rows, success = _basin(model, config, dev)
    out["basin"] = {"trials": config.basin_trials, "success_mm": config.success_mm, "rows": rows}
    out["basin_plot"] = None
    if config.out_dir is not None:
        path = Path(config.out_dir) / f"bench_{dev.type}_basin.png"
        _plot_basin(config, success, path)
        out["basin_plot"] = str(path)
    out["targets"] = _targets(out)
    return out


def show(result: dict) -> None:
    n = result["frames"]
    sections = [
        ("wave_cylinders", f"1. wave ({n} frames), filled cylinders, frame 0 from the true pose"),
        ("wave_hull", "2. wave, cameras -> visual hull (conservative, 1 px dilation) -> ECM"),
        ("wave_outliers_wrist", "3. wave, outlier voxels + wrist blob"),
    ]
    for key, title in sections:
        rows = result[key]
        if rows:
            print_table(rows, list(rows[0]), f"\n{title}")
    b = result["basin"]
    title = (f"\n4. convergence basin, {b['trials']} random poses per scale, success = <= {b['success_mm']:g} mm, "
             f"coarse-to-fine {WIDE_BASIN}")  # fmt: skip
    print_table(b["rows"], list(b["rows"][0]), title)
    if result["basin_plot"]:
        print(f"wrote {result['basin_plot']}")
    print_targets(result["targets"], "targets (exact M-step)")


SUITE = Suite("accuracy", "ECM accuracy: wave (cylinders, hull, outliers, wrist) and convergence basin",
              AccuracyBenchConfig, run, show)  # fmt: skip
