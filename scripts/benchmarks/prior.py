"""Suite ``prior``: the pose prior's interpenetration, throughput and rejection rate against uniform angles.

Workload: ``samples`` poses from :class:`~torchhand.hand.prior.PosePrior` of the default hand (CPU generator
seeded with ``seed``, orientation uniform over SO(3)) and as many from independent uniform joint angles
(:meth:`HandModel.random_pose`, seeded with ``seed + 1``). For each, the fraction of poses whose worst
inter-digit penetration (:func:`~torchhand.hand.prior.overlap`, the sampler's own check) exceeds 2 mm and 1 cm,
and the 99th percentile of the penetration depth. The prior's sampling is timed (a call drawing all
``samples``, rejection included: samples per second) and its :class:`~torchhand.hand.prior.SampleInfo` gives
the rejection rate (rejected draws per draw) and the rounds of redrawing.

Target (issue 10, reported, not asserted): < 1% of the prior's samples beyond 2 mm (uniform angles: about 18%
beyond 1 cm). With ``out_dir``, histograms of each of the 21 joint angles (prior and uniform, within the joint
limits) are drawn to ``bench_<device>_prior_joints.png``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch

from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import check_device, measure, print_table, print_targets
from torchhand.hand.model import HandModel
from torchhand.hand.prior import OVERLAP_TOLERANCE, PosePrior, overlap
from torchhand.layout import JOINT_NAMES, JOINTS, NUM_JOINTS

__all__ = ["PriorBenchConfig", "run", "show", "plot_joint_histograms", "SUITE"]

TARGET_FRACTION = 0.01


@dataclass
class PriorBenchConfig(SuiteConfig):
    """Settings of the ``prior`` suite: ``samples`` per sampler, ``seed``, ``tolerance`` (m) of the prior's
    rejection, ``max_rounds`` of redrawing, ``bins`` of the histograms."""

    samples: int = 10_000
    seed: int = 0
    tolerance: float = OVERLAP_TOLERANCE
    max_rounds: int = 50
    bins: int = 40

    QUICK: ClassVar[dict] = {"samples": 500}

    def __post_init__(self) -> None:
        check_positive(self, ints=("samples", "max_rounds", "bins"), floats=("tolerance",))


def _overlap_row(name: str, model: HandModel, poses: torch.Tensor) -> dict:
    with torch.no_grad():
        depth = overlap(model, poses).cpu().double()
    return {
        "sampler": name,
        "samples": int(depth.numel()),
        "frac_overlap_gt_2mm": (depth > 0.002).double().mean().item(),
        "frac_overlap_gt_1cm": (depth > 0.01).double().mean().item(),
        "overlap_p99_mm": torch.quantile(depth, 0.99).item() * 1e3,
        "overlap_max_mm": depth.max().item() * 1e3,
    }


def plot_joint_histograms(model: HandModel, poses: dict[str, torch.Tensor], path, bins: int = 40) -> Path:
    """Histograms of the 21 joint angles (degrees) of each ``{label: poses (N, 27)}`` set, one subplot each."""
    from torchhand.eval.plots import new_figure, save_figure

    lo = model.lower[JOINTS].detach().cpu().double().rad2deg()
    hi = model.upper[JOINTS].detach().cpu().double().rad2deg()
    fig = new_figure(18, 14)
    axes = fig.subplots(5, 5).ravel()  # 21 used: the thumb's 5 joints, then 4 per finger
    for j in range(NUM_JOINTS):
        ax = axes[j]
        edges = torch.linspace(lo[j].item(), hi[j].item(), bins + 1).numpy()
        for label, p in poses.items():
            x = p[:, JOINTS][:, j].detach().cpu().double().rad2deg().numpy()
            ax.hist(x, bins=edges, histtype="step", density=True, label=label)
        ax.set_title(JOINT_NAMES[j], fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in axes[NUM_JOINTS:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7)
    fig.suptitle("joint angles (degrees, within the limits): pose prior vs independent uniform angles")
    fig.tight_layout()
    return save_figure(fig, path)


def run(config: PriorBenchConfig) -> dict:
    """Rows per sampler (overlap fractions), the prior's throughput and rejection rate, the target, the plot."""
    dev = check_device(config.device)
    model = HandModel().to(dev)
    prior = PosePrior(model)

    def draw():
        g = torch.Generator().manual_seed(config.seed)
        return prior.sample(config.samples, g, tolerance=config.tolerance, max_rounds=config.max_rounds,
                            return_info=True)  # fmt: skip

    (poses, info), t = measure(draw, dev, config.timing)
    uniform = model.random_pose(config.samples, generator=torch.Generator().manual_seed(config.seed + 1))
    rows = [_overlap_row("prior", model, poses), _overlap_row("uniform", model, uniform)]
    sampling = {
        "samples": config.samples,
        "samples_per_s": config.samples / t["median"],
        "call_s": t["median"],
        "call_s_iqr": t["iqr"],
        "repeats": t["repeats"],
        "rejected": info.rejected,
        "rejection_rate": info.rejection_rate,
        "rounds": info.rounds,
        "remaining": info.remaining,
    }
    targets = {f"prior_frac_overlap_gt_2mm<{TARGET_FRACTION:g}": rows[0]["frac_overlap_gt_2mm"] < TARGET_FRACTION}
    plot = None
    if config.out_dir is not None:
        path = Path(config.out_dir) / f"bench_{dev.type}_prior_joints.png"
        plot = str(plot_joint_histograms(model, {"prior": poses, "uniform": uniform}, path, config.bins))
    return {"dtype": str(model.dtype).removeprefix("torch."), "rows": rows, "sampling": [sampling],
            "targets": targets, "plot": plot}  # fmt: skip


def show(result: dict) -> None:
    cols = ["sampler", "samples", "frac_overlap_gt_2mm", "frac_overlap_gt_1cm", "overlap_p99_mm", "overlap_max_mm"]
    print_table(result["rows"], cols, title="\npose prior: inter-digit penetration (the sampler's check)")
    cols = ["samples", "samples_per_s", "call_s", "call_s_iqr", "repeats", "rejected", "rejection_rate", "rounds",
            "remaining"]  # fmt: skip
    print_table(result["sampling"], cols, title="\npose prior: sampling (one call, rejection included)")
    if result["plot"] is not None:
        print(f"joint-angle histograms: {result['plot']}")
    print_targets(result["targets"], "targets (issue 10)")


SUITE = Suite("prior", "pose prior: inter-digit overlap vs uniform angles, sampling throughput, rejection rate",
              PriorBenchConfig, run, show)  # fmt: skip
