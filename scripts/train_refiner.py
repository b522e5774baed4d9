"""Train a point network to predict hand poses from voxels, refine them with torchhand.nn.HandRefiner, and compare
with a network trained with torchhand.nn.mixture_nll alone (no labels): the worked example of the learning layer.

Usage: python scripts/train_refiner.py [--out DIR] [--quick] [--threads N] [--train-samples S] [--test-samples S]
       [--epochs E] [--self-epochs E]
Writes DIR/results.json, DIR/train_refiner.png and DIR/networks.pt (atomically) and prints the results table;
the label sets are generated into DIR/labels_train and DIR/labels_test (a rerun reuses them). --quick is a smoke
run of seconds. docs/training.md walks through it. The steps of :func:`run`:

1. **Data**: a training and a held-out test set from the label generator (:func:`torchhand.generate.generate`,
   preset ``voxels``: filled-solid voxels at 3 mm, poses from the pose prior under uniform random orientations,
   the default right hand, distinct seeds), read with :class:`torchhand.data.LabelDataset` and a ``DataLoader``
   into memory once (``cache_points`` voxels per sample; each training step draws ``num_points`` of them anew).
2. **Canonical frame** (no labels): each cloud is centred on its mean and rotated into its principal axes
   (:func:`torchhand.nn.canonical_frame`), which leaves the network a narrow set of orientations instead of all
   of SO(3).
3. **Network** (:class:`PosePointNet`): a PointNet (shared per-point MLP, max and mean pooling, an MLP) and a
   :class:`torchhand.nn.PoseHead` that predicts, per hypothesis, the palm rotation (6D), the palm centre and the
   21 joint angles (a sigmoid into the joint limits), all in the canonical frame. It predicts the *pose*, not
   keypoints: the output is always a hand within its limits, the refiner starts from it without an inverse
   kinematics step, and the same head serves both losses (the self-supervised loss needs a pose). The head
   starts at the pose prior's mean joint angles with the hand's long axis on the cloud's longest one.
4. **Losses**: *supervised*, the mean keypoint distance (mm) of the predicted pose (differentiable forward
   kinematics) to the label keypoints (:func:`torchhand.nn.hypothesis_keypoint_error`); *self-supervised*,
   :func:`torchhand.nn.mixture_nll` of the voxels alone (per voxel, :func:`torchhand.nn.hypothesis_nll`; no pose,
   keypoint or other label is read), with ``hypotheses`` heads (one per sign flip of the principal axes) trained
   winner-takes-all (:func:`torchhand.nn.winner_takes_all`), the hypothesis of lowest NLL kept at test time.
5. **Evaluation** on the test set: the network alone, network + refiner (``refine_points`` voxels per frame), for
   both networks: mean keypoint error (mm), the fraction of frames below 5 mm, the refiner's convergence rate.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from torchhand.errors import TorchhandError
from torchhand.estimate.likelihood import OUTLIER_DENSITIES
from torchhand.hand.model import HandModel
from torchhand.nn import (
    PoseHead,
    PoseHypotheses,
    axis_flips,
    best_hypothesis,
    canonical_frame,
    hypothesis_keypoint_error,
    hypothesis_nll,
    to_canonical,
    winner_takes_all,
)

__all__ = [
    "TrainConfig",
    "PosePointNet",
    "load_set",
    "make_sets",
    "train_network",
    "predict",
    "refine",
    "frame_errors",
    "run",
    "format_table",
    "plot",
    "main",
]

#: rows of the results table, in order: (key, label)
VARIANTS = (
    ("supervised", "supervised network"),
    ("supervised_refined", "supervised network + HandRefiner"),
    ("self_supervised", "self-supervised network (mixture_nll only)"),
    ("self_supervised_refined", "self-supervised network + HandRefiner"),
)
#: the fraction-of-frames threshold (m)
THRESHOLD = 0.005


@dataclass
class TrainConfig:
    """Settings of :func:`run` (``quick()`` gives the smoke-run settings).

    Attributes:
        out: the output folder (labels, ``results.json``, ``train_refiner.png``).
        train_samples, test_samples: sizes of the generated sets; shard_size: samples per label shard.
        train_seed, test_seed: the generator seeds of the two sets (distinct: disjoint random streams).
        voxel_size: voxel edge (m) of the generated filled-solid voxels.
        cache_points: voxels kept in memory per sample; num_points: voxels the network sees per sample (drawn anew
            from the cache at every step).
        refine_points: voxels per test frame given to the refiner (None: all of them).
        epochs, self_epochs: training epochs of the supervised and of the self-supervised network.
        batch_size, lr, weight_decay: Adam with a cosine learning-rate schedule.
        width: width of the point MLP's last layer (the global feature has twice as many entries).
        hypotheses: heads of the self-supervised network (the supervised one has one).
        refine_batch: frames per refiner call.
        blur: extra variances (m^2) of the self-supervised loss's first stages, coarse to fine (each an equal share
            of the epochs, then the last share without), which widen its basin as ``WIDE_BASIN`` does the ECM's.
        loss_density: the self-supervised loss's background density (``mixture_nll``'s ``outlier_density``), also
            the one that picks its best hypothesis: ``"box"``, as the estimator's coarse stages use, whose gradient
            reaches the network from every voxel however far off its prediction (with the estimator's ``"diffuse"``
            the voxels a far-off prediction misses go to the background: measured 12.9 against 8.2 mm for the
            self-supervised network alone, and 5.8 against 4.9 mm for the supervised one's chosen hypothesis).
        seed: of the network initialisation and the training draws.
        threads: ``torch.set_num_threads`` (None: leave it).
    """

    out: str = "out/train_refiner"
    train_samples: int = 4096
    test_samples: int = 512
    shard_size: int = 256
    train_seed: int = 1000
    test_seed: int = 2000
    voxel_size: float = 0.003
    cache_points: int = 1024
    num_points: int = 128
    refine_points: int | None = None
    epochs: int = 25
    self_epochs: int = 25
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-5
    width: int = 128
    hypotheses: int = 4
    refine_batch: int = 64
    blur: tuple[float, ...] = (1e-4, 2.5e-5)
    loss_density: str = "box"
    seed: int = 0
    threads: int | None = 1

    @classmethod
    def quick(cls, **overrides) -> TrainConfig:
        """A smoke run of seconds: a few hundred training samples, a few epochs, a small test set."""
        base = dict(train_samples=256, test_samples=16, shard_size=128, epochs=4, self_epochs=4, cache_points=512,
                    num_points=128, refine_points=1024, width=128, refine_batch=16)  # fmt: skip
        return cls(**{**base, **overrides})

    def __post_init__(self):
        for name in ("train_samples", "test_samples", "shard_size", "cache_points", "num_points", "batch_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise TorchhandError(f"{name}: expected a positive int, got {v!r}")
        if self.num_points > self.cache_points:
            raise TorchhandError(
                f"num_points: expected at most cache_points={self.cache_points}, got {self.num_points}"
            )
        if self.train_seed == self.test_seed:
            raise TorchhandError(f"test_seed: expected a seed other than train_seed={self.train_seed}")
        if self.epochs < 0 or self.self_epochs < 0 or self.hypotheses < 1:
            raise TorchhandError("epochs, self_epochs: expected >= 0; hypotheses: expected >= 1")
        if self.loss_density not in OUTLIER_DENSITIES:
            raise TorchhandError(f"loss_density: expected one of {OUTLIER_DENSITIES}, got {self.loss_density!r}")


# ------------------------------------------------------------------------------------------ data
def make_sets(config: TrainConfig) -> dict[str, Path]:
    """Generate (or complete: the generator resumes) the training and test label sets under ``config.out``."""
    from torchhand.generate import GenerateConfig, generate

    roots = {}
    sets = (("train", config.train_samples, config.train_seed), ("test", config.test_samples, config.test_seed))
    for name, n, seed in sets:
        root = Path(config.out) / f"labels_{name}"
        gen = GenerateConfig(preset="voxels", samples=n, shard_size=min(config.shard_size, n), seed=seed,
                             out=str(root), voxel_size=config.voxel_size, hands="default")  # fmt: skip
        generate(gen)
        roots[name] = root
    return roots


def load_set(root: str | Path, num_points: int | None, keys=("points", "pose", "keypoints"), batch_size: int = 256):
    """A label set read through :class:`~torchhand.data.LabelDataset` and a ``DataLoader`` into one dict of tensors:
    ``points (S, M, 3)``, ``mask (S, M)``, ``pose (S, 27)``, ``keypoints (S, 21, 3)`` (``M = num_points`` voxels per
    sample, a fixed random subset; None: all, padded)."""
    from torchhand.data import LabelDataset, collate_padded

    data = LabelDataset(root, keys=keys, num_points=num_points)
    collate = collate_padded if num_points is None else None
    loader = torch.utils.data.DataLoader(data, batch_size=batch_size, shuffle=False, collate_fn=collate)
    parts = list(loader)
    if num_points is None:  # pad every batch to the largest N
        n = max(p["points"].shape[1] for p in parts)
        for p in parts:
            pad = n - p["points"].shape[1]
            p["points"] = torch.nn.functional.pad(p["points"], (0, 0, 0, pad))
            p["mask"] = torch.nn.functional.pad(p["mask"], (0, pad))
    data.close()
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0] if k != "labels"}


# ------------------------------------------------------------------------------------------ network
#: the hand's axes (x, y, z) in the canonical frame at the start: fingers (y) along the longest axis, the palm
#: normal (z) along the shortest; the hypotheses add the three rotations by pi about the canonical axes
_BASE_ROTATION = torch.tensor([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


class PosePointNet(nn.Module):
    """A PointNet that maps canonical voxel coordinates ``q (B, M, 3)`` (metres) to ``hypotheses`` poses.

    Per point ``3 -> 64 -> 128 -> width`` (ReLU), max and mean pooled, then ``2 width -> 256 -> 256`` and a
    :class:`torchhand.nn.PoseHead` (palm rotation 6D, palm centre, joint angles within the limits). Inputs are
    scaled by 1/5 cm. The head starts near ``start_joints (21,)`` (e.g. the pose prior's mean), the palm at the
    cloud's centre and hypothesis ``h``'s rotation ``F_h R_0`` (R_0: the hand's fingers along the longest principal
    axis, the palm normal along the shortest; F_h: :func:`torchhand.nn.axis_flips`, the identity and the rotations
    by pi about the three axes).
    """

    SCALE = 0.05

    def __init__(
        self, model: HandModel, width: int = 256, hypotheses: int = 1, start_joints: torch.Tensor | None = None
    ):
        super().__init__()
        flips = axis_flips()
        if not 1 <= hypotheses <= len(flips):
            raise TorchhandError(f"hypotheses: expected 1 to {len(flips)}, got {hypotheses}")
        self.hypotheses = hypotheses
        self.point_mlp = nn.Sequential(
            nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, 128), nn.ReLU(), nn.Linear(128, width), nn.ReLU()
        )
        self.head = nn.Sequential(nn.Linear(2 * width, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU())
        self.pose_head = PoseHead(model, 256, hypotheses, translation_scale=self.SCALE, start_joints=start_joints,
                                  start_rotations=flips[:hypotheses] @ _BASE_ROTATION)  # fmt: skip

    def forward(self, q: torch.Tensor) -> PoseHypotheses:
        """``q (B, M, 3)`` canonical coordinates -> :class:`torchhand.nn.PoseHypotheses` ``(B, H)``."""
        f = self.point_mlp(q / self.SCALE)
        g = torch.cat([f.amax(1), f.mean(1)], -1)
        return self.pose_head(self.head(g))


# ------------------------------------------------------------------------------------------ training
@dataclass
class History:
    """Per epoch: the mean training loss and the network's test error (mm; monitoring only, never used for
    training or model selection; ``test_error_mm[0]`` is the untrained network's, ``[e]`` after epoch ``e``), and
    the training time in seconds."""

    loss: list[float] = field(default_factory=list)
    test_error_mm: list[float] = field(default_factory=list)
    seconds: float = 0.0


def _canonical(data: dict) -> dict:
    mu, A = canonical_frame(data["points"], data["mask"])
    out = {"q": to_canonical(data["points"], mu, A), "mask": data["mask"], "mu": mu, "A": A}
    if "keypoints" in data:
        out["keypoints_c"] = to_canonical(data["keypoints"], mu, A)
    return out


def _blur(config: TrainConfig, progress: float) -> float:
    """The self-supervised loss's extra variance at ``progress`` (0 to 1) of training: the stages of
    ``config.blur`` (coarse to fine, like the estimator's ``WIDE_BASIN``), each for an equal share, then none."""
    stages = (*config.blur, 0.0)
    return stages[min(int(progress * len(stages)), len(stages) - 1)]


def _draw(q: torch.Tensor, m: int, g: torch.Generator) -> torch.Tensor:
    idx = torch.rand(q.shape[0], q.shape[1], generator=g).argsort(1)[:, :m]
    return torch.gather(q, 1, idx[..., None].expand(-1, -1, 3))


def train_network(
    model: HandModel,
    train: dict,
    test: dict,
    config: TrainConfig,
    supervised: bool,
    log=print,
) -> tuple[PosePointNet, History]:
    """Train a :class:`PosePointNet` on the canonical training set ``train`` (from :func:`_canonical`).

    ``supervised``: the keypoint loss against ``train["keypoints_c"]``, one hypothesis; else the per-voxel
    :func:`torchhand.nn.mixture_nll` (winner-takes-all over ``config.hypotheses``, plus 5% of their mean so that no
    head is left untrained), which reads the voxels only. ``test`` (with keypoints) is scored after each epoch.
    """
    from torchhand.hand.prior import PosePrior

    torch.manual_seed(config.seed)
    g = torch.Generator().manual_seed(config.seed + (0 if supervised else 1))
    prior = PosePrior(model)
    start = (prior.weights[:, None] * prior.means).sum(0)
    net = PosePointNet(model, config.width, config.hypotheses, start_joints=start)
    epochs = config.epochs if supervised else config.self_epochs
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    S = train["q"].shape[0]
    steps = epochs * math.ceil(S / config.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=config.lr, total_steps=max(steps, 1), pct_start=0.1)
    hist = History()
    hist.test_error_mm.append(
        float(frame_errors(model, predict(model, net, test, config), test["keypoints"]).mean()) * 1e3
    )
    t0 = time.perf_counter()
    for epoch in range(epochs):
        net.train()
        order = torch.randperm(S, generator=g)
        total, count = 0.0, 0
        for i in range(0, S, config.batch_size):
            b = order[i : i + config.batch_size]
            q = _draw(train["q"][b], config.num_points, g)
            mask = torch.ones(q.shape[:2], dtype=torch.bool)
            head = net(q)
            if supervised:  # mean keypoint distance (mm) of each hypothesis
                per = hypothesis_keypoint_error(model, head, train["keypoints_c"][b]) * 1e3
            else:  # NLL per voxel of each hypothesis
                blur = _blur(config, epoch / max(epochs, 1))
                per = hypothesis_nll(model, head, q, mask, blur, outlier_density=config.loss_density)
            loss = winner_takes_all(per, relax=0.05)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(b)
            count += len(b)
        hist.loss.append(total / count)
        err = frame_errors(model, predict(model, net, test, config), test["keypoints"])
        hist.test_error_mm.append(float(err.mean()) * 1e3)
        log(f"  {'supervised' if supervised else 'self-supervised'} epoch {epoch + 1}/{epochs}: "
            f"loss {hist.loss[-1]:.4g}, test error {hist.test_error_mm[-1]:.2f} mm")  # fmt: skip
    hist.seconds = time.perf_counter() - t0
    return net, hist


@torch.no_grad()
def predict(model: HandModel, net: PosePointNet, data: dict, config: TrainConfig) -> torch.Tensor:
    """World poses ``(S, 27)`` of a canonical set (from :func:`_canonical`); with several hypotheses the one of
    lowest :func:`torchhand.nn.mixture_nll` (no labels). Each frame sees the first ``num_points`` of its cached
    voxels (a fixed random subset)."""
    net.eval()
    q = data["q"][:, : config.num_points]
    mask = data["mask"][:, : config.num_points]
    poses = []
    for i in range(0, q.shape[0], 256):
        head = net(q[i : i + 256])
        if net.hypotheses > 1:
            nll = hypothesis_nll(model, head, q[i : i + 256], mask[i : i + 256], outlier_density=config.loss_density)
            pick = best_hypothesis(nll)
        else:
            pick = torch.zeros(head.t.shape[0], dtype=torch.long)
        poses.append(head.select(pick).world_pose(data["mu"][i : i + 256], data["A"][i : i + 256]))
    return torch.cat(poses)


def frame_errors(model: HandModel, pose: torch.Tensor, keypoints: torch.Tensor) -> torch.Tensor:
    """Per-frame mean keypoint error ``(S,)`` (m) of poses against label keypoints."""
    from torchhand.eval.metrics import mean_keypoint_error

    with torch.no_grad():
        return mean_keypoint_error(model.keypoints(pose), keypoints)


# ------------------------------------------------------------------------------------------ refinement
def refine(model: HandModel, points: torch.Tensor, mask: torch.Tensor, init: torch.Tensor, batch: int):
    """:class:`torchhand.nn.HandRefiner` (its defaults, ``backward="none"``) from ``init (S, 27)``, ``batch``
    frames per call. Returns ``(pose (S, 27), converged (S,), iterations (S,), lost (S,), seconds)``."""
    from torchhand.nn import HandRefiner

    refiner = HandRefiner(model)
    poses, conv, iters, lost = [], [], [], []
    t0 = time.perf_counter()
    for i in range(0, init.shape[0], batch):
        res = refiner(points[i : i + batch], mask[i : i + batch], init_pose=init[i : i + batch])
        poses.append(res.pose)
        conv.append(res.converged)
        iters.append(res.iterations)
        lost.append(res.lost)
    return torch.cat(poses), torch.cat(conv), torch.cat(iters), torch.cat(lost), time.perf_counter() - t0


# ------------------------------------------------------------------------------------------ the run
def _summary(err: torch.Tensor, converged: torch.Tensor | None = None, iterations=None, lost=None) -> dict:
    e = err.double() * 1e3
    out = {
        "mean_mm": float(e.mean()),
        "median_mm": float(e.median()),
        "p90_mm": float(e.quantile(0.9)),
        "below_5mm": float((e < THRESHOLD * 1e3).double().mean()),
        "per_frame_mm": [round(float(x), 3) for x in e],
    }
    if converged is not None:
        out["converged"] = float(converged.double().mean())
        out["mean_iterations"] = float(iterations.double().mean())
    if lost is not None:  # the refiner's own verdict: the frames a user would keep as pseudo-labels
        kept = ~lost
        out["kept"] = float(kept.double().mean())
        out["kept_mean_mm"] = float(e[kept].mean()) if bool(kept.any()) else float("nan")
        out["lost_above_10mm"] = float(lost[e > 10].double().mean()) if bool((e > 10).any()) else float("nan")
        out["lost_below_3mm"] = float(lost[e < 3].double().mean()) if bool((e < 3).any()) else float("nan")
    return out


def targets(results: dict) -> dict:
    """The issue's targets, each with its measured value and ``met``."""
    sup, sref = results["supervised"], results["supervised_refined"]
    out = {
        "refined_error_at_most_a_third": {
            "value": sref["mean_mm"] / sup["mean_mm"],
            "bound": 1 / 3,
            "met": sref["mean_mm"] <= sup["mean_mm"] / 3,
        },
        "refined_below_5mm_at_least_90pct": {"value": sref["below_5mm"], "bound": 0.9, "met": sref["below_5mm"] >= 0.9},
        "refiner_converged_at_least_95pct": {
            "value": sref["converged"],
            "bound": 0.95,
            "met": sref["converged"] >= 0.95,
        },
    }
    if "self_supervised_refined" in results:
        ratio = results["self_supervised_refined"]["mean_mm"] / sref["mean_mm"]
        out["self_supervised_refined_within_1.5x"] = {"value": ratio, "bound": 1.5, "met": ratio <= 1.5}
        conv = results["self_supervised_refined"]["converged"]
        out["refiner_converged_at_least_95pct_self_supervised"] = {"value": conv, "bound": 0.95, "met": conv >= 0.95}
        kept = results["self_supervised_refined"]["kept_mean_mm"] / sref["kept_mean_mm"]
        out["self_supervised_kept_within_1.5x"] = {"value": kept, "bound": 1.5, "met": kept <= 1.5}
    return out


def format_table(results: dict) -> str:
    """The results as a Markdown table (one row per variant that ran)."""
    rows = [
        "| variant | mean mm | median mm | 90th pct mm | frames < 5 mm | refiner converged | not lost "
        "| not lost: mean mm |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for key, label in VARIANTS:
        r = results.get(key)
        if r is None:
            continue
        conv = f"{r['converged']:.1%}" if "converged" in r else "-"
        kept = f"{r['kept']:.1%} | {r['kept_mean_mm']:.2f}" if "kept" in r else "- | -"
        rows.append(f"| {label} | {r['mean_mm']:.2f} | {r['median_mm']:.2f} | {r['p90_mm']:.2f} | "
                    f"{r['below_5mm']:.1%} | {conv} | {kept} |")  # fmt: skip
    return "\n".join(rows)


def plot(payload: dict, path: str | Path) -> Path:
    """The figure: training loss and test error of the network alone against epochs, and the CDF of the per-frame
    error of every variant; written atomically."""
    import numpy as np

    from torchhand.eval.plots import new_figure, save_figure

    fig = new_figure(13.0, 3.8)
    axes = fig.subplots(1, 3)
    colours = {"supervised": "tab:blue", "self_supervised": "tab:orange"}
    hist = payload["history"]
    loss_axes = {"supervised": axes[0], "self_supervised": axes[0].twinx()}
    for key, h in hist.items():
        ax = loss_axes[key]
        ax.plot(np.arange(1, len(h["loss"]) + 1), h["loss"], color=colours[key], label=key.replace("_", "-"))
        ax.tick_params(axis="y", colors=colours[key])
        ep = np.arange(len(h["test_error_mm"]))
        axes[1].plot(ep, h["test_error_mm"], color=colours[key], label=f"{key.replace('_', '-')} network")
    loss_axes["supervised"].set_ylabel("supervised: keypoint loss (mm)", color=colours["supervised"])
    loss_axes["self_supervised"].set_ylabel("self-supervised: NLL per voxel", color=colours["self_supervised"])
    if "self_supervised" in hist:  # the blur stages of the self-supervised loss
        stages = len(payload["config"]["blur"]) + 1
        n = len(hist["self_supervised"]["loss"])
        for k in range(1, stages):
            axes[0].axvline(k * n / stages + 0.5, color=colours["self_supervised"], lw=0.8, ls=":")
    axes[0].set(xlabel="epoch", title="training loss (dotted: self-supervised blur stages)")
    axes[1].set(xlabel="epoch", ylabel="mean keypoint error (mm)", title="test error of the network alone")
    axes[1].set_yscale("log")
    for key, label in VARIANTS:
        r = payload["results"].get(key)
        if r is None:
            continue
        e = np.sort(np.asarray(r["per_frame_mm"]))
        frac = np.arange(1, len(e) + 1) / len(e)
        style = "-" if key.endswith("refined") else "--"
        axes[2].step(e, frac, where="post", linestyle=style, color=colours[key.replace("_refined", "")], label=label)
    axes[2].axvline(THRESHOLD * 1e3, color="grey", lw=0.8, ls=":")
    axes[2].set_xscale("log")
    axes[2].set(
        xlabel="per-frame mean keypoint error (mm)", ylabel="fraction of test frames", title="CDF on the test set"
    )
    for ax in axes:
        ax.grid(alpha=0.3)
    lines = [ln for ax in loss_axes.values() for ln in ax.get_lines() if not ln.get_label().startswith("_")]
    axes[0].legend(lines, [ln.get_label() for ln in lines], fontsize=7)
    axes[1].legend(fontsize=7)
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def run(config: TrainConfig, log=print) -> dict:
    """Generate, train both networks, refine, score; writes ``results.json``, ``train_refiner.png`` and
    ``networks.pt`` (both networks' state_dicts and their test poses, network and refined) into ``config.out``
    (atomically) and returns the payload (``results``, ``targets``, ``history``, ``timing_s``)."""
    from benchmarks.timing import machine_info, write_json

    from torchhand.atomic import atomic_path

    if config.threads is not None:
        torch.set_num_threads(config.threads)
    t_start = time.perf_counter()
    timing = {}
    model = HandModel()
    t = time.perf_counter()
    roots = make_sets(config)
    timing["generate"] = time.perf_counter() - t
    t = time.perf_counter()
    train = _canonical(load_set(roots["train"], config.cache_points, keys=("points", "keypoints")))
    test_raw = load_set(roots["test"], config.cache_points)
    test = {**_canonical(test_raw), "keypoints": test_raw["keypoints"]}
    full = load_set(roots["test"], config.refine_points, keys=("points",))
    timing["load"] = time.perf_counter() - t
    log(f"data: {train['q'].shape[0]} training and {test['q'].shape[0]} test samples ({timing['generate']:.0f} s "
        f"to generate, {timing['load']:.0f} s to read)")  # fmt: skip
    results, history, saved = {}, {}, {"config": dataclasses.asdict(config)}
    for key, supervised in (("supervised", True), ("self_supervised", False)):
        net, hist = train_network(model, train, test, config, supervised, log=log)
        timing[f"train_{key}"] = hist.seconds
        history[key] = dataclasses.asdict(hist)
        pose = predict(model, net, test, config)
        results[key] = _summary(frame_errors(model, pose, test["keypoints"]))
        refined, conv, iters, lost, seconds = refine(model, full["points"], full["mask"], pose, config.refine_batch)
        saved[key] = {"network": net.state_dict(), "pose": pose, "refined_pose": refined, "converged": conv}
        saved[key]["lost"] = lost
        timing[f"refine_{key}"] = seconds
        results[f"{key}_refined"] = _summary(frame_errors(model, refined, test["keypoints"]), conv, iters, lost)
        log(f"{key}: network {results[key]['mean_mm']:.2f} mm, + refiner {results[f'{key}_refined']['mean_mm']:.2f} mm "
            f"({seconds:.0f} s)")  # fmt: skip
    timing["total"] = time.perf_counter() - t_start
    payload = {
        "machine": machine_info(),
        "benchmark": "scripts/train_refiner.py",
        "config": dataclasses.asdict(config),
        "refiner": "torchhand.nn.HandRefiner(model) (defaults, backward='none')",
        "results": results,
        "targets": targets(results),
        "history": history,
        "timing_s": timing,
    }
    out = Path(config.out)
    with atomic_path(out / "networks.pt") as tmp:  # loads with torch.load(..., weights_only=True)
        torch.save(saved, tmp)
    write_json(out / "results.json", payload)
    plot(payload, out / "train_refiner.png")
    return payload


# ------------------------------------------------------------------------------------------ the command
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/train_refiner", help="output folder (default: out/train_refiner)")
    parser.add_argument("--quick", action="store_true", help="a smoke run: tiny sets, a few epochs")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1: far less noisy when shared)")
    for name in ("train-samples", "test-samples", "epochs", "self-epochs"):
        parser.add_argument(f"--{name}", type=int, default=None, help="override the default (or --quick) setting")
    args = parser.parse_args(argv)
    overrides = {"out": args.out, "threads": args.threads}
    for name in ("train_samples", "test_samples", "epochs", "self_epochs"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    config = TrainConfig.quick(**overrides) if args.quick else TrainConfig(**overrides)
    print(f"config: {dataclasses.asdict(config)}")
    payload = run(config)
    print()
    print(format_table(payload["results"]))
    print()
    for name, t in payload["targets"].items():
        print(f"{name}: {t['value']:.3f} (bound {t['bound']:.3f}) -> {'met' if t['met'] else 'NOT met'}")
    timing = ", ".join(f"{k} {v:.0f} s" for k, v in payload["timing_s"].items())
    print(f"refiner: {payload['refiner']}; time: {timing}")
    print(f"wrote {config.out}/results.json and {config.out}/train_refiner.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
