"""The worked example of the learning-pipeline layer: a point network that predicts hand poses from voxels, refined
by :class:`torchhand.nn.HandRefiner`, trained with labels or with :func:`torchhand.nn.mixture_nll` alone.

``scripts/train_refiner.py`` runs :func:`run` (``--quick`` for a smoke run). The steps:

1. **Data**: a training and a held-out test set from the label generator (:func:`torchhand.generate.generate`,
   preset ``voxels``: filled-solid voxels at 3 mm, poses from the pose prior under uniform random orientations,
   the default right hand, distinct seeds), read with :class:`torchhand.data.LabelDataset` and a ``DataLoader``
   into memory once (``cache_points`` voxels per sample; each training step draws ``num_points`` of them anew).
2. **Canonical frame** (no labels): each cloud is centred on its mean and rotated into its principal axes (largest
   first, the first two signs chosen by the sign of the third moment, the third by the right-hand rule), which
   leaves the network a narrow set of orientations instead of all of SO(3) (:func:`canonical_frame`).
3. **Network** (:class:`PosePointNet`): a PointNet (shared per-point MLP, max and mean pooling, an MLP head) that
   predicts, per hypothesis, the palm rotation (the 6D representation, Gram-Schmidt), the palm centre and the 21
   joint angles (a sigmoid into the joint limits), all in the canonical frame. It predicts the *pose*, not
   keypoints: the output is always a hand within its limits, the refiner starts from it without an inverse
   kinematics step, and the same head serves both losses (the self-supervised loss needs a pose). The last layer
   starts at the pose prior's mean joint angles with the hand's long axis on the cloud's longest one.
4. **Losses**: *supervised*, the mean keypoint distance (mm) of the predicted pose (differentiable forward
   kinematics) to the label keypoints; *self-supervised*, :func:`torchhand.nn.mixture_nll` of the voxels alone
   (per voxel; no pose, keypoint or other label is read), with ``hypotheses`` heads (one per sign flip of the
   principal axes) trained winner-takes-all, the hypothesis of lowest NLL kept at test time.
5. **Evaluation** on the test set: the network alone, network + refiner (``refine_points`` voxels per frame), for
   both networks: mean keypoint error (mm), the fraction of frames below 5 mm, the refiner's convergence rate.

The NLL and keypoint losses are computed with the points moved into each hypothesis' palm frame
(``R^T (q - t)``) and a pose whose palm is the identity: both are invariant under a rigid motion of hand and
points, and the rotation then needs no logarithm inside the graph.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from torchhand import so3
from torchhand.errors import TorchhandError
from torchhand.hand.model import HandModel
from torchhand.layout import JOINTS, NUM_JOINTS, NUM_PARAMS, PALM_R, PALM_T

__all__ = [
    "TrainConfig",
    "canonical_frame",
    "PosePointNet",
    "HeadOutput",
    "load_set",
    "make_sets",
    "train_network",
    "predict",
    "refine",
    "frame_errors",
    "run",
    "format_table",
    "plot",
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


def canonical_frame(points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The cloud's mean ``mu (B, 3)`` and principal axes ``A (B, 3, 3)`` (columns, a proper rotation, the largest
    variance first), from ``points (B, N, 3)`` and ``mask (B, N)`` alone. Canonical coordinates are
    ``q = A^T (p - mu)``, i.e. ``(points - mu) @ A``.

    The signs of the first two axes make the third moment of the cloud along them positive; the third axis is their
    cross product.
    """
    w = mask.to(points.dtype)[..., None]
    n = w.sum(1).clamp(min=1)
    mu = (points * w).sum(1) / n
    d = (points - mu[:, None]) * w
    cov = d.transpose(1, 2) @ d / n[..., None]
    _, vecs = torch.linalg.eigh(cov.double())
    A = vecs.flip(-1).to(points.dtype)
    skew = ((d @ A) ** 3 * w).sum(1)
    sign = torch.where(skew[:, :2] < 0, -1.0, 1.0).to(points.dtype)
    a0, a1 = A[..., 0] * sign[:, :1], A[..., 1] * sign[:, 1:]
    return mu, torch.stack([a0, a1, torch.linalg.cross(a0, a1)], -1)


# ------------------------------------------------------------------------------------------ network
@dataclass
class HeadOutput:
    """The network's hypotheses in the canonical frame: ``R (B, H, 3, 3)`` palm rotations, ``t (B, H, 3)`` palm
    centres (m), ``joints (B, H, 21)`` joint angles within the limits."""

    R: torch.Tensor
    t: torch.Tensor
    joints: torch.Tensor


