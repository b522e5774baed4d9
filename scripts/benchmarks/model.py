"""Suite ``model``: keypoints, keypoints with their Jacobian, batched inverse kinematics against batch size, and
eager against compiled keypoints and Gaussians.

Workload per batch size ``B``: ``B`` random in-limit poses (CPU generator seeded with ``B``; palm translation
std 0.1 m, rotation std 0.5 rad) moved to the device; timed :meth:`HandModel.keypoints`,
:meth:`HandModel.keypoint_jacobian` and :meth:`HandModel.fit_keypoints` of their keypoints from the rest pose
with the palm at the keypoints' centroid. IK accuracy: the fraction of targets fitted to below 0.5 mm mean
keypoint error, and the median error. Noisy IK (``fit_noisy_*``): :meth:`HandModel.fit_keypoints` with its
defaults (the palm placed by :meth:`HandModel.place_palm`) on the same keypoints plus Gaussian noise of
``keypoint_noise`` (3 mm; CPU generator seeded with ``B + 1``), which no pose fits exactly: its time, mean
iterations, converged fraction and mean RMS residual.

Eager against compiled (``compiled`` rows; left out of ``quick`` runs, whose budget a compilation exceeds): per
batch size in ``compile_batches`` (64 and 256) and for :meth:`HandModel.keypoints` and
:meth:`HandModel.gaussians`, in one run side by side, all with value checks off (the finiteness check reads
data; ``torch.compile(fullgraph=True)`` needs it off): eager with the native chain (what the model runs), eager
with pytorch-kinematics' kernel (``backend="pk"``), and ``torch.compile(fullgraph=True, dynamic=False)`` of the
native model, compiled once per function and batch size (``compile_s``: the first call, compilation included),
its largest deviation from eager and its speed-up. The three are timed in interleaved rounds (one call of each
in turn, 10 to 200 rounds within the timing budget), median and min, so that a neighbour's load on a shared
machine falls on all three alike.

Targets (reported, not asserted; at ``B = 1024``): keypoints with their Jacobian <= 30 ms, ``fit_keypoints``
<= 1 s, >= 95% of the targets fitted below 0.5 mm; noisy ``fit_keypoints`` <= 1 s with every set converged.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import torch

from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import check_device, measure, print_table, print_targets, timed_once
from torchhand.errors import value_checks
from torchhand.eval.metrics import mean_keypoint_error
from torchhand.hand.model import HandModel
from torchhand.layout import PALM_R, PALM_T

__all__ = ["ModelBenchConfig", "run", "show", "SUITE"]

#: the batch size the targets are stated for
TARGET_BATCH = 1024
#: bounds on the interleaved rounds of the eager-against-compiled rows (the timing budget sizes them)
COMPILE_REPEATS = (10, 200)


@dataclass
class ModelBenchConfig(SuiteConfig):
    """Settings of the ``model`` suite: ``batches`` (poses per call); ``compile_batches`` (poses per call of the
    eager-against-compiled rows, none in ``quick`` runs); ``palm_translation`` (m) and
    ``palm_rotation`` (rad), the std of the random palm placement; ``keypoint_noise`` (m), the std of the noise
    on the noisy IK's keypoints."""

    batches: tuple[int, ...] = (1, 64, TARGET_BATCH)
    compile_batches: tuple[int, ...] = (64, 256)
    palm_translation: float = 0.1
    palm_rotation: float = 0.5
    keypoint_noise: float = 0.003

    QUICK: ClassVar[dict] = {"batches": (1, 64)}

    def __post_init__(self) -> None:
        ints = ("batches", "compile_batches") if self.compile_batches else ("batches",)  # () skips the compiled rows
        check_positive(self, ints=ints, floats=("palm_translation", "palm_rotation", "keypoint_noise"))


