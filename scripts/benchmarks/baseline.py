"""Suite ``baseline``: ECM against what users write without this library, Adam on a Chamfer loss.

The same hand (pytorch-kinematics forward kinematics through the model's chain adapter, plus the palm
transform) is fitted to the same voxels (:func:`benchmarks.workloads.benchmark_frames`) from the same
starting poses by :class:`torch.optim.Adam` on a symmetric Chamfer loss between points fixed in the segments'
frames and the voxels (:class:`ChamferFit`). Keypoint error is recorded against wall time for both methods
(ECM: :func:`ecm_curve`, median of timed calls capped at each iteration count; Adam: the clock runs during the
optimisation steps only, CUDA synchronised); the result is the time each needs to reach the same mean keypoint
error. With ``out_dir``, error against time is drawn to ``bench_<device>_baseline.png``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import torch

from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import check_device, measure, print_table, sync
from benchmarks.workloads import Frames, RandomFrames, keypoint_error_mm
from torchhand.estimate.em import ECMConfig, ecm
from torchhand.hand.kinematics import palm_transform
from torchhand.hand.model import HandModel
from torchhand.layout import JOINTS, NUM_PARAMS, PALM_T, SEGMENT_NAMES
from torchhand.observe.voxels import fill_cylinders

__all__ = [
    "BaselineBenchConfig",
    "ChamferFit",
    "ADAM_SCALE_TRANSLATION",
    "adam_fit",
    "ecm_curve",
    "adam_baseline",
    "plot_baseline",
    "run",
    "show",
    "SUITE",
]


@dataclass
class BaselineBenchConfig(SuiteConfig):
    """Settings of the ``baseline`` suite.

    Attributes:
        frames, voxel_size: the frames fitted by both ECM and Adam (filled cylinders, voxel edge in m).
        random_frames: their poses and starting poses (seed, perturbation, palm placement).
        adam_lrs: Adam learning rates tried (per unit of the scaled parameters, see :func:`adam_fit`); the
            best is reported beside ECM, all are recorded.
        adam_steps, adam_time_s: Adam's budget per learning rate (steps, seconds of optimisation).
        chamfer_points: points sampled per frame and step on each side of the Chamfer loss.
        ecm_iters: the iteration caps at which ECM's error-vs-time curve is sampled (the last: the default cap).
    """

    frames: int = 8
    voxel_size: float = 0.004
    random_frames: RandomFrames = field(default_factory=RandomFrames)
    adam_lrs: tuple[float, ...] = (3e-3, 1e-2, 3e-2)
    adam_steps: int = 2000
    adam_time_s: float = 60.0
    chamfer_points: int = 1000
    ecm_iters: tuple[int, ...] = (1, 2, 3, 4, 6, 8, 12, 16, 24, 30)

    QUICK: ClassVar[dict] = {
        "frames": 4, "voxel_size": 0.005, "adam_lrs": (1e-2,), "adam_steps": 60, "adam_time_s": 5.0,
        "chamfer_points": 300, "ecm_iters": (2, 30),
    }  # fmt: skip

    def __post_init__(self) -> None:
        check_positive(self, ints=("frames", "adam_steps", "chamfer_points", "ecm_iters"),
                       floats=("voxel_size", "adam_lrs", "adam_time_s"))  # fmt: skip


# ---------------------------------------------------------------------------------------------- the model
class ChamferFit:
    """The baseline's model: points fixed in each segment's frame, posed by pytorch-kinematics FK.

    The points are the voxel centres (``voxel_size`` apart) of the hand's filled cylinders at the rest pose,
    expressed in their segments' frames. :meth:`posed` maps them to the world for poses ``(B, 27)`` through the
    model's chain (``model.chain.forward``, pytorch-kinematics' ``forward_kinematics_tensor``) and
    :func:`torchhand.hand.kinematics.palm_transform`, differentiably.
    :meth:`loss` is the symmetric Chamfer distance ``mean_v min_q |v - q| + mean_q min_v |q - v|`` per frame
    between ``n`` voxels and ``n`` model points, both resampled uniformly at every call (with replacement).

    Nearest neighbours are found without gradient from one ``(B, n, n)`` squared-distance matrix (a batched
    matmul) and the distances to them are then differentiated: the same loss and gradient as ``torch.cdist``
    followed by ``min``, whose slow CPU backward made that ~180 ms per step for 8 frames x 1000 x 1000 points
    (one thread) against ~80 ms here; posing the points (FK forward and backward) takes ~3 ms of that.
    """

    def __init__(self, model: HandModel, voxel_size: float = 0.002):
        rest = model.rest_pose(1)
        start, end, radius, segment = model.cylinders(rest)
        pts, mask, seg = fill_cylinders(start, end, radius, segment, voxel_size)
        pts, seg = pts[0][mask[0]], seg[0][mask[0]]
        T = model.segment_frames(rest)[0][seg]  # (M, 4, 4)
        self.points_local = (T[:, :3, :3].transpose(-1, -2) @ (pts - T[:, :3, 3])[..., None]).squeeze(-1)
        self.segment = seg
        self.model = model
        self.frames = [model.chain.frame_index(n) for n in SEGMENT_NAMES]

    def posed(self, pose: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """World points ``(B, M, 3)`` of the model points ``index (M,)`` (default all) at poses ``(B, 27)``."""
        T_chain = self.model.chain.forward(pose[:, JOINTS])  # (B, F, 4, 4)
        T = palm_transform(pose)[:, None] @ T_chain[:, self.frames]  # (B, 16, 4, 4)
        seg = self.segment if index is None else self.segment[index]
        local = self.points_local if index is None else self.points_local[index]
        Tp = T[:, seg]
        return (Tp[..., :3, :3] @ local[..., None]).squeeze(-1) + Tp[..., :3, 3]

    def loss(
        self, pose: torch.Tensor, points: torch.Tensor, mask: torch.Tensor, n: int, generator: torch.Generator
    ) -> torch.Tensor:
        """Chamfer loss per frame ``(B,)`` of poses ``(B, 27)`` against voxels ``points (B, N, 3)``, ``mask (B, N)``."""
        B, dev = pose.shape[0], pose.device
        count = mask.sum(1)
        valid_first = torch.argsort((~mask).to(torch.uint8), dim=1, stable=True)
        u = torch.rand(B, n, generator=generator).to(dev, points.dtype)
        pick = valid_first.gather(1, (u * count[:, None]).long().clamp(max=mask.shape[1] - 1))
        vox = points.gather(1, pick[..., None].expand(-1, -1, 3))
        vmask = mask.gather(1, pick) & (count[:, None] > 0)
        index = torch.randint(0, self.segment.numel(), (n,), generator=generator).to(dev)
        q = self.posed(pose, index)
        with torch.no_grad():
            qd = q.detach()
            d2 = torch.baddbmm((vox * vox).sum(-1)[:, :, None] + (qd * qd).sum(-1)[:, None, :], vox, qd.mT, alpha=-2)
            near_q = d2.argmin(2)  # for each voxel, its nearest model point
            near_v = d2.masked_fill(~vmask[:, :, None], math.inf).argmin(1)  # for each model point, its voxel
        d_vq = (vox - q.gather(1, near_q[..., None].expand(-1, -1, 3))).norm(dim=-1)
        d_qv = (q - vox.gather(1, near_v[..., None].expand(-1, -1, 3))).norm(dim=-1)
        return (d_vq * vmask).sum(1) / vmask.sum(1).clamp(min=1) + d_qv.mean(1)


# ---------------------------------------------------------------------------------------------- the fits
#: Adam's parameter scale for the palm translation: one unit is 0.1 m (and 1 rad of rotation or joint angle)
ADAM_SCALE_TRANSLATION = 0.1


def _adam_scale(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    scale = torch.ones(NUM_PARAMS, dtype=dtype, device=device)
    scale[PALM_T] = ADAM_SCALE_TRANSLATION
    return scale


def _level_key(v: float) -> str:
    return f"{v:.3g}"


def adam_fit(
    model: HandModel,
    frames: Frames,
    lr: float,
    steps: int,
    time_s: float,
    levels_mm: Sequence[float],
    chamfer: ChamferFit,
    points_per_step: int = 1000,
    seed: int = 0,
    decay: float = 0.995,
    lr_floor: float = 0.05,
) -> dict:
    """Fit ``frames`` by Adam on the Chamfer loss; keypoint error (mean over frames) against time and steps.

    The optimised variable is ``z (B, 27)`` with ``pose = init + scale * z`` (:data:`ADAM_SCALE_TRANSLATION`
    for the palm translation, 1 elsewhere, so one learning rate suits metres and radians); after every step
    the joints are clamped into their limits (projected Adam). The learning rate decays by ``decay`` per step
    down to ``lr_floor * lr``. The loss is summed over frames, so every frame is its own problem (Adam is
    elementwise). The clock runs only during the optimisation steps (CUDA synchronised); the keypoint error is
    evaluated after every step outside it. Stops at ``steps``, at ``time_s`` seconds of optimisation or once
    every level of ``levels_mm`` is reached.
    """
    dev = frames.points.device
    scale = _adam_scale(model.dtype, dev)
    kt = model.keypoints(frames.truth)
    init = frames.init
    z = torch.zeros_like(init, requires_grad=True)
    opt = torch.optim.Adam([z], lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: max(decay**k, lr_floor))
    g = torch.Generator().manual_seed(seed)
    levels = sorted(levels_mm, reverse=True)
    reached: dict[str, dict | None] = {_level_key(v): None for v in levels}
    curve = [{"step": 0, "time_s": 0.0, "kp_err_mm": keypoint_error_mm(model, init, kt).mean().item()}]
    elapsed, step, loss, err = 0.0, 0, float("nan"), curve[0]["kp_err_mm"]
    while step < steps and elapsed < time_s:
        sync(dev)
        t0 = time.perf_counter()
        total = chamfer.loss(init + scale * z, frames.points, frames.mask, points_per_step, g).sum()
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        sched.step()
        with torch.no_grad():
            pose = model.clamp(init + scale * z)
            z.copy_((pose - init) / scale)
        sync(dev)
        elapsed += time.perf_counter() - t0
        step += 1
        with torch.no_grad():
            err = keypoint_error_mm(model, pose, kt).mean().item()
        loss = total.item() / frames.batch
        if step <= 10 or step % 10 == 0:
            curve.append({"step": step, "time_s": elapsed, "kp_err_mm": err, "loss_mm": loss * 1e3})
        for v in levels:
            if reached[_level_key(v)] is None and err <= v:
                reached[_level_key(v)] = {"time_s": elapsed, "steps": step}
        if all(r is not None for r in reached.values()):
            break
    if curve[-1]["step"] != step:
        curve.append({"step": step, "time_s": elapsed, "kp_err_mm": err, "loss_mm": loss * 1e3})
    return {
        "lr": lr,
        "steps": step,
        "time_s": elapsed,
        "ms_per_step": elapsed / max(step, 1) * 1e3,
        "final_kp_err_mm": curve[-1]["kp_err_mm"],
        "best_kp_err_mm": min(c["kp_err_mm"] for c in curve),
        "reached": reached,
        "curve": curve,
    }


def ecm_curve(model: HandModel, frames: Frames, iters: Sequence[int], config: SuiteConfig) -> list[dict]:
    """ECM's keypoint error (mean over frames) and median wall time when capped at each of ``iters`` iterations.

    ECM is deterministic, so the run capped at ``k`` iterations is the first ``k`` iterations of the full one;
    its time is that of a whole call stopped there (set-up included), timed by ``config.timing``.
    """
    dev = frames.points.device
    kt = model.keypoints(frames.truth)
    out = [{"max_iters": 0, "time_s": 0.0, "kp_err_mm": keypoint_error_mm(model, frames.init, kt).mean().item()}]
    for k in iters:
        c = ECMConfig(max_iters=k)
        (pose, _, info), t = measure(
            lambda c=c: ecm(model, frames.points, frames.mask, frames.init, config=c), dev, config.timing
        )
        out.append(
            {
                "max_iters": k,
                "iterations_mean": info.iterations.float().mean().item(),
                "time_s": t["median"],
                "time_s_iqr": t["iqr"],
                "kp_err_mm": keypoint_error_mm(model, pose, kt).mean().item(),
            }
        )
    return out


def adam_baseline(config: BaselineBenchConfig) -> dict:
    """ECM (exact) and the Adam + Chamfer baseline on the same frames, voxels and starting poses.

    The target is ``max(1.1 * ECM's final mean keypoint error, 2 mm)``; further levels (3, 2, 1 mm and ECM's own
    error + 10%) are reported too. For each method and level: the wall time (and ECM iterations / Adam steps)
    to first reach it, or ``None`` when Adam does not within its budget (``adam_steps`` or ``adam_time_s``
    seconds per learning rate). Adam runs once per learning rate in ``adam_lrs``; the one that reaches the
    target soonest (else the lowest final error) is reported as ``adam``, all of them under ``adam_runs``.
    """
    dev = check_device(config.device)
    model = HandModel().to(dev)
    fr = config.random_frames.make(model, config.frames, config.voxel_size)
    curve = ecm_curve(model, fr, config.ecm_iters, config)
    ecm_err = curve[-1]["kp_err_mm"]
    target = max(1.1 * ecm_err, 2.0)
    levels = sorted({3.0, 2.0, 1.0, round(1.1 * ecm_err, 3), round(target, 3)}, reverse=True)
    chamfer = ChamferFit(model)
    runs = [
        adam_fit(model, fr, lr, config.adam_steps, config.adam_time_s, levels, chamfer, config.chamfer_points,
                 config.random_frames.seed)
        for lr in config.adam_lrs
    ]  # fmt: skip

    def rank(r):
        hit = r["reached"][_level_key(round(target, 3))]
        return (0, hit["time_s"]) if hit else (1, r["best_kp_err_mm"])

    best = min(runs, key=rank)
    ecm_reached = {}
    for v in levels:
        hit = next((c for c in curve[1:] if c["kp_err_mm"] <= v), None)
        ecm_reached[_level_key(v)] = None if hit is None else {"time_s": hit["time_s"], "iterations": hit["max_iters"]}
    table = []
    for v in levels:
        e, a = ecm_reached[_level_key(v)], best["reached"][_level_key(v)]
        table.append(
            {
                "level_mm": v,
                "target": v == round(target, 3),
                "ecm_s": e["time_s"] if e else None,
                "ecm_iters": e["iterations"] if e else None,
                "adam_s": a["time_s"] if a else None,
                "adam_steps": a["steps"] if a else None,
                "speedup": a["time_s"] / e["time_s"] if a and e else None,
            }
        )
    tgt = next(r for r in table if r["target"])
    return {
        "frames": config.frames,
        "voxel_size_mm": config.voxel_size * 1e3,
        "voxels_per_frame": fr.mask.sum(1).float().mean().item(),
        "init_err_mm": curve[0]["kp_err_mm"],
        "target_mm": target,
        "levels_mm": levels,
        "ecm": {
            "method": "exact",
            "final_kp_err_mm": ecm_err,
            "time_s": curve[-1]["time_s"],
            "time_to_target_s": tgt["ecm_s"],
            "reached": ecm_reached,
            "curve": curve,
        },
        "adam": {
            "lr": best["lr"],
            "budget": {
                "steps": config.adam_steps,
                "time_s": config.adam_time_s,
                "points_per_step": config.chamfer_points,
            },
            "final_kp_err_mm": best["final_kp_err_mm"],
            "best_kp_err_mm": best["best_kp_err_mm"],
            "steps": best["steps"],
            "ms_per_step": best["ms_per_step"],
            "time_to_target_s": tgt["adam_s"],
            "target_reached": tgt["adam_s"] is not None,
            "status": "reached" if tgt["adam_s"] is not None else "not reached",
            "reached": best["reached"],
        },
        "adam_runs": runs,
        "table": table,
    }


def plot_baseline(baseline: dict, path: str | Path) -> Path:
    """Keypoint error against wall time for ECM and every Adam run, log-log, with the target (atomic PNG)."""
    from torchhand.eval.plots import new_figure, save_figure

    fig = new_figure(6, 4)
    ax = fig.add_subplot(1, 1, 1)
    e = baseline["ecm"]["curve"]
    ax.plot([max(c["time_s"], 1e-4) for c in e], [c["kp_err_mm"] for c in e], "o-", label="ECM exact")
    for r in baseline["adam_runs"]:
        a = r["curve"]
        ax.plot([max(c["time_s"], 1e-4) for c in a], [c["kp_err_mm"] for c in a], label=f"Adam lr {r['lr']:g}")
    ax.axhline(baseline["target_mm"], color="k", ls="--", lw=0.8, label="target")
    ax.set(xscale="log", yscale="log", xlabel="wall time (s)", ylabel="mean keypoint error (mm)")
    ax.set_title(f"{baseline['frames']} frames, {baseline['voxel_size_mm']:g} mm voxels")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


# ---------------------------------------------------------------------------------------------- suite
def run(config: BaselineBenchConfig) -> dict:
    """:func:`adam_baseline`, and with ``out_dir`` its plot (path under ``"plot"``, else ``None``)."""
    out = adam_baseline(config)
    out["plot"] = None
    if config.out_dir is not None:
        dev = check_device(config.device)
        out["plot"] = str(plot_baseline(out, Path(config.out_dir) / f"bench_{dev.type}_baseline.png"))
    return out


def show(b: dict) -> None:
    print(
        f"\nbaseline: {b['frames']} frames, {b['voxel_size_mm']:g} mm voxels ({b['voxels_per_frame']:.0f} per frame), "
        f"start {b['init_err_mm']:.2f} mm; ECM exact ends at {b['ecm']['final_kp_err_mm']:.2f} mm in "
        f"{b['ecm']['time_s'] * 1e3:.1f} ms; Adam (best lr {b['adam']['lr']:g}, {b['adam']['steps']} steps, "
        f"{b['adam']['ms_per_step']:.1f} ms/step) ends at {b['adam']['final_kp_err_mm']:.2f} mm"
    )
    runs = [{k: r[k] for k in ("lr", "steps", "time_s", "ms_per_step", "final_kp_err_mm", "best_kp_err_mm")}
            for r in b["adam_runs"]]  # fmt: skip
    print_table(runs, list(runs[0]), title="Adam runs (Chamfer loss, pytorch-kinematics FK)")
    rows = []
    for r in b["table"]:
        row = {k: ("-" if v is None else v) for k, v in r.items()}
        row["target"] = "<- target" if r["target"] else ""
        for k in ("ecm_s", "adam_s"):
            if r[k] is None:
                row[k] = "not reached"
        rows.append(row)
    print_table(
        rows,
        ["level_mm", "ecm_s", "ecm_iters", "adam_s", "adam_steps", "speedup", "target"],
        title=f"time to reach a mean keypoint error (target {b['target_mm']:.2f} mm)",
    )
    if b["plot"]:
        print(f"wrote {b['plot']}")


SUITE = Suite("baseline", "ECM against an Adam + Chamfer fit of the same frames: time to the same error",
              BaselineBenchConfig, run, show)  # fmt: skip
