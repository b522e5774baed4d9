"""Suite ``model``: keypoints, keypoints with their Jacobian, and batched inverse kinematics against batch size.

Workload per batch size ``B``: ``B`` random in-limit poses (CPU generator seeded with ``B``; palm translation
std 0.1 m, rotation std 0.5 rad) moved to the device; timed :meth:`HandModel.keypoints`,
:meth:`HandModel.keypoint_jacobian` and :meth:`HandModel.fit_keypoints` of their keypoints from the rest pose
with the palm at the keypoints' centroid. IK accuracy: the fraction of targets fitted to below 0.5 mm mean
keypoint error, and the median error. Noisy IK (``fit_noisy_*``): :meth:`HandModel.fit_keypoints` with its
defaults (the palm placed by :meth:`HandModel.place_palm`) on the same keypoints plus Gaussian noise of
``keypoint_noise`` (3 mm; CPU generator seeded with ``B + 1``), which no pose fits exactly: its time, mean
iterations, converged fraction and mean RMS residual.

Targets (reported, not asserted; at ``B = 1024``): keypoints with their Jacobian <= 30 ms, ``fit_keypoints``
<= 1 s, >= 95% of the targets fitted below 0.5 mm; noisy ``fit_keypoints`` <= 1 s with every set converged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from torchhand.bench.suite import Suite, SuiteConfig, check_positive
from torchhand.bench.timing import check_device, measure, print_table, print_targets
from torchhand.eval.metrics import mean_keypoint_error
from torchhand.hand.model import HandModel
from torchhand.layout import PALM_R, PALM_T

__all__ = ["ModelBenchConfig", "run", "show", "SUITE"]

#: the batch size the targets are stated for
TARGET_BATCH = 1024


@dataclass
class ModelBenchConfig(SuiteConfig):
    """Settings of the ``model`` suite: ``batches`` (poses per call); ``palm_translation`` (m) and
    ``palm_rotation`` (rad), the std of the random palm placement; ``keypoint_noise`` (m), the std of the noise
    on the noisy IK's keypoints."""

    batches: tuple[int, ...] = (1, 64, TARGET_BATCH)
    palm_translation: float = 0.1
    palm_rotation: float = 0.5
    keypoint_noise: float = 0.003

    QUICK: ClassVar[dict] = {"batches": (1, 64)}

    def __post_init__(self) -> None:
        check_positive(self, ints=("batches",), floats=("palm_translation", "palm_rotation", "keypoint_noise"))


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
    return {"dtype": str(model.dtype).removeprefix("torch."), "rows": rows, "targets": targets}


def show(result: dict) -> None:
    cols = ["batch", "keypoints_ms", "kp+jacobian_ms", "fit_keypoints_ms", "fit_keypoints_ms_iqr", "repeats",
            "ik_iters_mean", "ik_frac_below_0.5mm", "ik_err_mm_median", "fit_noisy_ms", "fit_noisy_iters_mean",
            "fit_noisy_converged", "fit_noisy_rms_mm"]  # fmt: skip
    print_table(result["rows"], cols, title=f"\nhand model ({result['dtype']}, medians per call)")
    print_targets(result["targets"], f"targets (batch {TARGET_BATCH})")


SUITE = Suite("model", "keypoints, their Jacobian and inverse kinematics against batch size",
              ModelBenchConfig, run, show)  # fmt: skip