def _poses(model: HandModel, batch: int, config: ModelBenchConfig) -> torch.Tensor:
    g = torch.Generator().manual_seed(batch)
    pose = model.random_pose(batch, generator=g).cpu()
    pose[:, PALM_T] = torch.randn(batch, 3, generator=g) * config.palm_translation
    pose[:, PALM_R] = torch.randn(batch, 3, generator=g) * config.palm_rotation
    return pose.to(model.device)


def run(config: ModelBenchConfig) -> dict:
    """Rows per batch size (ms per call, IK iterations and accuracy) and the targets (``None``: not measured)."""
    dev = check_device(config.device)
    model = HandModel().to(dev)
    rows = []
    for B in config.batches:
        pose = _poses(model, B, config)
        _, t_kp = measure(lambda p=pose: model.keypoints(p), dev, config.timing)
        _, t_jac = measure(lambda p=pose: model.keypoint_jacobian(p), dev, config.timing)
        target = model.keypoints(pose)
        init = model.rest_pose(B)
        init[:, PALM_T] = target.mean(1)
        (fit, info), t_ik = measure(
            lambda t=target, i=init: model.fit_keypoints(t, init=i, return_info=True), dev, config.timing
        )
        err = mean_keypoint_error(model.keypoints(fit), target) * 1e3
        g = torch.Generator().manual_seed(B + 1)
        noisy = target + config.keypoint_noise * torch.randn(target.shape, generator=g).to(target)
        (fit_n, info_n), t_noisy = measure(lambda t=noisy: model.fit_keypoints(t, return_info=True), dev, config.timing)
        rms_n = ((model.keypoints(fit_n) - noisy) ** 2).sum(-1).mean(-1).sqrt() * 1e3
        rows.append(
            {
                "batch": B,
                "keypoints_ms": t_kp["median"] * 1e3,
                "keypoints_ms_iqr": t_kp["iqr"] * 1e3,
                "kp+jacobian_ms": t_jac["median"] * 1e3,
                "kp+jacobian_ms_iqr": t_jac["iqr"] * 1e3,
                "fit_keypoints_ms": t_ik["median"] * 1e3,
                "fit_keypoints_ms_iqr": t_ik["iqr"] * 1e3,
                "repeats": min(t_kp["repeats"], t_jac["repeats"], t_ik["repeats"]),
                "ik_iters_mean": info.iterations.float().mean().item(),
                "ik_frac_below_0.5mm": (err < 0.5).float().mean().item(),
                "ik_err_mm_median": err.median().item(),
                "fit_noisy_ms": t_noisy["median"] * 1e3,
                "fit_noisy_ms_iqr": t_noisy["iqr"] * 1e3,
                "fit_noisy_iters_mean": info_n.iterations.float().mean().item(),
                "fit_noisy_converged": info_n.converged.float().mean().item(),
                "fit_noisy_rms_mm": rms_n.mean().item(),
            }
        )
    big = next((r for r in rows if r["batch"] == TARGET_BATCH), None)
    targets = {
        f"kp+jacobian_{TARGET_BATCH}_ms<=30": None if big is None else big["kp+jacobian_ms"] <= 30,
        f"fit_keypoints_{TARGET_BATCH}_ms<=1000": None if big is None else big["fit_keypoints_ms"] <= 1000,
        "ik_frac_below_0.5mm>=0.95": None if big is None else big["ik_frac_below_0.5mm"] >= 0.95,
        f"fit_keypoints_noisy_{TARGET_BATCH}_ms<=1000": None if big is None else big["fit_noisy_ms"] <= 1000,
        "fit_noisy_converged==1": None if big is None else big["fit_noisy_converged"] == 1.0,
    }
    compiled = [] if config.quick else _compiled_rows(model, config, dev)
    return {"dtype": str(model.dtype).removeprefix("torch."), "rows": rows, "compiled": compiled, "targets": targets}


