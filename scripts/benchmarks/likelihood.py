"""Suite ``likelihood``: does the fit's objective peak at the hand, and can ``quality`` / ``lost`` be trusted?

Workload (issue 20): ``frames`` poses from the pose prior (:func:`~torchhand.hand.prior.sample`, seed ``seed``) observed
as data sets of voxels: filled solids (:func:`~torchhand.observe.simulate.simulate_voxels`) at each of ``voxel_sizes``
and visual hulls of a ``hull_cameras``-camera rig (:func:`~torchhand.observe.simulate.simulate_observations`, a 45
degree field of view so that every hand is wholly in every image) at each of ``hull_voxel_sizes``, each clean, with each
``clutter`` share of uniformly scattered clutter voxels (``s / (1 - s)`` clutter voxels per hand voxel) and with the
forearm blob (``wrist=True``); and ``random hands``: ``random_hands`` randomly scaled hands
(:func:`benchmarks.calibrate.scaled_hand`), the frames shared among them, filled at ``random_voxel_size``, clean, each
fitted with its own hand. Every frame is fitted by :func:`~torchhand.estimate.em.ecm` with
``ECMConfig(coarse_to_fine=WIDE_BASIN, outlier_density=d)`` for each ``d`` of ``densities`` from 7 starts: the truth,
the truth translated 2, 5, 10 and 30 cm (a random direction), rotated 90 degrees (a random axis through the palm
centre), and with random joint angles (uniform within the limits). A fit's error is its mean keypoint distance (mm) to
the truth.

Measured per data set and density (one row each): the truth-started fit's median and worst error (accuracy), its
background weight (``ECMInfo.weights[:, -1]``) against the clutter share (the share of the frame's voxels that are
clutter or forearm; for a hull's forearm the share of voxels the forearm adds to the hull), **ranking**: of the fits
from the other starts that end >= 5 mm off, the share whose log-likelihood per voxel is below that of the same
frame's truth-started fit; **quality**: the ROC AUC of ``ECMInfo.quality`` separating fits <= 3 mm off from fits
>= 10 mm off (rank-based, ties count half), and ``ECMInfo.lost``'s detections among the >= 10 mm fits and false
alarms among the <= 3 mm fits; and the time of the fits. Per density, the same numbers pooled over every data set
of a kind (filled voxels, random hands included, and hulls) are judged against the targets.

Targets (issue 20, reported, not asserted), per density: ranking right in >= 99% of pairs on filled voxels and
>= 95% on hulls; the background weight within 0.05 of the clutter share in >= 95% of frames (filled and hulls
judged apart: a hull's phantom volume is neither hand nor clutter); with the forearm blob on filled voxels, the
truth-started fits <= 2 mm off (median) and <= 4 mm (worst; the hull forearm rows are reported only); quality AUC
>= 0.99 on filled voxels and >= 0.97 on hulls; ``lost`` flags >= 95% of the >= 10 mm fits with <= 2% false alarms
among the <= 3 mm fits (each kind).

Runtime: the standard run (16 data sets of 24 frames, 7 starts, 3 densities: 336 calls of ``ecm``, 8,064 fits) took
512 s (8.5 minutes) on the 2-core CPU with one torch thread (``OMP_NUM_THREADS=1``, the hulls about 40% of it);
``--quick`` (4 frames, the 6 mm filled sets and one random hand at 4 mm, the diffuse density, no hulls) 13 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import torch

from benchmarks.calibrate import scaled_hand
from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import check_device, print_table, print_targets, timed_once
from torchhand import so3
from torchhand.errors import TorchhandError
from torchhand.estimate.em import WIDE_BASIN, ECMConfig, ecm
from torchhand.estimate.likelihood import OUTLIER_DENSITIES
from torchhand.hand.model import HandModel
from torchhand.hand.prior import sample
from torchhand.layout import JOINTS, PALM_R, PALM_T
from torchhand.observe import voxels
from torchhand.observe.cameras import default_rig
from torchhand.observe.simulate import SimulationConfig, simulate_observations, simulate_voxels

__all__ = ["LikelihoodBenchConfig", "run", "show", "roc_auc", "STARTS", "SUITE"]

#: the starts of every frame's fits: the truth, translations (m), a 90 degree rotation, random joints
STARTS = ("truth", "2 cm", "5 cm", "10 cm", "30 cm", "90 deg", "joints")
_SHIFTS = {"2 cm": 0.02, "5 cm": 0.05, "10 cm": 0.1, "30 cm": 0.3}
#: a fit this far off (mm) must score below the truth-started one
FAR_MM = 5.0
#: quality separates fits at most GOOD_MM off from fits at least BAD_MM off
GOOD_MM, BAD_MM = 3.0, 10.0
#: the hull rig's full field of view (degrees): the default rig's cuts the fingertips of spread prior poses
HULL_FOV_DEG = 45.0
KINDS = ("filled", "hull")

TARGET_RANKING = {"filled": 0.99, "hull": 0.95}
TARGET_BACKGROUND_MARGIN = 0.05
TARGET_BACKGROUND_SHARE = 0.95
TARGET_FOREARM_MEDIAN_MM = 2.0
TARGET_FOREARM_WORST_MM = 4.0
TARGET_AUC = {"filled": 0.99, "hull": 0.97}
TARGET_DETECTION = 0.95
TARGET_FALSE_ALARM = 0.02


@dataclass
class LikelihoodBenchConfig(SuiteConfig):
    """Settings of the ``likelihood`` suite: ``frames`` prior poses (seed ``seed``) as filled voxels at each of
    ``voxel_sizes`` and ``hull_cameras``-camera hulls at each of ``hull_voxel_sizes`` (empty: no hulls), clean,
    with each share of ``clutter`` and with the forearm blob; ``random_hands`` scaled hands (0: none) sharing the
    frames, filled at ``random_voxel_size``; every frame fitted from each of :data:`STARTS` with each background
    density of ``densities``."""

    frames: int = 24
    seed: int = 0
    voxel_sizes: tuple[float, ...] = (0.003, 0.006)
    hull_voxel_sizes: tuple[float, ...] = (0.004,)
    hull_cameras: int = 8
    clutter: tuple[float, ...] = (0.05, 0.1, 0.2)
    random_hands: int = 4
    random_voxel_size: float = 0.004
    densities: tuple[str, ...] = ("diffuse", "box", "occupied")
    QUICK: ClassVar[dict] = {"frames": 4, "voxel_sizes": (0.006,), "hull_voxel_sizes": (), "random_hands": 1,
                             "densities": ("diffuse",)}  # fmt: skip

    def __post_init__(self) -> None:
        check_positive(self, ints=("frames", "hull_cameras"), floats=("random_voxel_size",))
        for name in ("voxel_sizes", "hull_voxel_sizes", "clutter"):
            values = getattr(self, name)
            if not isinstance(values, tuple) or not all(isinstance(v, (int, float)) and v > 0 for v in values):
                raise TorchhandError(f"{name}: expected a tuple of positive numbers, got {values!r}")
        if not all(s < 1 for s in self.clutter):
            raise TorchhandError(f"clutter: expected shares below 1, got {self.clutter!r}")
        if not self.voxel_sizes and not self.hull_voxel_sizes and not self.random_hands:
            raise TorchhandError("voxel_sizes, hull_voxel_sizes, random_hands: expected at least one data set")
        if isinstance(self.random_hands, bool) or not isinstance(self.random_hands, int):
            raise TorchhandError(f"random_hands: expected an integer, got {self.random_hands!r}")
        if not 0 <= self.random_hands <= self.frames:
            raise TorchhandError(f"random_hands: expected 0..frames ({self.frames}), got {self.random_hands}")
        if not self.densities or any(d not in OUTLIER_DENSITIES for d in self.densities):
            raise TorchhandError(f"densities: expected some of {OUTLIER_DENSITIES}, got {self.densities!r}")


# ---------------------------------------------------------------------------------------------- statistics
def roc_auc(positive, negative) -> float | None:
    """The ROC AUC of scores ``positive`` against ``negative`` (any lengths): the chance that a positive scores
    above a negative, ties counting half, from the ranks of all scores (Mann-Whitney U); None when either is empty."""
    pos = torch.as_tensor(positive, dtype=torch.float64).reshape(-1)
    neg = torch.as_tensor(negative, dtype=torch.float64).reshape(-1)
    if not pos.numel() or not neg.numel():
        return None
    _, inverse, counts = torch.unique(torch.cat([pos, neg]), return_inverse=True, return_counts=True)
    last = counts.cumsum(0).to(torch.float64)  # 1-based rank of each distinct score's last copy
    ranks = (last - (counts - 1) / 2)[inverse]  # tied scores share their mean rank
    u = ranks[: pos.numel()].sum() - pos.numel() * (pos.numel() + 1) / 2
    return float(u / (pos.numel() * neg.numel()))


def _share(flags: torch.Tensor) -> float | None:
    return float(flags.float().mean()) if flags.numel() else None


def _at_least(value, target) -> bool | None:
    return None if value is None else value >= target


def _at_most(value, target) -> bool | None:
    return None if value is None else value <= target


# ---------------------------------------------------------------------------------------------- data
@dataclass
class _Group:
    """Frames of one hand: its model, true poses ``(B, 27)``, voxels ``(B, N, 3)`` / ``(B, N)`` and the clutter
    share of each frame's voxels ``(B,)``."""

    model: HandModel
    poses: torch.Tensor
    points: torch.Tensor
    mask: torch.Tensor
    share: torch.Tensor