def _rotation_6d(x: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` from two 3-vectors ``(..., 6)`` by Gram-Schmidt (columns ``b1 b2 b3``)."""
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = nn.functional.normalize(a1, dim=-1)
    b2 = nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    return torch.stack([b1, b2, torch.linalg.cross(b1, b2)], -1)


#: the hand's axes (x, y, z) in the canonical frame at the start: fingers (y) along the longest axis, the palm
#: normal (z) along the shortest; the hypotheses add the three rotations by pi about the canonical axes
_BASE_ROTATION = torch.tensor([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
_FLIPS = (torch.eye(3), torch.diag(torch.tensor([1.0, -1.0, -1.0])), torch.diag(torch.tensor([-1.0, 1.0, -1.0])),
          torch.diag(torch.tensor([-1.0, -1.0, 1.0])))  # fmt: skip


class PosePointNet(nn.Module):
    """A PointNet that maps canonical voxel coordinates ``q (B, M, 3)`` (metres) to ``hypotheses`` poses.

    Per point ``3 -> 64 -> 128 -> width`` (ReLU), max and mean pooled, then ``2 width -> 256 -> 256 -> H x 30``.
    Inputs are scaled by 1/5 cm. The last layer starts near zero with its bias at ``start_joints (21,)`` (e.g. the
    pose prior's mean), the palm at the cloud's centre and hypothesis ``h``'s rotation ``F_h R_0`` (R_0: the hand's
    fingers along the longest principal axis, the palm normal along the shortest; F_h: identity and the rotations by
    pi about the three axes).
    """

    SCALE = 0.05

    def __init__(
        self, model: HandModel, width: int = 256, hypotheses: int = 1, start_joints: torch.Tensor | None = None
    ):
        super().__init__()
        if not 1 <= hypotheses <= len(_FLIPS):
            raise TorchhandError(f"hypotheses: expected 1 to {len(_FLIPS)}, got {hypotheses}")
        self.hypotheses = hypotheses
        self.point_mlp = nn.Sequential(
            nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, 128), nn.ReLU(), nn.Linear(128, width), nn.ReLU()
        )
        self.head = nn.Sequential(nn.Linear(2 * width, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU())
        self.out = nn.Linear(256, hypotheses * 30)
        lower = model.lower[JOINTS].detach().float().cpu()
        upper = model.upper[JOINTS].detach().float().cpu()
        self.register_buffer("lower", lower)
        self.register_buffer("upper", upper)
        q0 = (lower + upper) / 2 if start_joints is None else start_joints.float().cpu()
        u = ((q0 - lower) / (upper - lower)).clamp(0.02, 0.98)
        bias = []
        for F in _FLIPS[:hypotheses]:
            R0 = F @ _BASE_ROTATION
            bias.append(torch.cat([R0[:, 0], R0[:, 1], torch.zeros(3), torch.log(u / (1 - u))]))
        with torch.no_grad():
            self.out.weight.mul_(0.01)
            self.out.bias.copy_(torch.cat(bias))

    def forward(self, q: torch.Tensor) -> HeadOutput:
        """``q (B, M, 3)`` canonical coordinates -> :class:`HeadOutput` with ``H = hypotheses``."""
        f = self.point_mlp(q / self.SCALE)
        g = torch.cat([f.amax(1), f.mean(1)], -1)
        y = self.out(self.head(g)).reshape(q.shape[0], self.hypotheses, 30)
        joints = self.lower + (self.upper - self.lower) * torch.sigmoid(y[..., 9:])
        return HeadOutput(_rotation_6d(y[..., :6]), y[..., 6:9] * self.SCALE, joints)


def _local_pose(joints: torch.Tensor) -> torch.Tensor:
    """Poses ``(..., 27)`` with the palm at the origin, unrotated, and these joint angles ``(..., 21)``."""
    return torch.cat([joints.new_zeros(*joints.shape[:-1], NUM_PARAMS - NUM_JOINTS), joints], -1)


def hypothesis_keypoints(model: HandModel, head: HeadOutput) -> torch.Tensor:
    """Keypoints ``(B, H, 21, 3)`` of each hypothesis in the canonical frame (differentiable)."""
    B, H = head.joints.shape[:2]
    local = model.keypoints(_local_pose(head.joints).reshape(B * H, NUM_PARAMS)).reshape(B, H, -1, 3)
    return local @ head.R.transpose(-1, -2) + head.t[:, :, None]


def hypothesis_nll(
    model: HandModel, head: HeadOutput, q: torch.Tensor, mask: torch.Tensor, extra_variance: float = 0.0
) -> torch.Tensor:
    """:func:`torchhand.nn.mixture_nll` per valid voxel of each hypothesis, ``(B, H)``: the voxels ``q (B, M, 3)``
    moved into the hypothesis' palm frame, ``R^T (q - t)``, against its pose with the palm at the origin
    (``extra_variance``: the loss's blur, m^2)."""
    from torchhand.nn import mixture_nll

    B, H = head.joints.shape[:2]
    local = (q[:, None] - head.t[:, :, None]) @ head.R  # (B, H, M, 3): rows are (R^T (q - t))^T
    m = mask[:, None].expand(B, H, -1).reshape(B * H, -1)
    pose = _local_pose(head.joints).reshape(B * H, NUM_PARAMS)
    nll = mixture_nll(model, pose, local.reshape(B * H, -1, 3), m, extra_variance=extra_variance)
    return nll.reshape(B, H) / mask.sum(-1, keepdim=True).clamp(min=1).to(nll.dtype)


def world_pose(head: HeadOutput, mu: torch.Tensor, A: torch.Tensor, pick: torch.Tensor) -> torch.Tensor:
    """The picked hypothesis ``pick (B,)`` as world poses ``(B, 27)`` (``mu``, ``A``: the canonical frame)."""
    i = torch.arange(pick.shape[0], device=pick.device)
    R, t, joints = head.R[i, pick], head.t[i, pick], head.joints[i, pick]
    pose = torch.empty(pick.shape[0], NUM_PARAMS, dtype=R.dtype, device=R.device)
    pose[:, PALM_T] = mu + (A @ t[..., None])[..., 0]
    pose[:, PALM_R] = so3.log(A @ R)
    pose[:, JOINTS] = joints
    return pose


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
    out = {"q": (data["points"] - mu[:, None]) @ A, "mask": data["mask"], "mu": mu, "A": A}
    if "keypoints" in data:
        out["keypoints_c"] = (data["keypoints"] - mu[:, None]) @ A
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
                kp = hypothesis_keypoints(model, head)
                per = (kp - train["keypoints_c"][b][:, None]).norm(dim=-1).mean(-1) * 1e3
            else:  # NLL per voxel of each hypothesis
                per = hypothesis_nll(model, head, q, mask, _blur(config, epoch / max(epochs, 1)))
            loss = per.amin(1).mean() + 0.05 * per.mean()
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
            pick = hypothesis_nll(model, head, q[i : i + 256], mask[i : i + 256]).argmin(1)
        else:
            pick = torch.zeros(head.t.shape[0], dtype=torch.long)
        poses.append(world_pose(head, data["mu"][i : i + 256], data["A"][i : i + 256], pick))
    return torch.cat(poses)


def frame_errors(model: HandModel, pose: torch.Tensor, keypoints: torch.Tensor) -> torch.Tensor:
    """Per-frame mean keypoint error ``(S,)`` (m) of poses against label keypoints."""
    from torchhand.eval.metrics import mean_keypoint_error

    with torch.no_grad():
        return mean_keypoint_error(model.keypoints(pose), keypoints)


# ------------------------------------------------------------------------------------------ refinement
def refine(model: HandModel, points: torch.Tensor, mask: torch.Tensor, init: torch.Tensor, batch: int):
    """:class:`torchhand.nn.HandRefiner` (its defaults, ``backward="none"``) from ``init (S, 27)``, ``batch``
    frames per call. Returns ``(pose (S, 27), converged (S,), iterations (S,), seconds)``."""
    from torchhand.nn import HandRefiner

    refiner = HandRefiner(model)
    poses, conv, iters = [], [], []
    t0 = time.perf_counter()
    for i in range(0, init.shape[0], batch):
        res = refiner(points[i : i + batch], mask[i : i + batch], init_pose=init[i : i + batch])
        poses.append(res.pose)
        conv.append(res.converged)
        iters.append(res.iterations)
    return torch.cat(poses), torch.cat(conv), torch.cat(iters), time.perf_counter() - t0


# ------------------------------------------------------------------------------------------ the run
def _summary(err: torch.Tensor, converged: torch.Tensor | None = None, iterations=None) -> dict:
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
    return out


def format_table(results: dict) -> str:
    """The results as a Markdown table (one row per variant that ran)."""
    rows = [
        "| variant | mean mm | median mm | 90th pct mm | frames < 5 mm | refiner converged |",
        "|---|---|---|---|---|---|",
    ]
    for key, label in VARIANTS:
        r = results.get(key)
        if r is None:
            continue
        conv = f"{r['converged']:.1%}" if "converged" in r else "-"
        rows.append(f"| {label} | {r['mean_mm']:.2f} | {r['median_mm']:.2f} | {r['p90_mm']:.2f} | "
                    f"{r['below_5mm']:.1%} | {conv} |")  # fmt: skip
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
        refined, conv, iters, seconds = refine(model, full["points"], full["mask"], pose, config.refine_batch)
        saved[key] = {"network": net.state_dict(), "pose": pose, "refined_pose": refined, "converged": conv}
        timing[f"refine_{key}"] = seconds
        results[f"{key}_refined"] = _summary(frame_errors(model, refined, test["keypoints"]), conv, iters)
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
