"""Suite ``refiner``: HandRefiner throughput, the ECM iteration's compile speed-up, graph memory per backward mode.

Workload: ``batch`` poses of the default hand (float32; joint angles uniform within the limits shrunk by 0.1
rad, palm rotated by up to about 30 degrees, CPU generator seeded with ``seed``), their filled-cylinder voxels at
``voxel_size`` and rough starts (every joint angle and palm rotation parameter off by ``start_angle`` rad, every
palm coordinate by ``start_offset`` m).

- ``throughput``: :class:`~torchhand.nn.HandRefiner` (``backward="none"``, its default coarse-to-fine settings)
  on the whole batch, frames per second, convergence and mean keypoint error; eager, and with the refiner's
  forward under ``torch.compile`` when ``compile_refiner`` (graph breaks allowed: the ECM loop's per-frame
  convergence and batch compaction are data-dependent), the compile time reported apart.
- ``ecm_step``: one ECM iteration (:func:`~torchhand.estimate.em.ecm_step`: E-step, weight update, one damped
  Gauss-Newton step of the exact M-step) at ``step_batch`` frames, eager against ``torch.compile(fullgraph=True)``
  (value checks off), with the compile time; the two are timed in alternation (``rounds`` pairs, the speed-up is
  the median of the pairs' ratios; also the ratio of the two minima, the least disturbed calls), so a change of
  the machine's load hits both. Target (issue 11): >= 1.5x (judged on the median ratio).
- ``backward``: per mode (``none``, ``implicit`` exact and Gauss-Newton, ``unroll`` with 1 and 3 steps) on
  ``mode_batch`` frames: the bytes autograd saves for backward per frame
  (:func:`torchhand.nn.memory.saved_tensor_bytes`, exact, independent of other processes), forward and backward
  time per frame, and for the Gauss-Newton Hessian the relative error of its gradient (of the refined joint
  angles' sum w.r.t. the start) against the exact one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import ClassVar

import torch

from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import TimingConfig, check_device, measure, print_table, print_targets, sync, timed_once
from torchhand.errors import value_checks
from torchhand.estimate.em import ECMConfig, ecm_step
from torchhand.estimate.likelihood import initial_log_weights
from torchhand.estimate.mixture import outlier_log_density, voxel_features
from torchhand.hand.model import HandModel
from torchhand.layout import JOINTS, PALM_R, PALM_T
from torchhand.nn.memory import saved_tensor_bytes
from torchhand.nn.refiner import HandRefiner
from torchhand.observe import voxels

__all__ = ["RefinerBenchConfig", "run", "show", "SUITE", "TARGET_STEP_SPEEDUP"]

TARGET_STEP_SPEEDUP = 1.5
#: one warm-up call, one timed call
ONE_CALL = TimingConfig(budget_s=1e-6, min_repeats=1, max_repeats=1, warmup=1)


@dataclass
class RefinerBenchConfig(SuiteConfig):
    """Settings of the ``refiner`` suite (see the module doc); ``compile_step=False`` times the ECM iteration
    eager only (compiling it takes minutes on a small CPU); ``throughput_timing``: the refiner's calls at the
    full batch take minutes on a small CPU, so by default one warm-up call and one timed call."""

    batch: int = 256
    step_batch: int = 64
    mode_batch: int = 8
    voxel_size: float = 0.006
    start_angle: float = 0.05
    start_offset: float = 0.01
    seed: int = 0
    compile_refiner: bool = False
    compile_step: bool = True
    rounds: int = 7
    throughput_timing: TimingConfig = field(default_factory=lambda: ONE_CALL)

    QUICK: ClassVar[dict] = {"batch": 8, "step_batch": 8, "mode_batch": 2, "rounds": 3}

    def __post_init__(self) -> None:
        check_positive(self, ints=("batch", "step_batch", "mode_batch", "rounds"), floats=("voxel_size",))


def _workload(model: HandModel, n: int, config: RefinerBenchConfig):
    g = torch.Generator().manual_seed(config.seed)
    truth = model.random_pose(n, generator=g, margin=0.1).cpu()
    truth[:, PALM_R] = 0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64).to(truth.dtype)
    truth[:, PALM_T] = 0.02 * torch.randn(n, 3, generator=g, dtype=torch.float64).to(truth.dtype)
    truth = truth.to(model.device)
    s, e, r, seg = model.cylinders(truth)
    points, mask, _ = voxels.fill_cylinders(s, e, r, seg, config.voxel_size)
    start = truth + config.start_angle
    start[:, PALM_T] = truth[:, PALM_T] + config.start_offset
    return truth, points, mask, model.clamp(start)


def _kp_err_mm(model, pose, truth):
    return ((model.keypoints(pose) - model.keypoints(truth)).norm(dim=-1).mean(-1) * 1e3).detach()


def _throughput(model, config, dev) -> list[dict]:
    truth, points, mask, start = _workload(model, config.batch, config)
    refiner = HandRefiner(model)
    rows = []
    variants = [("eager", refiner)]
    compile_s = None
    if config.compile_refiner:
        variants.append(("torch.compile", torch.compile(refiner, dynamic=True)))
    for name, fn in variants:
        with value_checks(name == "eager"):
            if name != "eager":
                t0 = time.perf_counter()
                fn(points, mask, init_pose=start)
                sync(dev)
                compile_s = time.perf_counter() - t0
            out, t = measure(lambda: fn(points, mask, init_pose=start), dev, config.throughput_timing)  # noqa: B023
        err = _kp_err_mm(model, out.pose, truth)
        rows.append({
            "mode": name, "batch": config.batch, "voxels": int(mask.sum(1).float().mean()),
            "frames_per_s": config.batch / t["median"], "call_s": t["median"], "call_s_iqr": t["iqr"],
            "repeats": t["repeats"], "compile_s": compile_s if name != "eager" else None,
            "converged": out.converged.float().mean().item(), "mean_err_mm": err.mean().item(),
            "frac_below_5mm": (err < 5).float().mean().item(),
        })  # fmt: skip
    return rows


def _ecm_step(model, config, dev) -> dict:
    truth, points, mask, start = _workload(model, config.step_batch, config)
    centre = (points * mask[..., None]).sum(1) / mask.sum(1, keepdim=True)
    pts = (points - centre[:, None]) * mask[..., None]
    feats, olog = voxel_features(pts), outlier_log_density(pts, mask)
    lw = initial_log_weights(model, config.step_batch, True)
    x = start.clone()
    x[:, PALM_T] -= centre
    cfg = ECMConfig()

    def eager():
        return ecm_step(model, feats, mask, x, lw, x, olog, cfg)

    with value_checks(False):
        compiled, compile_s = None, None
        if config.compile_step:
            torch._dynamo.reset()
            compiled = torch.compile(lambda: ecm_step(model, feats, mask, x, lw, x, olog, cfg), fullgraph=True)
            t0 = time.perf_counter()
            compiled()
            sync(dev)
            compile_s = time.perf_counter() - t0
        variants = [eager] if compiled is None else [eager, compiled]
        for _ in range(config.timing.warmup):
            for fn in variants:
                fn()
        pairs = []
        for _ in range(config.rounds):
            pairs.append([timed_once(fn, dev)[1] for fn in variants])
        diff = None if compiled is None else (compiled()[0] - eager()[0]).abs().max().item()
    te_all = torch.tensor([p[0] for p in pairs], dtype=torch.float64)
    row = {"batch": config.step_batch, "voxels": int(mask.sum(1).float().mean()),
           "eager_ms": te_all.median().item() * 1e3, "compiled_ms": None, "speedup": None, "speedup_min": None,
           "speedup_max": None, "eager_min_ms": te_all.min().item() * 1e3, "compiled_min_ms": None,
           "speedup_of_minima": None, "compile_s": compile_s, "max_pose_diff": diff, "rounds": len(pairs)}  # fmt: skip
    if compiled is not None:
        tc_all = torch.tensor([p[1] for p in pairs], dtype=torch.float64)
        ratio = te_all / tc_all
        row.update(compiled_ms=tc_all.median().item() * 1e3, speedup=ratio.median().item(),
                   speedup_min=ratio.min().item(), speedup_max=ratio.max().item(),
                   eager_min_ms=te_all.min().item() * 1e3, compiled_min_ms=tc_all.min().item() * 1e3,
                   speedup_of_minima=(te_all.min() / tc_all.min()).item())  # fmt: skip
    return row


def _modes(model, config, dev) -> tuple[list[dict], dict]:
    truth, points, mask, start = _workload(model, config.mode_batch, config)
    B = config.mode_batch
    plans = [("none", {}), ("implicit", {}), ("implicit", {"hessian": "gauss-newton"}),
             ("unroll", {"unroll_steps": 1}), ("unroll", {"unroll_steps": 3})]  # fmt: skip
    rows, grads = [], {}
    for mode, kw in plans:
        refiner = HandRefiner(model, backward=mode, **kw)
        x0 = start.clone().requires_grad_(mode != "none")
        t0 = time.perf_counter()
        out, nbytes = saved_tensor_bytes(lambda: refiner(points, mask, init_pose=x0))  # noqa: B023
        sync(dev)
        t_fwd = time.perf_counter() - t0
        t_bwd = None
        if mode != "none":
            t0 = time.perf_counter()
            (g,) = torch.autograd.grad(out.pose[:, JOINTS].sum(), x0)
            sync(dev)
            t_bwd = time.perf_counter() - t0
            grads[(mode, kw.get("hessian"))] = g
        label = mode + "".join(f" {k}={v}" for k, v in kw.items())
        rows.append({"mode": label, "batch": B, "graph_bytes_per_frame": nbytes / B,
                     "forward_s_per_frame": t_fwd / B, "backward_s_per_frame": None if t_bwd is None else t_bwd / B,
                     "converged": out.converged.float().mean().item(),
                     "mean_err_mm": _kp_err_mm(model, out.pose, truth).mean().item()})  # fmt: skip
    exact, gn = grads[("implicit", None)], grads[("implicit", "gauss-newton")]
    rel = (gn - exact).norm(dim=-1) / exact.norm(dim=-1).clamp(min=1e-30)
    gn_error = {"median": rel.median().item(), "max": rel.max().item(), "frames": B}
    return rows, gn_error


def run(config: RefinerBenchConfig) -> dict:
    """The three workloads of the module doc on the default hand in float32."""
    dev = check_device(config.device)
    model = HandModel().to(dev)
    throughput = _throughput(model, config, dev)
    step = _ecm_step(model, config, dev)
    modes, gn_error = _modes(model, config, dev)
    key = f"ecm_step_compile_speedup>={TARGET_STEP_SPEEDUP:g}"
    targets = {key: "not measured (compile_step=False)" if step["speedup"] is None
               else step["speedup"] >= TARGET_STEP_SPEEDUP}  # fmt: skip
    return {"dtype": "float32", "throughput": throughput, "ecm_step": [step], "backward": modes,
            "gauss_newton_gradient_error": gn_error, "targets": targets}  # fmt: skip


def show(result: dict) -> None:
    cols = ["mode", "batch", "voxels", "frames_per_s", "call_s", "call_s_iqr", "repeats", "compile_s", "converged",
            "mean_err_mm", "frac_below_5mm"]  # fmt: skip
    print_table(result["throughput"], cols, title="\nrefiner throughput (backward='none', rough starts)")
    cols = ["batch", "voxels", "eager_ms", "compiled_ms", "speedup", "speedup_min", "speedup_max", "eager_min_ms",
            "compiled_min_ms", "speedup_of_minima", "compile_s", "max_pose_diff", "rounds"]  # fmt: skip
    print_table(result["ecm_step"], cols, title="\none ECM iteration (ecm_step): eager vs torch.compile(fullgraph)")
    cols = ["mode", "batch", "graph_bytes_per_frame", "forward_s_per_frame", "backward_s_per_frame", "converged",
            "mean_err_mm"]  # fmt: skip
    print_table(result["backward"], cols, title="\nbackward modes: graph memory and time per frame")
    e = result["gauss_newton_gradient_error"]
    print(f"Gauss-Newton Hessian: relative gradient error median {e['median']:.3g}, max {e['max']:.3g} "
          f"({e['frames']} frames)")  # fmt: skip
    print_targets(result["targets"], "targets (issue 11)")


SUITE = Suite("refiner", "HandRefiner throughput, ECM-iteration compile speed-up, graph memory per backward mode",
              RefinerBenchConfig, run, show)  # fmt: skip