@dataclass
class _DataSet:
    name: str
    kind: str  # "filled" or "hull"
    voxel_size: float
    clutter: str  # "clean", "5%", ..., "forearm"
    groups: list[_Group]


def _label_share(labels: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The share of each frame's voxels labelled -1 (clutter and forearm)."""
    return ((labels == -1) & mask).sum(-1).double().cpu() / mask.sum(-1).clamp(min=1).double().cpu()


def _clutter_name(share: float) -> str:
    return f"{share * 100:g}%"


def _filled_sets(model: HandModel, poses, config: LikelihoodBenchConfig) -> list[_DataSet]:
    out = []
    for v in config.voxel_sizes:
        kinds = [("clean", 0.0, False)] + [(_clutter_name(s), s, False) for s in config.clutter]
        for name, s, wrist in [*kinds, ("forearm", 0.0, True)]:
            sim = SimulationConfig(voxel_size=v, outliers=s / (1 - s), wrist=wrist, seed=config.seed + 1)
            pts, mask, lab = simulate_voxels(model, poses, sim)
            group = _Group(model, poses, pts, mask, _label_share(lab, mask))
            out.append(_DataSet(f"filled {v * 1e3:g} mm {name}", "filled", v, name, [group]))
    return out


def _hull_sets(model: HandModel, poses, config: LikelihoodBenchConfig) -> list[_DataSet]:
    rig = default_rig(config.hull_cameras, fov_deg=HULL_FOV_DEG, dtype=model.dtype)
    return [d for v in config.hull_voxel_sizes for d in _hulls_at(model, poses, rig, v, config)]


def _hulls_at(model: HandModel, poses, rig, v: float, config: LikelihoodBenchConfig) -> list[_DataSet]:
    """The hull data sets at voxel size ``v``: clean, each clutter share, the forearm."""
    label = f"hull {config.hull_cameras} cams {v * 1e3:g} mm"

    def hull(wrist: bool):
        sim = SimulationConfig(voxels="hull", voxel_size=v, cameras=config.hull_cameras, wrist=wrist)
        obs = simulate_observations(model, poses, sim, cameras=rig, render_silhouettes=False)
        return obs.points, obs.mask

    def data(name: str, pts, mask, share) -> _DataSet:
        return _DataSet(f"{label} {name}", "hull", v, name, [_Group(model, poses, pts, mask, share)])

    pts, mask = hull(False)
    lab = torch.zeros(mask.shape, dtype=torch.long, device=mask.device)  # hull voxels 0, clutter -1
    out = [data("clean", pts, mask, _label_share(lab, mask))]
    for i, s in enumerate(config.clutter):
        g = torch.Generator(device=pts.device).manual_seed(config.seed + 2 + i)
        p2, m2, l2 = voxels.add_outliers(pts, mask, lab, s / (1 - s), generator=g)
        out.append(data(_clutter_name(s), p2, m2, _label_share(l2, m2)))
    pw, mw = hull(True)
    n0, n1 = mask.sum(-1).double().cpu(), mw.sum(-1).double().cpu()
    out.append(data("forearm", pw, mw, (1 - n0 / n1.clamp(min=1)).clamp(0, 1)))  # the share the forearm adds
    return out


def _random_hands(dev, config: LikelihoodBenchConfig) -> list[_DataSet]:
    if not config.random_hands:
        return []
    groups = []
    sizes = [len(c) for c in torch.arange(config.frames).tensor_split(config.random_hands)]
    for i, n in enumerate(sizes):
        model = HandModel.from_shape(scaled_hand(config.seed + 1 + i)).to(dev)
        poses = sample(model, n, torch.Generator().manual_seed(config.seed + 100 + i))
        sim = SimulationConfig(voxel_size=config.random_voxel_size, seed=config.seed + 1)
        pts, mask, lab = simulate_voxels(model, poses, sim)
        groups.append(_Group(model, poses, pts, mask, _label_share(lab, mask)))
    name = f"random hands {config.random_voxel_size * 1e3:g} mm clean"
    return [_DataSet(name, "filled", config.random_voxel_size, "clean", groups)]


# ---------------------------------------------------------------------------------------------- fits
def starting_poses(model: HandModel, poses: torch.Tensor, start: str, generator: torch.Generator) -> torch.Tensor:
    """The start ``start`` (one of :data:`STARTS`) of the fits of true ``poses (B, 27)``; ``generator`` (CPU)
    draws the directions, axes and joints."""
    B = poses.shape[0]
    p = poses.clone()
    if start == "truth":
        return p
    if start == "joints":
        lo, hi = model.lower[JOINTS].cpu(), model.upper[JOINTS].cpu()
        u = torch.rand(B, lo.numel(), generator=generator, dtype=torch.float64)
        p[:, JOINTS] = (lo + u * (hi - lo)).to(p)
        return p
    u = torch.randn(B, 3, generator=generator, dtype=torch.float64)
    u = (u / u.norm(dim=-1, keepdim=True)).to(p.device)
    if start in _SHIFTS:
        p[:, PALM_T] += (_SHIFTS[start] * u).to(p.dtype)
        return p
    if start == "90 deg":
        R = so3.exp(u * (math.pi / 2)) @ so3.exp(p[:, PALM_R].double())
        p[:, PALM_R] = so3.log(R).to(p.dtype)
        return p
    raise TorchhandError(f"start: expected one of {STARTS}, got {start!r}")


def _fit_all(data: _DataSet, density: str, dev, seed: int) -> tuple[dict[str, dict[str, torch.Tensor]], float]:
    """Every frame of ``data`` fitted from every start with ``density``: per start, per-frame ``error`` (mm),
    ``llv`` (log-likelihood per voxel), ``background``, ``quality``, ``lost`` (CPU tensors); and the seconds."""
    config = ECMConfig(coarse_to_fine=WIDE_BASIN, outlier_density=density)
    per_start: dict[str, list[dict[str, torch.Tensor]]] = {s: [] for s in STARTS}
    seconds = 0.0
    for j, grp in enumerate(data.groups):
        g = torch.Generator().manual_seed(seed + 5 + j)  # the same starts for every density
        with torch.no_grad():
            truth_kp = grp.model.keypoints(grp.poses)
        n = grp.mask.sum(-1).clamp(min=1)
        for start in STARTS:
            init = starting_poses(grp.model, grp.poses, start, g)
            (pose, _, info), t = timed_once(partial(ecm, grp.model, grp.points, grp.mask, init, config=config), dev)
            seconds += t
            with torch.no_grad():
                err = (grp.model.keypoints(pose) - truth_kp).norm(dim=-1).mean(-1) * 1e3
            per_start[start].append({
                "error": err, "llv": info.loglik / n, "background": info.weights[:, -1], "quality": info.quality,
                "lost": info.lost,
            })  # fmt: skip
    fits = {s: {k: torch.cat([f[k].detach().cpu() for f in v]) for k in v[0]} for s, v in per_start.items()}
    return fits, seconds


def _pooled(fits: list[dict], shares: list[torch.Tensor]) -> dict[str, torch.Tensor]:
    """The numbers the scores are computed from, over the data sets ``fits`` (each as :func:`_fit_all` gives)."""
    truth = {k: torch.cat([f["truth"][k] for f in fits]) for k in fits[0]["truth"]}
    others = [s for s in STARTS if s != "truth"]
    far = torch.cat([f[s]["error"] >= FAR_MM for f in fits for s in others])
    below = torch.cat([f[s]["llv"] < f["truth"]["llv"] for f in fits for s in others])
    error = torch.cat([f[s]["error"] for f in fits for s in STARTS])
    quality = torch.cat([f[s]["quality"] for f in fits for s in STARTS])
    lost = torch.cat([f[s]["lost"] for f in fits for s in STARTS])
    return {"truth": truth, "share": torch.cat(shares).to(torch.float64), "far": far, "below": below,
            "error": error, "quality": quality, "lost": lost}  # fmt: skip


def _scores(p: dict[str, torch.Tensor]) -> dict:
    """Ranking, background, accuracy, quality and lost scores of :func:`_pooled` numbers."""
    good, bad = p["error"] <= GOOD_MM, p["error"] >= BAD_MM
    deviation = (p["truth"]["background"].to(torch.float64) - p["share"]).abs()
    e0 = p["truth"]["error"]
    return {
        "truth_median_mm": float(e0.median()), "truth_max_mm": float(e0.max()),
        "background_median": float(p["truth"]["background"].median()), "share_median": float(p["share"].median()),
        "background_within": _share(deviation <= TARGET_BACKGROUND_MARGIN),
        "far_pairs": int(p["far"].sum()), "ranking": _share(p["below"][p["far"]]),
        "good_fits": int(good.sum()), "bad_fits": int(bad.sum()),
        "quality_auc": roc_auc(p["quality"][good], p["quality"][bad]),
        "lost_detected": _share(p["lost"][bad]), "lost_false_alarms": _share(p["lost"][good]),
    }  # fmt: skip


def run(config: LikelihoodBenchConfig) -> dict:
    """One row per data set and density; per density the pooled scores (``summary``) and the targets."""
    dev = check_device(config.device)
    model = HandModel().to(dev)
    poses = sample(model, config.frames, torch.Generator().manual_seed(config.seed))
    sets = _filled_sets(model, poses, config) + _random_hands(dev, config) + _hull_sets(model, poses, config)
    rows, summary, targets = [], [], {}
    for density in config.densities:
        fits = []
        for data in sets:
            f, seconds = _fit_all(data, density, dev, config.seed)
            fits.append(f)
            frames = sum(g.poses.shape[0] for g in data.groups)
            scores = _scores(_pooled([f], [g.share for g in data.groups]))
            rows.append({
                "data": data.name, "kind": data.kind, "voxel_mm": data.voxel_size * 1e3, "clutter": data.clutter,
                "density": density, "frames": frames,
                "voxels": float(torch.cat([g.mask.sum(-1).double().cpu() for g in data.groups]).mean()), **scores,
                "fit_s": seconds, "ms_per_fit": seconds * 1e3 / (frames * len(STARTS)),
            })  # fmt: skip
        by_kind = {}
        for kind in KINDS:
            idx = [i for i, d in enumerate(sets) if d.kind == kind]
            if idx:
                pooled = _pooled([fits[i] for i in idx], [g.share for i in idx for g in sets[i].groups])
                by_kind[kind] = {"density": density, "kind": kind, "data_sets": len(idx), **_scores(pooled)}
        forearm = [i for i, d in enumerate(sets) if d.kind == "filled" and d.clutter == "forearm"]
        if forearm:
            e0 = torch.cat([fits[i]["truth"]["error"] for i in forearm])
            fore = {"forearm_median_mm": float(e0.median()), "forearm_max_mm": float(e0.max())}
        else:
            fore = {"forearm_median_mm": None, "forearm_max_mm": None}
        if "filled" in by_kind:
            by_kind["filled"].update(fore)
        summary += list(by_kind.values())
        targets[density] = _targets(by_kind, fore)
    return {"rows": rows, "summary": summary, "targets": targets, "starts": list(STARTS)}


def _targets(by_kind: dict[str, dict], fore: dict) -> dict[str, bool | None]:
    out: dict[str, bool | None] = {}
    for kind in KINDS:
        s = by_kind.get(kind, {})
        out[f"ranking {kind}>={TARGET_RANKING[kind]:g}"] = _at_least(s.get("ranking"), TARGET_RANKING[kind])
    for kind in KINDS:
        s = by_kind.get(kind, {})
        name = f"background within {TARGET_BACKGROUND_MARGIN:g} {kind}>={TARGET_BACKGROUND_SHARE:g}"
        out[name] = _at_least(s.get("background_within"), TARGET_BACKGROUND_SHARE)
    median, worst = TARGET_FOREARM_MEDIAN_MM, TARGET_FOREARM_WORST_MM
    out[f"forearm median_mm<={median:g}"] = _at_most(fore["forearm_median_mm"], median)
    out[f"forearm max_mm<={worst:g}"] = _at_most(fore["forearm_max_mm"], worst)
    for kind in KINDS:
        s = by_kind.get(kind, {})
        out[f"quality auc {kind}>={TARGET_AUC[kind]:g}"] = _at_least(s.get("quality_auc"), TARGET_AUC[kind])
    for kind in KINDS:
        s = by_kind.get(kind, {})
        out[f"lost detected {kind}>={TARGET_DETECTION:g}"] = _at_least(s.get("lost_detected"), TARGET_DETECTION)
        name = f"lost false alarms {kind}<={TARGET_FALSE_ALARM:g}"
        out[name] = _at_most(s.get("lost_false_alarms"), TARGET_FALSE_ALARM)
    return out


def show(result: dict) -> None:
    starts = ", ".join(result.get("starts", STARTS)[1:])
    cols = ["data", "density", "frames", "voxels", "truth_median_mm", "truth_max_mm", "share_median",
            "background_median", "background_within", "ms_per_fit"]  # fmt: skip
    title = "\nfits started at the truth (WIDE_BASIN): error, background weight against the clutter share"
    print_table(result["rows"], cols, title=title)
    cols = ["data", "density", "far_pairs", "ranking", "good_fits", "bad_fits", "quality_auc", "lost_detected",
            "lost_false_alarms"]  # fmt: skip
    print_table(result["rows"], cols, title=f"\nall starts (truth, {starts}): ranking, quality, lost")
    cols = ["density", "kind", "data_sets", "ranking", "background_within", "forearm_median_mm", "forearm_max_mm",
            "quality_auc", "lost_detected", "lost_false_alarms", "truth_median_mm"]  # fmt: skip
    print_table(result["summary"], cols, title="\npooled over the data sets of each kind")
    for density, targets in result["targets"].items():
        print_targets(targets, f"targets (issue 20), density {density!r}")


SUITE = Suite("likelihood", "does the objective peak at the hand: ranking, background weight, forearm, quality/lost",
              LikelihoodBenchConfig, run, show)  # fmt: skip
