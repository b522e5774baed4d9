"""Throughput and latency of carving and ECM tracking, and the Adam + Chamfer baseline, in one run.

Method (after kornia's ``benchmarks/README.md``; house style principle 11): public API only; inputs built on
the CPU from fixed seeds, then moved to the device; every workload runs once untimed (warm-up, whose output
gives the accuracy columns), then ``repeats`` timed runs through :func:`torchhand.bench.timing.time_fn` (CUDA
synchronised inside the timed region); reported as medians with the interquartile range, per frame. The
number of repeats adapts to the workload's cost (``min_repeats``..``max_repeats`` within ``budget_s``).
Sweeps: batch size and voxels per frame (carving: grid size; tracking: voxel size). Machine, versions and
commit are recorded by :func:`torchhand.bench.timing.write_json`, with a calibration time (a fixed elementwise op,
before and after) that exposes a machine slowed down by its neighbours.

Workloads:

- **carving**: :func:`torchhand.observe.sfs.carve` of a ``grid^3`` grid (0.25 m cube) from ``cameras`` silhouettes of
  ``resolution^2`` pixels, rendered once from one hand pose and repeated along the batch; the grid's
  projection is cached (the steady state of a fixed rig and grid), silhouettes dilated by one pixel.
- **tracking**: one :func:`torchhand.estimate.ecm.ecm` fit per frame (``ECMConfig`` defaults) of filled-cylinder voxels
  (:func:`torchhand.observe.voxels.fill_cylinders`) of random in-limit poses, started from the true pose perturbed
  (:class:`Perturbation`); method ``exact`` everywhere, ``paper`` at a subset.
- **baseline**: what users write today without this library: the same hand (pytorch-kinematics forward
  kinematics of ``model.chain.pk_chain`` plus the palm transform) fitted to the same voxels from the same starting
  poses by :class:`torch.optim.Adam` on a symmetric Chamfer loss between points fixed in the segments' frames
  and the voxels. Keypoint error is recorded against wall time for both methods; the result is the time each
  needs to reach the same mean keypoint error.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchhand import so3
from torchhand.bench.timing import print_table, time_fn, write_json
from torchhand.errors import DeviceError, TorchhandError
from torchhand.estimate.ecm import ECMConfig, ecm
from torchhand.hand.kinematics import palm_transform
from torchhand.hand.model import HandModel
from torchhand.layout import SEGMENT_NAMES
from torchhand.observe.cameras import default_rig
from torchhand.observe.render import render_silhouettes
from torchhand.observe.grid import Grid
from torchhand.observe.sfs import carve, project_grid
from torchhand.observe.voxels import fill_cylinders

__all__ = [
    "Perturbation",
    "BenchConfig",
    "Frames",
    "benchmark_frames",
    "bench_carving",
    "bench_tracking",
    "ChamferFit",
    "adam_fit",
    "ecm_curve",
    "adam_baseline",
    "plot_baseline",
    "run",
]

CPU_BATCHES = (1, 8, 64, 256)
CUDA_EXTRA_BATCHES = (1024, 4096)


# ---------------------------------------------------------------------------------------------- settings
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
class BenchConfig:
    """Everything one ``torchhand bench`` run does; :meth:`for_device` gives the standard settings.

    Attributes:
        device: ``"cpu"`` or ``"cuda"``.
        carve_batches, carve_grids: carving sweep (frames per call; grid voxels per side).
        cameras, resolution: the rig of the carving workload.
        track_batches, voxel_sizes: tracking sweep (frames per call; voxel edge in metres).
        paper_batches, paper_voxel_size: the subset timed with the paper's M-step.
        baseline_frames, baseline_voxel_size: the frames fitted by both ECM and Adam.
        adam_lrs: Adam learning rates tried (per unit of the scaled parameters, see :class:`ChamferFit`); the
            best is reported beside ECM, all are recorded.
        adam_steps, adam_time_s: Adam's budget per learning rate (steps, seconds of optimisation).
        chamfer_points: points sampled per frame and step on each side of the Chamfer loss.
        ecm_iters: the iteration caps at which ECM's error-vs-time curve is sampled.
        perturbation: the starting poses. seed: of the poses, perturbations and samples.
        budget_s, min_repeats, max_repeats: timing repeats per workload.
        threads: torch CPU threads for the run (0: torch's default); on a machine shared with other jobs, 1
            thread is far less noisy than oversubscribed cores.
        margin: joint-limit margin (rad) of the random poses. palm_translation, palm_rotation: std of the
            random palm placement (m, rad).
    """

    device: str = "cpu"
    carve_batches: tuple[int, ...] = CPU_BATCHES
    carve_grids: tuple[int, ...] = (48, 64, 96)
    cameras: int = 8
    resolution: int = 256
    track_batches: tuple[int, ...] = CPU_BATCHES
    voxel_sizes: tuple[float, ...] = (0.003, 0.004, 0.005)
    paper_batches: tuple[int, ...] = (1, 64)
    paper_voxel_size: float = 0.004
    baseline_frames: int = 8
    baseline_voxel_size: float = 0.004
    adam_lrs: tuple[float, ...] = (3e-3, 1e-2, 3e-2)
    adam_steps: int = 2000
    adam_time_s: float = 60.0
    chamfer_points: int = 1000
    ecm_iters: tuple[int, ...] = (1, 2, 3, 4, 6, 8, 12, 16, 24, 30)
    perturbation: Perturbation = field(default_factory=Perturbation)
    seed: int = 0
    budget_s: float = 3.0
    min_repeats: int = 3
    max_repeats: int = 10
    threads: int = 0
    margin: float = 0.1
    palm_translation: float = 0.02
    palm_rotation: float = 0.5
    quick: bool = False

    def __post_init__(self):
        for name in ("carve_batches", "carve_grids", "track_batches", "paper_batches", "ecm_iters"):
            values = getattr(self, name)
            if not values or any(int(v) != v or v < 1 for v in values):
                raise TorchhandError(f"{name}: expected positive integers, got {list(values)}")
        for name in ("voxel_sizes", "adam_lrs"):
            values = getattr(self, name)
            if not values or any(not v > 0 for v in values):
                raise TorchhandError(f"{name}: expected positive numbers, got {list(values)}")
        if self.threads < 0:
            raise TorchhandError(f"threads: expected >= 0, got {self.threads}")
        if self.baseline_frames < 1 or self.adam_steps < 1 or self.chamfer_points < 1:
            raise TorchhandError("baseline_frames, adam_steps and chamfer_points must be >= 1")

    @classmethod
    def for_device(cls, device: str = "cpu", quick: bool = False, threads: int = 0) -> BenchConfig:
        """The standard sweep on ``device`` (larger batches on CUDA), or tiny settings with ``quick``."""
        dev = _check_device(device)
        if quick:
            return cls(
                device=str(dev), carve_batches=(1, 8), carve_grids=(32,), cameras=4, resolution=128,
                track_batches=(1, 8), voxel_sizes=(0.005,), paper_batches=(1,), paper_voxel_size=0.005,
                baseline_frames=4, baseline_voxel_size=0.005, adam_lrs=(1e-2,), adam_steps=60, adam_time_s=5.0,
                chamfer_points=300, ecm_iters=(2, 30), budget_s=0.2, min_repeats=1, max_repeats=2, quick=True,
                threads=threads,
            )  # fmt: skip
        cfg = cls(device=str(dev), threads=threads)
        if dev.type == "cuda":
            cfg.carve_batches = CPU_BATCHES + (1024,)
            cfg.track_batches = CPU_BATCHES + CUDA_EXTRA_BATCHES
            cfg.paper_batches = (1, 64, 1024)
        return cfg


def _check_device(device: str | torch.device) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise DeviceError(f"device: expected 'cpu' or 'cuda', got {device!r}") from e
    if dev.type not in ("cpu", "cuda"):
        raise DeviceError(f"device: expected 'cpu' or 'cuda', got {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise DeviceError("device: 'cuda' asked for, but torch sees no CUDA device")
    return dev


# ---------------------------------------------------------------------------------------------- timing
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn: Callable[[], object], device: torch.device, cfg: BenchConfig) -> tuple[object, dict]:
    """One untimed warm-up call (its result is returned), then ``time_fn`` with repeats fitted to ``budget_s``."""
    _sync(device)
    t0 = time.perf_counter()
    out = fn()
    _sync(device)
    first = time.perf_counter() - t0
    repeats = int(min(cfg.max_repeats, max(cfg.min_repeats, cfg.budget_s // max(first, 1e-9))))
    t = time_fn(fn, repeats=repeats, warmup=0, device=device)
    t["repeats"] = repeats
    return out, t


def _per_frame(t: dict, batch: int) -> dict:
    return {
        "ms_per_frame": t["median"] * 1e3 / batch,
        "frames_per_s": batch / t["median"],
        "ms_per_frame_iqr": t["iqr"] * 1e3 / batch,
        "ms_per_frame_min": t["min"] * 1e3 / batch,
        "call_ms": t["median"] * 1e3,
        "repeats": t["repeats"],
    }


def _calibration_ms(device: torch.device) -> float:
    """Median time of ``x * x + x`` on 2^19 floats: flags a machine slowed down by its neighbours."""
    x = torch.rand(1 << 19, generator=torch.Generator().manual_seed(0)).to(device)
    return time_fn(lambda: x * x + x, repeats=15, warmup=3, device=device)["median"] * 1e3


# ---------------------------------------------------------------------------------------------- frames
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
    noise = torch.randn(batch, 12, generator=g, dtype=f64)  # palm placement, palm offsets
    signs = torch.randint(0, 2, (batch, 21), generator=g).to(f64) * 2 - 1
    truth[:, :3] = noise[:, :3] * palm_translation
    truth[:, 3:6] = noise[:, 3:6] * palm_rotation
    init = truth.clone()
    init[:, :3] += noise[:, 6:9] * p.translation
    init[:, 3:6] = so3.compose_local(truth[:, 3:6], noise[:, 9:12] * p.rotation)
    init[:, 6:] += signs * p.joints
    truth = truth.to(model.device, model.dtype)
    init = model.clamp(init.to(model.device, model.dtype))
    start, end, radius, segment = model.cylinders(truth)
    points, mask, _ = fill_cylinders(start, end, radius, segment, voxel_size)
    return Frames(truth, init, points, mask, voxel_size)


def _keypoint_error_mm(model: HandModel, pose: torch.Tensor, truth_keypoints: torch.Tensor) -> torch.Tensor:
    """Mean keypoint error per frame ``(B,)`` in millimetres."""
    return (model.keypoints(pose) - truth_keypoints).norm(dim=-1).mean(-1) * 1e3


# ---------------------------------------------------------------------------------------------- carving
def bench_carving(
    device: str | torch.device = "cpu",
    batches: Sequence[int] = CPU_BATCHES,
    grid: int = 64,
    cameras: int = 8,
    resolution: int = 256,
    config: BenchConfig | None = None,
) -> list[dict]:
    """Milliseconds per frame and frames per second of :func:`torchhand.observe.sfs.carve` against batch size.

    Silhouettes ``(1, C, H, W)`` of one hand pose are rendered once and repeated along the batch; the grid
    (``grid^3`` voxels over a 0.25 m cube) is projected once and cached. Returns one row per batch size.
    """
    cfg = config or BenchConfig()
    dev = _check_device(device)
    model = HandModel().to(dev)
    pose = model.rest_pose(1)
    pose[:, [12, 16, 20, 24]] = 0.4  # a slightly closed hand: fingers flexed at the MCPs
    start, end, radius, _ = model.cylinders(pose)
    rig = default_rig(cameras, resolution=resolution, device=dev)
    sil = render_silhouettes(start, end, radius, rig)
    g = Grid.from_box([-0.125] * 3, [0.125] * 3, 0.25 / grid)
    proj = project_grid(rig, g)  # projected once: the steady state of a fixed rig and grid
    rows = []
    for b in batches:
        sils = sil.repeat(b, 1, 1, 1)
        occ, t = _timed(lambda sils=sils: carve(sils, rig, g, dilate=1, projection=proj), dev, cfg)
        occupied = occ.flatten(1).sum(1).float().mean().item()
        rows.append({"grid": grid, "voxels_per_frame": g.num_voxels, "occupied_per_frame": occupied, "batch": b}
                    | _per_frame(t, b))  # fmt: skip
        del sils, occ
    return rows


# ---------------------------------------------------------------------------------------------- tracking
def bench_tracking(
    device: str | torch.device = "cpu",
    batches: Sequence[int] = CPU_BATCHES,
    voxel_sizes: Sequence[float] = (0.003, 0.004, 0.005),
    method: str = "exact",
    config: BenchConfig | None = None,
) -> list[dict]:
    """One :func:`torchhand.estimate.ecm.ecm` fit per frame (``ECMConfig`` defaults) against batch size and voxel size.

    Frames come from :func:`benchmark_frames` (one pool per voxel size, the first ``b`` frames per batch).
    Rows report ms/frame, frames/s, mean voxels per frame, mean iterations, the fraction converged and the mean
    / worst keypoint error (mm) before and after the fit.
    """
    cfg = config or BenchConfig()
    dev = _check_device(device)
    model = HandModel().to(dev)
    ecm_cfg = ECMConfig(method=method)
    rows = []
    for vs in voxel_sizes:
        pool = _frames(model, max(batches), vs, cfg)
        for b in batches:
            pts, mask = pool.points[:b], pool.mask[:b]
            n = int(mask.sum(1).max())
            pts, mask, init = pts[:, :n].contiguous(), mask[:, :n].contiguous(), pool.init[:b]
            (pose, _, info), t = _timed(lambda p=pts, m=mask, i=init: ecm(model, p, m, i, config=ecm_cfg), dev, cfg)
            kt = model.keypoints(pool.truth[:b])
            err = _keypoint_error_mm(model, pose, kt)
            err0 = _keypoint_error_mm(model, init, kt)
            rows.append(
                {
                    "method": method,
                    "voxel_size_mm": vs * 1e3,
                    "batch": b,
                    "voxels_per_frame": mask.sum(1).float().mean().item(),
                }
                | _per_frame(t, b)
                | {
                    "iterations_mean": info.iterations.float().mean().item(),
                    "converged_frac": info.converged.float().mean().item(),
                    "init_err_mm": err0.mean().item(),
                    "kp_err_mm": err.mean().item(),
                    "kp_err_mm_max": err.max().item(),
                }
            )
    return rows


def _frames(model: HandModel, batch: int, voxel_size: float, cfg: BenchConfig) -> Frames:
    return benchmark_frames(
        model, batch, voxel_size, cfg.seed, cfg.perturbation, cfg.margin, cfg.palm_translation, cfg.palm_rotation
    )


# ---------------------------------------------------------------------------------------------- baseline
class ChamferFit:
    """The baseline's model: points fixed in each segment's frame, posed by pytorch-kinematics FK.

    The points are the voxel centres (``voxel_size`` apart) of the hand's filled cylinders at the rest pose,
    expressed in their segments' frames. :meth:`posed` maps them to the world for poses ``(B, 27)`` through
    ``model.chain.pk_chain.forward_kinematics_tensor`` and :func:`torchhand.hand.kinematics.palm_transform`,
    differentiably.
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
        self._frames = [model.chain.pk_chain.frame_to_idx[n] for n in SEGMENT_NAMES]

    def posed(self, pose: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """World points ``(B, M, 3)`` of the model points ``index (M,)`` (default all) at poses ``(B, 27)``."""
        T_chain = self.model.chain.pk_chain.forward_kinematics_tensor(pose[:, 6:]).transpose(0, 1)  # (B, F, 4, 4)
        T = palm_transform(pose)[:, None] @ T_chain[:, self._frames]  # (B, 16, 4, 4)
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


#: parameter scale of the Adam baseline: one unit is 0.1 m of palm translation, 1 rad of rotation or joint angle
_ADAM_SCALE = (0.1,) * 3 + (1.0,) * 24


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

    The optimised variable is ``z (B, 27)`` with ``pose = init + scale * z`` (:data:`_ADAM_SCALE`, so one
    learning rate suits metres and radians); after every step the joints are clamped into their limits
    (projected Adam). The learning rate decays by ``decay`` per step down to ``lr_floor * lr``. The loss is
    summed over frames, so every frame is its own problem (Adam is elementwise). The clock runs only during the
    optimisation steps (CUDA synchronised); the keypoint error is evaluated after every step outside it. Stops
    at ``steps``, at ``time_s`` seconds of optimisation or once every level of ``levels_mm`` is reached.
    """
    dev = frames.points.device
    scale = torch.tensor(_ADAM_SCALE, dtype=model.dtype, device=dev)
    kt = model.keypoints(frames.truth)
    init = frames.init
    z = torch.zeros_like(init, requires_grad=True)
    opt = torch.optim.Adam([z], lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: max(decay**k, lr_floor))
    g = torch.Generator().manual_seed(seed)
    levels = sorted(levels_mm, reverse=True)
    reached: dict[str, dict | None] = {_level_key(v): None for v in levels}
    curve = [{"step": 0, "time_s": 0.0, "kp_err_mm": _keypoint_error_mm(model, init, kt).mean().item()}]
    elapsed, step, loss = 0.0, 0, float("nan")
    while step < steps and elapsed < time_s:
        _sync(dev)
        t0 = time.perf_counter()
        total = chamfer.loss(init + scale * z, frames.points, frames.mask, points_per_step, g).sum()
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        sched.step()
        with torch.no_grad():
            pose = model.clamp(init + scale * z)
            z.copy_((pose - init) / scale)
        _sync(dev)
        elapsed += time.perf_counter() - t0
        step += 1
        with torch.no_grad():
            err = _keypoint_error_mm(model, pose, kt).mean().item()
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


def _level_key(v: float) -> str:
    return f"{v:.3g}"


def ecm_curve(model: HandModel, frames: Frames, iters: Sequence[int], cfg: BenchConfig) -> list[dict]:
    """ECM's keypoint error (mean over frames) and median wall time when capped at each of ``iters`` iterations.

    ECM is deterministic, so the run capped at ``k`` iterations is the first ``k`` iterations of the full one;
    its time is that of a whole call stopped there (set-up included). The last cap is ``ECMConfig``'s default.
    """
    dev = frames.points.device
    kt = model.keypoints(frames.truth)
    out = [{"max_iters": 0, "time_s": 0.0, "kp_err_mm": _keypoint_error_mm(model, frames.init, kt).mean().item()}]
    for k in iters:
        c = ECMConfig(max_iters=k)
        (pose, _, info), t = _timed(lambda c=c: ecm(model, frames.points, frames.mask, frames.init, config=c), dev, cfg)
        out.append(
            {
                "max_iters": k,
                "iterations_mean": info.iterations.float().mean().item(),
                "time_s": t["median"],
                "time_s_iqr": t["iqr"],
                "kp_err_mm": _keypoint_error_mm(model, pose, kt).mean().item(),
            }
        )
    return out


def adam_baseline(
    device: str | torch.device = "cpu",
    frames: int = 8,
    voxel_size: float = 0.004,
    lrs: Sequence[float] = (3e-3, 1e-2, 3e-2),
    steps: int = 2000,
    time_s: float = 60.0,
    points: int = 1000,
    ecm_iters: Sequence[int] = (1, 2, 3, 4, 6, 8, 12, 16, 24, 30),
    config: BenchConfig | None = None,
) -> dict:
    """ECM (exact) and the Adam + Chamfer baseline on the same ``frames`` frames, voxels and starting poses.

    The target is ``max(1.1 * ECM's final mean keypoint error, 2 mm)``; further levels (3, 2, 1 mm and ECM's own
    error + 10%) are reported too. For each method and level: the wall time (and ECM iterations / Adam steps)
    to first reach it, or ``None`` when Adam does not within its budget (``steps`` or ``time_s`` seconds per
    learning rate). Adam runs once per learning rate in ``lrs``; the one that reaches the target soonest (else
    the lowest final error) is reported as ``adam``, all of them under ``adam_runs``.
    """
    cfg = config or BenchConfig()
    dev = _check_device(device)
    model = HandModel().to(dev)
    fr = _frames(model, frames, voxel_size, cfg)
    curve = ecm_curve(model, fr, ecm_iters, cfg)
    ecm_err = curve[-1]["kp_err_mm"]
    target = max(1.1 * ecm_err, 2.0)
    levels = sorted({3.0, 2.0, 1.0, round(1.1 * ecm_err, 3), round(target, 3)}, reverse=True)
    chamfer = ChamferFit(model)
    runs = [adam_fit(model, fr, lr, steps, time_s, levels, chamfer, points, cfg.seed) for lr in lrs]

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
        "frames": frames,
        "voxel_size_mm": voxel_size * 1e3,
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
            "budget": {"steps": steps, "time_s": time_s, "points_per_step": points},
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


# ---------------------------------------------------------------------------------------------- run
def run(config: BenchConfig | None = None, json_path: str | os.PathLike | None = None, out_dir=None) -> dict:
    """The whole benchmark: carving, tracking (exact, paper subset) and the baseline; tables printed.

    Writes the result as JSON (with machine, versions, commit) to ``json_path``, by default
    ``out_dir/bench_<device>.json`` when ``out_dir`` is given; with ``out_dir`` also a plot of keypoint error
    against time for ECM and Adam (``bench_<device>_baseline.png``). Returns the result dict.
    """
    cfg = config or BenchConfig()
    dev = _check_device(cfg.device)
    threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _run(cfg, dev, json_path, out_dir)
    finally:
        torch.set_num_threads(threads)


def _run(cfg: BenchConfig, dev: torch.device, json_path, out_dir) -> dict:
    t_start = time.perf_counter()
    calib_before = _calibration_ms(dev)
    carving = []
    for grid in cfg.carve_grids:
        carving += bench_carving(dev, cfg.carve_batches, grid, cfg.cameras, cfg.resolution, cfg)
    tracking = bench_tracking(dev, cfg.track_batches, cfg.voxel_sizes, "exact", cfg)
    tracking += bench_tracking(dev, cfg.paper_batches, (cfg.paper_voxel_size,), "paper", cfg)
    baseline = adam_baseline(
        dev, cfg.baseline_frames, cfg.baseline_voxel_size, cfg.adam_lrs, cfg.adam_steps, cfg.adam_time_s,
        cfg.chamfer_points, cfg.ecm_iters, cfg,
    )  # fmt: skip
    result = {
        "benchmark": "bench",
        "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
        "dtype": "float32",
        "quick": cfg.quick,
        "config": dataclasses.asdict(cfg),
        "calibration_ms_before_after": [calib_before, _calibration_ms(dev)],
        "carving": carving,
        "tracking": tracking,
        "baseline": baseline,
    }
    result["wall_s"] = time.perf_counter() - t_start
    _print(result)
    if json_path is None and out_dir is not None:
        json_path = Path(out_dir) / f"bench_{dev.type}.json"
    if json_path is not None:
        write_json(json_path, result)
        print(f"wrote {json_path}")
    if out_dir is not None:
        png = Path(out_dir) / f"bench_{dev.type}_baseline.png"
        plot_baseline(baseline, png)
        print(f"wrote {png}")
    return result


def _print(result: dict) -> None:
    c = result["config"]
    cal = result["calibration_ms_before_after"]
    print(
        f"# torchhand bench on {result['device_name']} ({result['dtype']}, medians; calibration x*x+x on 2^19 "
        f"floats {cal[0]:.3f} ms before, {cal[1]:.3f} ms after)"
    )
    cols = ["grid", "batch", "voxels_per_frame", "occupied_per_frame", "ms_per_frame", "ms_per_frame_iqr",
            "frames_per_s", "repeats"]  # fmt: skip
    print_table(result["carving"], cols, title=f"\ncarving: {c['cameras']} cameras x {c['resolution']}^2 px")
    cols = ["method", "voxel_size_mm", "batch", "voxels_per_frame", "ms_per_frame", "ms_per_frame_iqr", "frames_per_s",
            "iterations_mean", "converged_frac", "init_err_mm", "kp_err_mm", "kp_err_mm_max"]  # fmt: skip
    print_table(result["tracking"], cols, title="\ntracking: one ECM fit per frame (ECMConfig defaults)")
    b = result["baseline"]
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


def plot_baseline(baseline: dict, path: str | os.PathLike) -> None:
    """Keypoint error against wall time for ECM and every Adam run, log-log, with the target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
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
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
