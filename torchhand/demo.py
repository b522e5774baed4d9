"""``torchhand demo``: the paper's experiment on built-in data, end to end, in well under a minute on a CPU.

Simulates the paper's 50-frame wave twice (filled-cylinder voxels; silhouettes from 8 cameras carved into a
visual hull), tracks both with the exact (on the hull: hull-aware, with the cameras' centres) and the paper M-step
(with the paper's background density and warm start), prints a table and writes figures and
``results.json``; with ``view`` also ``demo.rrd``, a rerun recording of every fit (:mod:`torchhand.view`).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm.auto import tqdm

from torchhand.atomic import atomic_write_text
from torchhand.errors import check_device, check_output
from torchhand.estimate import ECMConfig, TrackConfig, track
from torchhand.eval.metrics import PAPER_SECONDS_PER_FRAME, mean_keypoint_error, summarize
from torchhand.hand import motions
from torchhand.hand.model import HandModel
from torchhand.observe.cameras import default_rig
from torchhand.observe.simulate import SimulationConfig, render_sequence, simulate_voxels, visual_hull
from torchhand.runtime import machine_info, print_table

__all__ = ["DemoConfig", "run_demo"]


@dataclass
class DemoConfig:
    """Settings of :func:`run_demo`: output folder, device, frames of the wave (5 to 50), voxel edge (m), cameras
    and their image size (pixels) for the hull, the M-steps to compare, and whether to record ``demo.rrd`` (needs
    the extra ``torchhand[view]``)."""

    out: str = "demo_out"
    device: str = "cpu"
    frames: int = 50
    voxel_size: float = 0.003
    cameras: int = 8
    resolution: int = 256
    methods: tuple[str, ...] = ("exact", "paper")
    view: bool = False


def run_demo(config: DemoConfig) -> dict:
    """Run the demo; returns the results dict also written to ``<out>/results.json``.

    The device and the output folder are checked before any work (:class:`~torchhand.errors.DeviceError`,
    :class:`~torchhand.errors.OutputError`); the folder is created only then.
    """
    from torchhand import viz
    from torchhand.eval import plots

    dev = check_device(config.device)
    if config.view:
        viz.import_rerun()  # the extra is missing: say so before any work
    check_output(config.out, folder=True, what="--out")
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    model = HandModel().to(dev)
    gt = motions.wave(model, 50)[: config.frames]
    steps = tqdm(total=2 + 2 * len(config.methods), desc="demo", unit="step")
    steps.set_postfix_str("filled cylinders")
    pts, mask, labels = simulate_voxels(model, gt, SimulationConfig(voxel_size=config.voxel_size))
    steps.update()
    steps.set_postfix_str(f"{config.cameras} silhouettes -> visual hull")
    rig = default_rig(config.cameras, resolution=config.resolution, dtype=model.dtype, device=dev)
    sil = render_sequence(model, gt, rig)
    hull, hmask, _ = visual_hull(sil, rig, config.voxel_size, dilate=1)
    steps.update()
    variants = {"cylinders": (pts, mask), f"hull ({config.cameras} cameras)": (hull.to(model.dtype), hmask)}
    rows, tracks = [], {}
    for variant, (p, m) in variants.items():
        for method in config.methods:
            steps.set_postfix_str(f"{variant}, {method}")
            t0 = time.perf_counter()
            # the paper's method with the paper's warm start (previous estimate) and its background (the box); ours
            # with the default prediction and, on the hull, the cameras' centres (the hull-aware fit: the model's
            # own phantom volume is left out, see torchhand.estimate.hull)
            hull_aware = method == "exact" and variant != "cylinders"
            protocol = TrackConfig(ecm=ECMConfig(method=method), velocity=method == "exact", hull_aware=hull_aware)
            centers = rig.centers().to(model.dtype) if hull_aware else None
            res = track(model, p[None], m[None], init_pose=gt[:1], config=protocol, camera_centers=centers)
            sec = time.perf_counter() - t0
            s = summarize(res.keypoints[0], model.keypoints(gt), res.pose[0], gt)
            tracks[(variant, method)] = res
            rows.append(
                {
                    "variant": variant,
                    "method": method,
                    "voxels": int(m.sum(-1).float().mean()),
                    "mean_mm": s["mean_mm"],
                    "median_mm": s["median_mm"],
                    "worst_mm": s["worst_frame_mm"],
                    "angle_deg": s["joint_angles"]["mean_deg"],
                    "frames_per_s": config.frames / sec,
                    "x_paper_speed": PAPER_SECONDS_PER_FRAME * config.frames / sec,
                    "em_iters": res.iterations.float().mean().item(),
                    "lost": int(res.lost.sum()),
                }
            )
            steps.update()
    steps.close()
    print_table(rows, list(rows[0]), title=f"\nwave, {config.frames} frames, frame 0 from the true pose ({dev})")

    # figures
    exact = tracks[("cylinders", "exact")]
    show = sorted({0, config.frames // 5, 2 * config.frames // 5, 3 * config.frames // 5, config.frames - 1})[:6]
    means, covs = model.gaussians(exact.pose[0, show])
    figs = {
        "ellipsoids": plots.plot_ellipsoids(
            pts[show].cpu(), mask[show].cpu(), means.cpu(), covs.cpu(), out / "ellipsoids.png",
            titles=[f"frame {t}" for t in show],
        ),
        "joint_angles": plots.plot_joint_angles(
            gt.cpu(), {f"{v}, {m}": r.pose[0].cpu() for (v, m), r in tracks.items() if v == "cylinders"},
            out / "joint_angles.png",
        ),
        "keypoint_error": plots.plot_error_over_time(
            {f"{v}, {m}": (mean_keypoint_error(r.keypoints[0], model.keypoints(gt)) * 1e3).cpu()
             for (v, m), r in tracks.items()},
            out / "keypoint_error.png",
        ),
    }  # fmt: skip
    recording = (
        _record(out / "demo.rrd", model, gt, pts, mask, labels, hull, hmask, rig, sil, tracks) if config.view else None
    )
    results = {
        "format": "torchhand.demo",
        "frames": config.frames,
        "voxel_size": config.voxel_size,
        "cameras": config.cameras,
        "device": str(dev),
        "paper_seconds_per_frame": PAPER_SECONDS_PER_FRAME,
        "rows": rows,
        "figures": {k: str(v) for k, v in figs.items()},
        "machine": machine_info(),
    }
    if recording is not None:
        results["recording"] = str(recording)
    atomic_write_text(out / "results.json", json.dumps(results, indent=2, allow_nan=False) + "\n")
    print(f"\nwrote {out / 'results.json'} and figures: " + ", ".join(str(p) for p in figs.values()))
    if recording is not None:
        print(f"wrote {recording}: open it with `rerun {recording}`")
    return results


def _record(path, model, gt, pts, mask, labels, hull, hmask, rig, sil, tracks) -> Path:
    """``demo.rrd``: the labelled cylinder voxels, the truth, the rig with its silhouettes and every fit (the hull
    fits with the hull's voxels, coloured by their responsibilities), one 3D view per fit."""
    from torchhand import viz
    from torchhand.view import log_cameras, make_blueprint, record

    names = {key: f"{'cylinders' if key[0] == 'cylinders' else 'hull'}_{key[1]}" for key in tracks}
    frames = list(range(gt.shape[0]))
    truth = model.keypoints(gt).cpu()

    def log(rec) -> None:
        viz.log_segment_annotations(rec)
        log_cameras(rig, sil, frames, recording=rec)
        for t in frames:
            viz.log_frame(t, pts[t].cpu(), mask[t].cpu(), labels=labels[t].cpu(), true_keypoints=truth[t], name="input",
                          recording=rec)  # fmt: skip
        for key, res in tracks.items():
            voxels = key[0] != "cylinders"
            viz.log_result(res.sequence(0), model, hull.cpu() if voxels else None, hmask.cpu() if voxels else None,
                           true_keypoints=truth, name=names[key], truth=False, recording=rec)  # fmt: skip

    record(log, path, make_blueprint(list(names.values()), rig.num_cameras))
    return Path(path)
