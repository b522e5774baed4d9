"""The evaluation report: per-sequence records in, ``report.json``, ``per_sequence.csv`` and PNG plots out.

:class:`SequenceRecord` (a tracked sequence) and :class:`SkippedFile` are what the evaluation collects;
:func:`build_report` scores them (:func:`torchhand.eval.metrics.summarize`) into the report dict, which
:func:`write_csv` and :func:`write_plots` render; the report's content is described in the README
("Eval reports"). Every file is written atomically.
"""

from __future__ import annotations

import csv
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from torchhand.atomic import atomic_open
from torchhand.eval.metrics import joint_angle_summary, mean_keypoint_error, summarize

__all__ = [
    "REPORT_FORMAT",
    "REPORT_VERSION",
    "SequenceRecord",
    "SkippedFile",
    "ProcessTiming",
    "sequence_name",
    "tracking_stats",
    "summary",
    "build_report",
    "CSV_COLUMNS",
    "write_csv",
    "write_plots",
]

REPORT_FORMAT = "torchhand.eval"
REPORT_VERSION = 1


@dataclass
class SequenceRecord:
    """One tracked sequence: where it came from, its ground truth and estimates (CPU), how it was tracked.

    Attributes:
        index: the file's place in the sorted inputs. path: the file. carved: its voxels were carved.
        mean_voxels: mean voxel count per frame.
        true_keypoints: ``(T, 21, 3)`` float64. true_pose: ``(T, 27)`` float64, or None.
        pose: ``(T, 27)``, keypoints: ``(T, 21, 3)``, iterations, converged, empty: ``(T,)``: the estimates.
        batch: which batch of its process tracked it. batch_seconds: that batch's tracking time.
        batch_frames: the frames of that batch (all its sequences).
    """

    index: int
    path: str
    carved: bool
    mean_voxels: float
    true_keypoints: torch.Tensor
    true_pose: torch.Tensor | None
    pose: torch.Tensor
    keypoints: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    empty: torch.Tensor
    batch: int
    batch_seconds: float
    batch_frames: int

    @property
    def frames(self) -> int:
        """T."""
        return int(self.keypoints.shape[0])


@dataclass
class SkippedFile:
    """An input file that was not evaluated, and why."""

    index: int
    path: str
    reason: str


@dataclass
class ProcessTiming:
    """What one process tracked, on which device, in how many seconds (tracking alone)."""

    rank: int
    device: str
    sequences: int
    frames: int
    track_seconds: float


def sequence_name(index: int, path: str) -> str:
    """The sequence's name in the report and its plot files: ``"007_stem"`` (the stem made file-name safe)."""
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(path).stem) or "sequence"
    return f"{index:03d}_{stem}"


def tracking_stats(iterations: torch.Tensor, converged: torch.Tensor, empty: torch.Tensor) -> dict[str, float]:
    """Mean iterations, the converged fraction and the number of empty frames of ``(F,)`` per-frame results."""
    return {
        "mean_iterations": float(iterations.double().mean()) if iterations.numel() else 0.0,
        "converged_fraction": float(converged.double().mean()) if converged.numel() else 0.0,
        "empty_frames": int(empty.sum()),
    }


def summary(records: list[SequenceRecord], failure_threshold: float) -> dict:
    """:func:`~torchhand.eval.metrics.summarize` of the records' frames pooled; joint angles over the frames with
    a true pose (None when no record has one)."""
    kp = torch.cat([r.keypoints.double() for r in records])
    true = torch.cat([r.true_keypoints for r in records])
    with_pose = [r for r in records if r.true_pose is not None]
    if len(with_pose) == len(records):
        pred_pose = torch.cat([r.pose.double() for r in records])
        true_pose = torch.cat([r.true_pose for r in records])
        return summarize(kp, true, pred_pose, true_pose, failure_threshold=failure_threshold)
    out = summarize(kp, true, failure_threshold=failure_threshold)
    if with_pose:
        out["joint_angles"] = joint_angle_summary(
            torch.cat([r.pose.double() for r in with_pose]), torch.cat([r.true_pose for r in with_pose])
        )
    return out