def _interleaved(fns: dict, device, repeats: int) -> dict[str, dict[str, float]]:
    """Median, IQR and min (seconds) of each of ``fns`` (name -> callable) over ``repeats`` rounds that call
    them in turn, so that a neighbour's burst of load falls on all of them alike (after one warm-up round)."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for r in range(repeats + 1):
        for name, fn in fns.items():
            _, t = timed_once(fn, device)
            if r:
                times[name].append(t)
    out = {}
    for name, ts in times.items():
        q = statistics.quantiles(ts, n=4, method="inclusive") if len(ts) >= 2 else [ts[0]] * 3
        out[name] = {"median": statistics.median(ts), "iqr": q[2] - q[0], "min": min(ts)}
    return out


def _compiled_rows(model: HandModel, config: ModelBenchConfig, dev: torch.device) -> list[dict]:
    """Eager (native and pytorch-kinematics chains) against ``torch.compile(fullgraph=True)``, value checks off."""
    pk_model = HandModel(backend="pk").to(dev)
    rows = []
    with value_checks(False):
        for B in config.compile_batches:
            pose = _poses(model, B, config)
            for name in ("keypoints", "gaussians"):
                eager, eager_pk = getattr(model, name), getattr(pk_model, name)
                fn = torch.compile(eager, fullgraph=True, dynamic=False)
                out_c, t_compile = timed_once(lambda f=fn, p=pose: f(p), dev)
                out_e, t_first = timed_once(lambda f=eager, p=pose: f(p), dev)
                repeats = int(min(COMPILE_REPEATS[1], max(COMPILE_REPEATS[0], config.timing.budget_s // t_first)))
                fns = {"eager": partial(eager, pose), "pk": partial(eager_pk, pose), "compiled": partial(fn, pose)}
                t = _interleaved(fns, dev, repeats)
                outs_c = out_c if isinstance(out_c, tuple) else (out_c,)
                outs_e = out_e if isinstance(out_e, tuple) else (out_e,)
                rows.append(
                    {
                        "batch": B,
                        "function": name,
                        "eager_ms": t["eager"]["median"] * 1e3,
                        "eager_ms_iqr": t["eager"]["iqr"] * 1e3,
                        "eager_ms_min": t["eager"]["min"] * 1e3,
                        "eager_pk_ms": t["pk"]["median"] * 1e3,
                        "eager_pk_ms_min": t["pk"]["min"] * 1e3,
                        "compiled_ms": t["compiled"]["median"] * 1e3,
                        "compiled_ms_iqr": t["compiled"]["iqr"] * 1e3,
                        "compiled_ms_min": t["compiled"]["min"] * 1e3,
                        "speedup": t["eager"]["median"] / t["compiled"]["median"],
                        "speedup_min": t["eager"]["min"] / t["compiled"]["min"],
                        "compile_s": t_compile,
                        "max_abs_diff": max((a - b).abs().max().item() for a, b in zip(outs_c, outs_e)),
                        "repeats": repeats,
                    }
                )
    return rows


def show(result: dict) -> None:
    cols = ["batch", "keypoints_ms", "kp+jacobian_ms", "fit_keypoints_ms", "fit_keypoints_ms_iqr", "repeats",
            "ik_iters_mean", "ik_frac_below_0.5mm", "ik_err_mm_median", "fit_noisy_ms", "fit_noisy_iters_mean",
            "fit_noisy_converged", "fit_noisy_rms_mm"]  # fmt: skip
    print_table(result["rows"], cols, title=f"\nhand model ({result['dtype']}, medians per call)")
    if result.get("compiled"):
        cols = ["batch", "function", "eager_ms", "eager_ms_min", "eager_pk_ms", "eager_pk_ms_min", "compiled_ms",
                "compiled_ms_min", "speedup", "speedup_min", "compile_s", "max_abs_diff", "repeats"]  # fmt: skip
        print_table(result["compiled"], cols, title="\neager against torch.compile(fullgraph=True), value checks off")
    print_targets(result["targets"], f"targets (batch {TARGET_BATCH})")


SUITE = Suite("model", "keypoints, their Jacobian and inverse kinematics against batch size; eager vs compiled",
              ModelBenchConfig, run, show)  # fmt: skip
