"""Benchmark of the ECM estimator (issue #4): accuracy targets 1-4, speed target 5, paper vs exact (6).

Usage: python scripts/bench_ecm.py [--json out/bench_ecm.json] [--plot out/basin.png] [--quick] [--device D]

Every row is measured for both M-steps in this one run; tracking starts each frame from a constant-velocity
prediction for ``exact`` (the tracker's default) and from the previous estimate for ``paper`` (the paper's
protocol). Keypoint error = mean Euclidean distance over the 21
keypoints; joint-angle error over the 21 joint angles.
"""

from __future__ import annotations

import argparse
import math
import time

import torch
from tqdm.auto import tqdm

from torchhand.bench.timing import print_table, write_json
from torchhand.estimate.ecm import WIDE_BASIN, ECMConfig, ecm
from torchhand.estimate.tracker import track
from torchhand.hand import motions
from torchhand.hand.model import HandModel
from torchhand.observe.cameras import default_rig
from torchhand.observe.sfs import points_to_occupancy
from torchhand.observe.simulate import SimulationConfig, render_sequence, simulate_voxels, visual_hull

PAPER_SECONDS_PER_FRAME = 6.46
METHODS = ("exact", "paper")
DEG = 180.0 / math.pi


def kp_err_mm(model, pose, truth):
    return (model.keypoints(pose) - model.keypoints(truth)).norm(dim=-1).mean(-1) * 1e3


def wave_metrics(model, res, gt, seconds):
    err = kp_err_mm(model, res.pose[0], gt)
    ang = (res.pose[0, :, 6:] - gt[:, 6:]).abs() * DEG  # (T, 21)
    moving = motions.wave_moving_digit(gt.shape[0])
    drift = []
    for t in range(gt.shape[0]):
        for d, name in enumerate(("thumb", "index", "middle", "ring", "little")):
            if d != int(moving[t]):
                drift.append(ang[t, [j - 6 for j in motions.DIGIT_JOINTS[name]]].mean())
    T = gt.shape[0]
    return {
        "kp_mean_mm": err.mean().item(),
        "kp_worst_frame_mm": err.max().item(),
        "angle_mean_deg": ang.mean().item(),
        "static_drift_deg": torch.stack(drift).mean().item(),
        "iterations": res.iterations.float().mean().item(),
        "ms_per_frame": seconds / T * 1e3,
    }