def build_report(
    config: Any,
    done: list[SequenceRecord],
    skipped: list[SkippedFile],
    world_size: int,
    timing: dict,
    machine: dict,
) -> dict:
    """The report dict (without ``plots``): format, machine, settings (``config``, an :class:`EvalConfig`),
    timing, overall and per-sequence metrics and tracking statistics, skipped files."""
    sequences = []
    for r in done:
        sequences.append(
            {
                "index": r.index,
                "name": sequence_name(r.index, r.path),
                "path": r.path,
                "frames": r.frames,
                "mean_voxels": r.mean_voxels,
                "carved": r.carved,
                "metrics": summary([r], config.failure_threshold),
                "tracking": tracking_stats(r.iterations, r.converged, r.empty),
                "timing": {
                    "batch": r.batch,
                    "batch_seconds": r.batch_seconds,
                    "batch_frames_per_second": r.batch_frames / max(r.batch_seconds, 1e-12),
                },
            }
        )
    overall = {
        "sequences": len(done),
        "frames": sum(s["frames"] for s in sequences),
        "metrics": summary(done, config.failure_threshold),
        "tracking": tracking_stats(
            torch.cat([r.iterations for r in done]),
            torch.cat([r.converged for r in done]),
            torch.cat([r.empty for r in done]),
        ),
    }
    settings = {k: v for k, v in asdict(config).items() if k not in ("inputs", "out")}
    settings["inputs"] = [str(p) for p in config.inputs]
    return {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "machine": machine,
        "processes": world_size,
        "settings": settings,
        "timing": timing,
        "overall": overall,
        "sequences": sequences,
        "skipped": [asdict(s) for s in skipped],
    }


CSV_COLUMNS = [
    "index", "name", "path", "frames", "mean_voxels", "carved", "mean_mm", "median_mm", "worst_frame_mm", "max_mm",
    "auc", "failure_rate", "joint_angle_mean_deg", "mean_iterations", "converged_fraction", "empty_frames",
    "batch_frames_per_second",
]  # fmt: skip


def write_csv(path: str | os.PathLike, sequences: list[dict]) -> None:
    """``per_sequence.csv``: one row of :data:`CSV_COLUMNS` per entry of the report's ``sequences``."""
    with atomic_open(path) as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, lineterminator="\n")
        w.writeheader()
        for s in sequences:
            m, ja = s["metrics"], s["metrics"]["joint_angles"]
            w.writerow(
                {
                    "index": s["index"], "name": s["name"], "path": s["path"], "frames": s["frames"],
                    "mean_voxels": f"{s['mean_voxels']:.1f}", "carved": int(s["carved"]),
                    **{k: f"{m[k]:.6g}" for k in ("mean_mm", "median_mm", "worst_frame_mm", "max_mm", "auc")},
                    "failure_rate": f"{m['failure_rate']:.6g}",
                    "joint_angle_mean_deg": "" if ja is None else f"{ja['mean_deg']:.6g}",
                    **{k: s["tracking"][k] for k in ("mean_iterations", "converged_fraction", "empty_frames")},
                    "batch_frames_per_second": f"{s['timing']['batch_frames_per_second']:.6g}",
                }
            )  # fmt: skip


def write_plots(out: Path, sequences: list[dict], records: list[SequenceRecord], overall: dict) -> dict:
    """``plots/``: the worst-keypoint curve of all frames and of each sequence, each sequence's error over time.

    Returns the report's ``plots`` entry: ``{"overall_curve": path, "sequences": {name: {"curve": path,
    "error_over_time": path}}}``, paths relative to ``out``.
    """
    from torchhand import viz

    plots = out / "plots"

    def curve(m):
        return m["curve"]["thresholds_mm"], m["curve"]["fractions"]

    def saved(p: Path) -> str:
        return str(p.relative_to(out))

    label = f"all ({overall['metrics']['frames']} frames, AUC {overall['metrics']['auc']:.3f})"
    listing: dict = {
        "overall_curve": saved(
            viz.plot_curve(
                {label: curve(overall["metrics"])},
                plots / "curve_overall.png",
                title="worst keypoint error, all sequences",
            )
        ),
        "sequences": {},
    }
    for s, r in zip(sequences, records):
        name = s["name"]
        c = viz.plot_curve(
            {f"{name} (AUC {s['metrics']['auc']:.3f})": curve(s["metrics"])},
            plots / f"curve_{name}.png",
            title=f"worst keypoint error, {name}",
        )
        e = viz.plot_error_over_time(
            {"mean keypoint error": mean_keypoint_error(r.keypoints.double(), r.true_keypoints) * 1e3},
            plots / f"error_{name}.png",
            title=name,
        )
        listing["sequences"][name] = {"curve": saved(c), "error_over_time": saved(e)}
    return listing
