"""Suite ``ecm``: tracking throughput against batch size and voxel size, ``exact`` and ``paper`` side by side.

Public API only (:func:`torchhand.estimate.em.ecm`, :func:`torchhand.estimate.tracker.track`); inputs from fixed
seeds; timed through :func:`benchmarks.timing.measure` (warm-up whose output gives the accuracy columns, CUDA
sync inside the timed region, median and IQR, adaptive repeats).

Workloads (``EcmBenchConfig.workloads``):

- ``tracking``: one ``ecm`` fit per frame (``ECMConfig`` defaults) of filled-cylinder voxels of random in-limit
  poses (:func:`benchmarks.workloads.benchmark_frames`, one pool per voxel size and method, the first ``b``
  frames per batch), started from the true pose perturbed; method ``exact`` on the whole sweep, ``paper`` at a
  subset (``paper_batches`` at ``paper_voxel_size``).
- ``sequences``: ``sequences`` random motions of ``sequence_frames`` frames (seeds 100, 101, ...), filled
  cylinders at ``sequence_voxel_size``, tracked together and one alone, with each method's protocol: ``exact``
  starts frames from a constant-velocity prediction (the tracker's default), ``paper`` from the previous
  estimate (the paper's warm start).

Targets (reported, not asserted; ``exact``): 64 sequences tracked together >= 300 frames/s, one sequence
<= 20 ms per frame, on CUDA >= 50,000 frames/s at the largest batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import torch

from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import (
    QUICK_TIMING,
    TimingConfig,
    check_device,
    measure,
    per_frame,
    print_table,
    print_targets,
)
from benchmarks.workloads import RandomFrames, keypoint_error_mm
from torchhand.errors import TorchhandError
from torchhand.estimate.em import ECMConfig, ecm
from torchhand.estimate.track_config import TrackConfig
from torchhand.estimate.tracker import track
from torchhand.eval.metrics import PAPER_SECONDS_PER_FRAME
from torchhand.hand import motions
from torchhand.hand.model import HandModel
from torchhand.layout import NUM_PARAMS
from torchhand.observe.simulate import SimulationConfig, simulate_voxels

__all__ = ["EcmBenchConfig", "bench_tracking", "bench_sequences", "track_with_protocol", "run", "show", "SUITE"]

WORKLOADS = ("tracking", "sequences")
METHODS = ("exact", "paper")
#: the number of sequences the batched-throughput target is stated for
TARGET_SEQUENCES = 64


@dataclass
class EcmBenchConfig(SuiteConfig):
    """Settings of the ``ecm`` suite.

    Attributes:
        workloads: which of ``"tracking"`` and ``"sequences"`` to run.
        track_batches, voxel_sizes: the ``exact`` sweep of ``tracking`` (frames per call; voxel edge in m).
        paper_batches, paper_voxel_size: the subset timed with the paper's M-step.
        random_frames: the random frames of ``tracking`` (seed, perturbation of the start, palm placement).
        sequences, sequence_frames, sequence_voxel_size: the ``sequences`` workload.
        sequence_timing: its repeats (a whole tracking run is long: one warm-up and few repeats).
    """

    workloads: tuple[str, ...] = WORKLOADS
    track_batches: tuple[int, ...] = (1, 8, 64, 256)
    voxel_sizes: tuple[float, ...] = (0.003, 0.004, 0.005)
    paper_batches: tuple[int, ...] = (1, 64)
    paper_voxel_size: float = 0.004
    random_frames: RandomFrames = field(default_factory=RandomFrames)
    sequences: int = TARGET_SEQUENCES
    sequence_frames: int = 10
    sequence_voxel_size: float = 0.004
    sequence_timing: TimingConfig = field(default_factory=lambda: TimingConfig(min_repeats=1, max_repeats=5))

    QUICK: ClassVar[dict] = {
        "track_batches": (1, 8), "voxel_sizes": (0.005,), "paper_batches": (1,), "paper_voxel_size": 0.005,
        "sequences": 8, "sequence_frames": 5, "sequence_timing": QUICK_TIMING,
    }  # fmt: skip
    CUDA: ClassVar[dict] = {"track_batches": (1, 8, 64, 256, 1024, 4096), "paper_batches": (1, 64, 1024)}

    def __post_init__(self) -> None:
        unknown = set(self.workloads) - set(WORKLOADS)
        if unknown or not self.workloads:
            raise TorchhandError(f"workloads: expected some of {list(WORKLOADS)}, got {list(self.workloads)}")
        check_positive(
            self, ints=("track_batches", "paper_batches", "sequences", "sequence_frames"),
            floats=("voxel_sizes", "paper_voxel_size", "sequence_voxel_size"),
        )  # fmt: skip


# ---------------------------------------------------------------------------------------------- tracking
def bench_tracking(
    model: HandModel, batches: tuple[int, ...], voxel_sizes: tuple[float, ...], method: str, config: EcmBenchConfig
) -> list[dict]:
    """Rows per voxel size and batch size of one ``ecm`` fit per frame: ms/frame, frames/s, mean voxels per
    frame, mean iterations, the fraction converged and the mean / worst keypoint error (mm) before and after."""
    dev = model.device
    ecm_cfg = ECMConfig(method=method)
    rows = []
    for vs in voxel_sizes:
        pool = config.random_frames.make(model, max(batches), vs)
        for b in batches:
            pts, mask = pool.points[:b], pool.mask[:b]
            n = int(mask.sum(1).max())
            pts, mask, init = pts[:, :n].contiguous(), mask[:, :n].contiguous(), pool.init[:b]
            (pose, _, info), t = measure(
                lambda p=pts, m=mask, i=init: ecm(model, p, m, i, config=ecm_cfg), dev, config.timing
            )
            kt = model.keypoints(pool.truth[:b])
            err = keypoint_error_mm(model, pose, kt)
            err0 = keypoint_error_mm(model, init, kt)
            rows.append(
                {"method": method, "voxel_size_mm": vs * 1e3, "batch": b,
                 "voxels_per_frame": mask.sum(1).float().mean().item()}
                | per_frame(t, b)
                | {
                    "iterations_mean": info.iterations.float().mean().item(),
                    "converged_frac": info.converged.float().mean().item(),
                    "init_err_mm": err0.mean().item(),
                    "kp_err_mm": err.mean().item(),
                    "kp_err_mm_max": err.max().item(),
                }
            )  # fmt: skip
    return rows


def side_by_side(rows: list[dict], keys: tuple[str, ...], value: str = "ms_per_frame") -> list[dict]:
    """Rows measured with both methods at the same ``keys``: each method's ``value`` and ``paper / exact``."""
    by = {(r["method"], *(r[k] for k in keys)): r for r in rows}
    out = []
    for r in rows:
        if r["method"] != "exact" or ("paper", *(r[k] for k in keys)) not in by:
            continue
        p = by[("paper", *(r[k] for k in keys))]
        out.append(
            {k: r[k] for k in keys}
            | {f"exact_{value}": r[value], f"paper_{value}": p[value], "paper/exact": p[value] / r[value]}
            | {f"exact_{e}": r[e] for e in ("kp_err_mm",) if e in r}
            | {f"paper_{e}": p[e] for e in ("kp_err_mm",) if e in p}
        )
    return out