def run_track(model, pts, mask, init, method, outliers=True):
    """Track with one method's protocol: ``exact`` starts frames from a constant-velocity prediction (the
    tracker's default), ``paper`` from the previous estimate, as the paper does."""
    cfg = ECMConfig(method=method, outliers=outliers)
    t0 = time.perf_counter()
    res = track(model, pts, mask, init_pose=init, config=cfg, velocity=method == "exact")
    return res, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default="out/bench_ecm.json")
    ap.add_argument("--plot", default="out/basin.png")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quick", action="store_true", help="fewer trials and frames (a smoke run)")
    args = ap.parse_args()
    dev = torch.device(args.device)
    model = HandModel().to(dev)
    results: dict = {"device": str(dev), "paper_seconds_per_frame": PAPER_SECONDS_PER_FRAME}
    frames = 10 if args.quick else 50
    gt = motions.wave(model, 50)[:frames]
    init = gt[:1]

    # 1. clean filled-cylinder voxels at 3 mm
    pts, mask, _ = simulate_voxels(model, gt, SimulationConfig(voxel_size=0.003))
    rows1 = []
    for method in METHODS:
        res, sec = run_track(model, pts[None], mask[None], init, method)
        rows1.append({"method": method, **wave_metrics(model, res, gt, sec)})
    results["wave_cylinders"] = rows1
    print_table(rows1, list(rows1[0]), "\n1. wave, filled cylinders 3 mm, frame 0 from the true pose")

    # 2. silhouettes from 4 and 8 cameras -> visual hull -> tracker; hull IoU against the filled volume
    rows2 = []
    for cams in (4, 8):
        rig = default_rig(cams, dtype=model.dtype, device=dev)
        sil = render_sequence(model, gt, rig)
        hull, hmask, grid = visual_hull(sil, rig, 0.003, dilate=1)
        filled = points_to_occupancy(pts, mask, grid)
        occ = points_to_occupancy(hull, hmask, grid)
        iou = ((occ & filled).sum() / (occ | filled).sum()).item()
        contained = ((occ & filled).sum() / filled.sum()).item()
        for method in METHODS:
            res, sec = run_track(model, hull.to(model.dtype)[None], hmask[None], init, method)
            m = wave_metrics(model, res, gt, sec)
            rows2.append({"cameras": cams, "method": method, "hull_iou": iou, "hull_contains": contained, **m})
    results["wave_hull"] = rows2
    print_table(rows2, list(rows2[0]), "\n2. wave, 8/4 cameras -> visual hull (conservative, 1 px dilation) -> ECM")

    # 3. 10% outliers and a wrist blob, with and without the outlier component
    cfg3 = SimulationConfig(voxel_size=0.003, outliers=0.10, wrist=True, seed=3)
    pts3, mask3, _ = simulate_voxels(model, gt, cfg3)
    rows3 = []
    for method in METHODS:
        for outliers in (True, False):
            res, sec = run_track(model, pts3[None], mask3[None], init, method, outliers)
            m = wave_metrics(model, res, gt, sec)
            rows3.append({"method": method, "outlier_component": outliers, **m})
    results["wave_outliers_wrist"] = rows3
    print_table(rows3, list(rows3[0]), "\n3. wave, 10% outlier voxels + wrist blob")

    # 4. convergence basin: single frames of random poses, perturbed initial poses
    trials = 40 if args.quick else 200
    scales = (0.5, 1.0) if args.quick else (0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
    g = torch.Generator().manual_seed(4)
    truth = model.random_pose(trials, generator=g, margin=0.05).cpu()
    truth[:, :3] = torch.randn(trials, 3, generator=g) * 0.03
    truth[:, 3:6] = torch.randn(trials, 3, generator=g) * 0.5
    truth = truth.to(dev)
    bpts, bmask, _ = simulate_voxels(model, truth, SimulationConfig(voxel_size=0.003))
    u_joint = torch.rand(trials, 21, generator=g) * 2 - 1
    axis = torch.nn.functional.normalize(torch.randn(trials, 3, generator=g), dim=-1)
    u_rot = torch.rand(trials, 1, generator=g)
    direction = torch.nn.functional.normalize(torch.randn(trials, 3, generator=g), dim=-1)
    u_trans = torch.rand(trials, 1, generator=g)
    basin = {m: [] for m in METHODS}
    rows4 = []
    from torchhand.so3 import compose_local

    for s in tqdm(scales, desc="basin", leave=False):
        start = truth.clone()
        start[:, 6:] += (s * math.radians(20) * u_joint).to(dev)
        start[:, 3:6] = compose_local(truth[:, 3:6], (s * math.radians(30) * u_rot * axis).to(dev))
        start[:, :3] += (s * 0.02 * u_trans * direction).to(dev)
        start = model.clamp(start)
        for method in METHODS:
            t0 = time.perf_counter()
            cfg = ECMConfig(method=method, coarse_to_fine=WIDE_BASIN)
            est, _, info = ecm(model, bpts, bmask, start, config=cfg)
            sec = time.perf_counter() - t0
            err = kp_err_mm(model, est, truth)
            rate = (err <= 5.0).float().mean().item()
            basin[method].append(rate)
            rows4.append(
                {
                    "scale": s,
                    "max_joint_deg": 20 * s,
                    "max_rot_deg": 30 * s,
                    "max_trans_cm": 2 * s,
                    "method": method,
                    "success_rate": rate,
                    "median_err_mm": err.median().item(),
                    "iterations": info.iterations.float().mean().item(),
                    "ms_per_frame": sec / trials * 1e3,
                }
            )
    results["basin"] = {"trials": trials, "rows": rows4}
    title = f"\n4. convergence basin, {trials} random poses per scale, success = <= 5 mm, coarse-to-fine {WIDE_BASIN}"
    print_table(rows4, list(rows4[0]), title)
    try:
        from torchhand.viz import plot_success

        plot_success(
            [20 * s for s in scales],
            {f"{m} M-step": basin[m] for m in METHODS},
            args.plot,
            xlabel="max start error per joint (deg); palm rotation x1.5 deg, translation x1 mm",
            title=f"success (<= 5 mm) of {trials} single-frame fits",
        )
        print(f"wrote {args.plot}")
    except ImportError:  # pragma: no cover - viz arrives with the evaluation tools
        pass

    # 5. speed: 64 sequences of ~4,000 voxels (4 mm voxels) tracked together; one sequence alone
    S, T = (8, 5) if args.quick else (64, 10)
    seqs = torch.stack([motions.random_motion(model, T, seed=100 + i) for i in range(S)])  # (S, T, 27)
    flat = seqs.reshape(S * T, 27)
    spts, smask, _ = simulate_voxels(model, flat, SimulationConfig(voxel_size=0.004))
    spts = spts.reshape(S, T, -1, 3)
    smask = smask.reshape(S, T, -1)
    rows5 = []
    for method in METHODS:
        for n_seq in (S, 1):
            res, sec = run_track(model, spts[:n_seq], smask[:n_seq], seqs[:n_seq, 0], method)
            err = kp_err_mm(model, res.pose.reshape(-1, 27), seqs[:n_seq].reshape(-1, 27))
            n_frames = n_seq * T
            rows5.append(
                {
                    "method": method,
                    "sequences": n_seq,
                    "voxels_per_frame": smask[:n_seq].sum(-1).float().mean().item(),
                    "frames_per_s": n_frames / sec,
                    "ms_per_frame": sec / n_frames * 1e3,
                    "speedup_vs_paper": PAPER_SECONDS_PER_FRAME / (sec / n_frames),
                    "iterations": res.iterations.float().mean().item(),
                    "kp_mean_mm": err.mean().item(),
                }
            )
    results["speed"] = rows5
    print_table(rows5, list(rows5[0]), f"\n5. speed on {dev}, float32, torch threads {torch.get_num_threads()}")

    exact = {r["method"]: r for r in rows1}["exact"]
    hull8 = [r for r in rows2 if r["cameras"] == 8 and r["method"] == "exact"][0]
    out3 = [r for r in rows3 if r["method"] == "exact" and r["outlier_component"]][0]
    b = [r for r in rows4 if r["scale"] == 1.0 and r["method"] == "exact"][0]
    sp = {(r["method"], r["sequences"]): r for r in rows5}
    targets = {
        "1_wave_mean_le_2mm": exact["kp_mean_mm"] <= 2,
        "1_wave_worst_le_5mm": exact["kp_worst_frame_mm"] <= 5,
        "1_wave_angle_le_3deg": exact["angle_mean_deg"] <= 3,
        "1_static_drift_le_1deg": exact["static_drift_deg"] <= 1,
        "2_hull8_mean_le_5mm": hull8["kp_mean_mm"] <= 5,
        "3_outliers_wrist_le_4mm": out3["kp_mean_mm"] <= 4,
        "4_basin_success_ge_90pct": b["success_rate"] >= 0.9,
        "5_batch64_ge_300fps": sp[("exact", S)]["frames_per_s"] >= 300,
        "5_single_le_20ms": sp[("exact", 1)]["ms_per_frame"] <= 20,
        "5_gpu_ge_50000fps": "no GPU lent" if dev.type != "cuda" else None,
    }
    results["targets (exact M-step)"] = targets
    print("\ntargets (exact M-step):")
    for k, v in targets.items():
        print(f"  {k}: {v if isinstance(v, str) else ('met' if v else 'NOT met')}")
    write_json(args.json, {"benchmark": "ecm", "quick": args.quick, **results})
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