# ---------------------------------------------------------------------------------------------- sequences
def track_with_protocol(model: HandModel, points, mask, init, method: str, outliers: bool = True):
    """:func:`~torchhand.estimate.tracker.track` with one method's protocol: ``exact`` starts frames from a
    constant-velocity prediction (the tracker's default), ``paper`` from the previous estimate, as the paper."""
    cfg = TrackConfig(ecm=ECMConfig(method=method, outliers=outliers), velocity=method == "exact")
    return track(model, points, mask, init_pose=init, config=cfg)


def bench_sequences(model: HandModel, config: EcmBenchConfig) -> list[dict]:
    """Rows per method of ``sequences`` sequences tracked together and one alone: frames/s, ms/frame, the
    speed-up over the paper's 6.46 s per frame, mean iterations and keypoint error."""
    dev = model.device
    S, T = config.sequences, config.sequence_frames
    seqs = torch.stack([motions.random_motion(model, T, seed=100 + i) for i in range(S)])  # (S, T, 27)
    flat = seqs.reshape(S * T, NUM_PARAMS)
    pts, mask, _ = simulate_voxels(model, flat, SimulationConfig(voxel_size=config.sequence_voxel_size))
    pts, mask = pts.reshape(S, T, -1, 3), mask.reshape(S, T, -1)
    rows = []
    for method in METHODS:
        for n in dict.fromkeys((S, 1)):
            res, t = measure(
                lambda n=n, m=method: track_with_protocol(model, pts[:n], mask[:n], seqs[:n, 0], m),
                dev,
                config.sequence_timing,
            )
            truth = seqs[:n].reshape(-1, NUM_PARAMS)
            err = keypoint_error_mm(model, res.pose.reshape(-1, NUM_PARAMS), model.keypoints(truth))
            f = per_frame(t, n * T)
            rows.append(
                {
                    "method": method,
                    "sequences": n,
                    "frames": n * T,
                    "voxels_per_frame": mask[:n].sum(-1).float().mean().item(),
                    "frames_per_s": f["frames_per_s"],
                    "ms_per_frame": f["ms_per_frame"],
                    "ms_per_frame_iqr": f["ms_per_frame_iqr"],
                    "repeats": f["repeats"],
                    "speedup_vs_paper": PAPER_SECONDS_PER_FRAME / (f["ms_per_frame"] * 1e-3),
                    "iterations": res.iterations.float().mean().item(),
                    "kp_mean_mm": err.mean().item(),
                }
            )
    return rows


# ---------------------------------------------------------------------------------------------- suite
def _targets(result: dict, dev: torch.device) -> dict:
    seq = {(r["method"], r["sequences"]): r for r in result.get("sequences", [])}
    together = seq.get(("exact", TARGET_SEQUENCES))
    alone = seq.get(("exact", 1))
    exact = [r for r in result.get("tracking", []) if r["method"] == "exact"]
    if dev.type != "cuda":
        gpu = "not applicable on cpu"
    else:
        gpu = max(r["frames_per_s"] for r in exact) >= 50000 if exact else None
    return {
        f"5_batch{TARGET_SEQUENCES}_ge_300fps": None if together is None else together["frames_per_s"] >= 300,
        "5_single_le_20ms": None if alone is None else alone["ms_per_frame"] <= 20,
        "5_gpu_ge_50000fps": gpu,
    }


def run(config: EcmBenchConfig) -> dict:
    """The ``ecm`` suite: ``tracking`` and ``sequences`` rows, their side-by-side tables and the targets."""
    dev = check_device(config.device)
    model = HandModel().to(dev)
    out: dict = {"dtype": str(model.dtype).removeprefix("torch."), "paper_seconds_per_frame": PAPER_SECONDS_PER_FRAME}
    if "tracking" in config.workloads:
        rows = bench_tracking(model, config.track_batches, config.voxel_sizes, "exact", config)
        rows += bench_tracking(model, config.paper_batches, (config.paper_voxel_size,), "paper", config)
        out["tracking"] = rows
        out["tracking_side_by_side"] = side_by_side(rows, ("voxel_size_mm", "batch"))
    if "sequences" in config.workloads:
        out["sequences"] = bench_sequences(model, config)
        out["sequences_side_by_side"] = side_by_side(out["sequences"], ("sequences",), "frames_per_s")
    out["targets"] = _targets(out, dev)
    return out


def show(result: dict) -> None:
    if "tracking" in result:
        cols = ["method", "voxel_size_mm", "batch", "voxels_per_frame", "ms_per_frame", "ms_per_frame_iqr",
                "frames_per_s", "iterations_mean", "converged_frac", "init_err_mm", "kp_err_mm",
                "kp_err_mm_max"]  # fmt: skip
        print_table(result["tracking"], cols, title="\ntracking: one ECM fit per frame (ECMConfig defaults)")
        side = result["tracking_side_by_side"]
        if side:
            print_table(side, list(side[0]), title="exact and paper M-step on the same settings")
    if "sequences" in result:
        rows = result["sequences"]
        print_table(rows, list(rows[0]), title="\nsequences tracked together and alone (each method's protocol)")
    print_targets(result["targets"], "targets (exact M-step)")


SUITE = Suite("ecm", "ECM tracking throughput against batch and voxel size, exact and paper M-step",
              EcmBenchConfig, run, show)  # fmt: skip
