"""The evaluation report: per-sequence records in, ``report.json``, ``per_sequence.csv`` and PNG plots out.

:class:`SequenceRecord` (a tracked sequence) and :class:`SkippedFile` are what the evaluation collects;
:func:`build_report` scores them (:func:`torchhand.eval.metrics.summarize`) into the report dict, which
:func:`write_csv` and :func:`write_plots` render and :func:`write_report` writes as a whole; the report's content
is described in the README ("Eval reports"). Every file is written atomically.

A sequence whose frames all had no voxels has nothing to score: it is listed with ``"status": "failed"`` and
the reason, its error statistics are None, and it adds no frame to the overall statistics.

:func:`write_report` keeps the folder consistent when it is interrupted: ``report.json`` is removed first and
written last, and it lists every file of the report (``files``: path -> bytes and SHA-256); plots and result files
of sequences no longer in the report are removed before it is written. A folder without ``report.json`` holds no
finished report (``torchhand eval --resume`` completes it).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import os
import re
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch

from torchhand.atomic import atomic_open, atomic_write_text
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
    "write_report",
    "RESULTS_FOLDER",
]

#: the report folder's subfolder of per-sequence result files (``results/NAME.h5``, see ``torchhand.eval.evaluation``)
RESULTS_FOLDER = "results"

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
        sparse: ``(T,)`` bool, frames with far fewer voxels than the hand predicts (None: not known, none counted).
        quality: ``(T,)`` the fits' quality (:class:`~torchhand.estimate.TrackResult`; a value below 0, as
            :data:`~torchhand.data.result.QUALITY_NOT_RECORDED`, where it was not recorded) and lost: ``(T,)``
            bool, the fits judged lost by it (None: not known).
        resumed: the estimates come from a result file of an earlier run (``--resume``); the batch entries are
        that run's. result: the result file, relative to the report folder (None: not stored).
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
    sparse: torch.Tensor | None = None
    quality: torch.Tensor | None = None
    lost: torch.Tensor | None = None
    resumed: bool = False
    result: str | None = None

    @property
    def frames(self) -> int:
        """T."""
        return int(self.keypoints.shape[0])

    @property
    def sparse_flags(self) -> torch.Tensor:
        """``sparse``, or all False when it is None."""
        return torch.zeros_like(self.empty) if self.sparse is None else self.sparse


@dataclass
class SkippedFile:
    """An input file that was not evaluated, and why."""

    index: int
    path: str
    reason: str


@dataclass
class ProcessTiming:
    """What one process tracked, on which device, in how many seconds (tracking alone); ``resumed``: how many of
    its sequences came from stored results instead (not counted in ``sequences`` and ``frames``)."""

    rank: int
    device: str
    sequences: int
    frames: int
    track_seconds: float
    resumed: int = 0


def sequence_name(index: int, path: str) -> str:
    """The sequence's name in the report and its plot files: ``"007_stem"`` (the stem made file-name safe)."""
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(path).stem) or "sequence"
    return f"{index:03d}_{stem}"


def tracking_stats(
    iterations: torch.Tensor,
    converged: torch.Tensor,
    empty: torch.Tensor,
    sparse: torch.Tensor | None = None,
    quality: torch.Tensor | None = None,
    lost: torch.Tensor | None = None,
) -> dict[str, float | int | None]:
    """Mean iterations, the converged fraction and the numbers of empty and sparse frames of ``(F,)`` per-frame
    results, and of the fitted frames (neither empty nor sparse) whose ``quality`` was recorded (>= 0): the lost
    ones (``lost_frames``), their share (``lost_share``) and the mean quality (``mean_quality``); both None when
    no fitted frame has a recorded quality (``quality`` None: none has)."""
    fitted = ~empty.bool() if sparse is None else ~(empty.bool() | sparse.bool())
    judged = fitted & (quality >= 0) if quality is not None else torch.zeros_like(fitted)
    n = int(judged.sum())
    n_lost = 0 if lost is None or not n else int((lost.bool() & judged).sum())
    return {
        "mean_iterations": float(iterations.double().mean()) if iterations.numel() else 0.0,
        "converged_fraction": float(converged.double().mean()) if converged.numel() else 0.0,
        "empty_frames": int(empty.sum()),
        "sparse_frames": 0 if sparse is None else int(sparse.sum()),
        "lost_frames": n_lost,
        "lost_share": n_lost / n if n else None,
        "mean_quality": float(quality[judged].double().mean()) if n else None,
    }


def _pooled(records: list[SequenceRecord], name: str) -> torch.Tensor | None:
    """The records' ``name`` (``quality`` or ``lost``) pooled ``(F,)``: not recorded (-1, False) where a record has
    none; None when none has."""
    if all(getattr(r, name) is None for r in records):
        return None
    fill = -1.0 if name == "quality" else False
    parts = [getattr(r, name) if getattr(r, name) is not None else torch.full((r.frames,), fill) for r in records]
    return torch.cat([p.double() if name == "quality" else p.bool() for p in parts])


def summary(records: list[SequenceRecord], failure_threshold: float) -> dict:
    """:func:`~torchhand.eval.metrics.summarize` of the records' frames pooled (empty frames left out, empty and
    sparse frames counted); joint angles over the frames with a true pose (None when no record has one)."""
    kp = torch.cat([r.keypoints.double() for r in records])
    true = torch.cat([r.true_keypoints for r in records])
    flags = {
        "empty": torch.cat([r.empty.bool() for r in records]),
        "sparse": torch.cat([r.sparse_flags.bool() for r in records]),
    }
    with_pose = [r for r in records if r.true_pose is not None]
    if len(with_pose) == len(records):
        pred_pose = torch.cat([r.pose.double() for r in records])
        true_pose = torch.cat([r.true_pose for r in records])
        return summarize(kp, true, pred_pose, true_pose, failure_threshold=failure_threshold, **flags)
    out = summarize(kp, true, failure_threshold=failure_threshold, **flags)
    if with_pose:
        keep = torch.cat([~r.empty.bool() for r in with_pose])
        if bool(keep.any()):
            out["joint_angles"] = joint_angle_summary(
                torch.cat([r.pose.double() for r in with_pose])[keep], torch.cat([r.true_pose for r in with_pose])[keep]
            )
    return out


def failure_reason(record: SequenceRecord) -> str | None:
    """Why a tracked sequence has no score (every frame without voxels), or None when it has one."""
    if bool(record.empty.bool().all()):
        return f"no voxels in any of its {record.frames} frames"
    return None


def build_report(
    config: Any,
    done: list[SequenceRecord],
    skipped: list[SkippedFile],
    world_size: int,
    timing: dict,
    machine: dict,
) -> dict:
    """The report dict (without ``plots`` and ``files``): format, machine, settings (``config``, an
    :class:`EvalConfig`; its ``track`` as :meth:`TrackConfig.to_dict`), timing, overall and per-sequence metrics
    and tracking statistics (a sequence without a frame to score has ``"status": "failed"`` and a ``reason``, and
    is named in the overall ``failed``), skipped files."""
    sequences = []
    for r in done:
        reason = failure_reason(r)
        sequences.append(
            {
                "index": r.index,
                "name": sequence_name(r.index, r.path),
                "path": r.path,
                "frames": r.frames,
                "mean_voxels": r.mean_voxels,
                "carved": r.carved,
                "status": "ok" if reason is None else "failed",
                "reason": reason,
                "result": r.result,
                "metrics": summary([r], config.failure_threshold),
                "tracking": tracking_stats(
                    r.iterations, r.converged, r.empty, r.sparse_flags, _pooled([r], "quality"), _pooled([r], "lost")
                ),
                "timing": {
                    "batch": r.batch,
                    "batch_seconds": r.batch_seconds,
                    "batch_frames_per_second": r.batch_frames / max(r.batch_seconds, 1e-12),
                    "resumed": r.resumed,
                },
            }
        )
    overall = {
        "sequences": len(done),
        "frames": sum(s["frames"] for s in sequences),
        "failed": [s["name"] for s in sequences if s["status"] == "failed"],
        "metrics": summary(done, config.failure_threshold),
        "tracking": tracking_stats(
            torch.cat([r.iterations for r in done]),
            torch.cat([r.converged for r in done]),
            torch.cat([r.empty for r in done]),
            torch.cat([r.sparse_flags for r in done]),
            _pooled(done, "quality"),
            _pooled(done, "lost"),
        ),
    }
    settings = {f.name: getattr(config, f.name) for f in fields(config) if f.name not in ("inputs", "out")}
    settings["track"] = config.track.to_dict()  # every tracking setting, by section (TrackConfig.to_dict)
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
    "batch_frames_per_second", "sparse_frames", "lost_frames", "lost_share", "mean_quality", "status",
]  # fmt: skip


def _num(x) -> str:
    """A CSV cell: ``""`` for a statistic that was not measured (None)."""
    return "" if x is None else f"{x:.6g}"


def write_csv(path: str | os.PathLike, sequences: list[dict]) -> None:
    """``per_sequence.csv``: one row of :data:`CSV_COLUMNS` per entry of the report's ``sequences`` (an empty cell
    for a statistic a failed sequence does not have)."""
    with atomic_open(path) as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, lineterminator="\n")
        w.writeheader()
        for s in sequences:
            m, ja = s["metrics"], s["metrics"]["joint_angles"]
            w.writerow(
                {
                    "index": s["index"], "name": s["name"], "path": s["path"], "frames": s["frames"],
                    "mean_voxels": f"{s['mean_voxels']:.1f}", "carved": int(s["carved"]),
                    **{k: _num(m[k]) for k in ("mean_mm", "median_mm", "worst_frame_mm", "max_mm", "auc")},
                    "failure_rate": _num(m["failure_rate"]),
                    "joint_angle_mean_deg": "" if ja is None else _num(ja["mean_deg"]),
                    **{k: s["tracking"][k] for k in ("mean_iterations", "converged_fraction", "empty_frames")},
                    "batch_frames_per_second": f"{s['timing']['batch_frames_per_second']:.6g}",
                    "sparse_frames": s["tracking"].get("sparse_frames", 0),
                    "lost_frames": s["tracking"].get("lost_frames", 0),
                    **{k: _num(s["tracking"].get(k)) for k in ("lost_share", "mean_quality")},
                    "status": s.get("status", "ok"),
                }
            )  # fmt: skip


def write_plots(out: Path, sequences: list[dict], records: list[SequenceRecord], overall: dict) -> dict:
    """``plots/``: the worst-keypoint curve of all frames and of each sequence, each sequence's error over time
    (a gap at each frame without voxels).

    Returns the report's ``plots`` entry: ``{"overall_curve": path, "sequences": {name: {"curve": path,
    "error_over_time": path}}}``, paths relative to ``out``; a sequence (or all of them) without a frame to score
    has no plots (None).
    """
    from torchhand.eval import plots as figures

    plots = out / "plots"

    def curve(m):
        return m["curve"]["thresholds_mm"], m["curve"]["fractions"]

    def saved(p: Path) -> str:
        return str(p.relative_to(out))

    m_all = overall["metrics"]
    listing: dict = {"overall_curve": None, "sequences": {}}
    if m_all["auc"] is not None:
        label = f"all ({m_all['scored_frames']} frames, AUC {m_all['auc']:.3f})"
        listing["overall_curve"] = saved(
            figures.plot_curve(
                {label: curve(m_all)}, plots / "curve_overall.png", title="worst keypoint error, all sequences"
            )
        )
    for s, r in zip(sequences, records):
        name = s["name"]
        if s["metrics"]["auc"] is None:
            listing["sequences"][name] = {"curve": None, "error_over_time": None}
            continue
        c = figures.plot_curve(
            {f"{name} (AUC {s['metrics']['auc']:.3f})": curve(s["metrics"])},
            plots / f"curve_{name}.png",
            title=f"worst keypoint error, {name}",
        )
        err = mean_keypoint_error(r.keypoints.double(), r.true_keypoints) * 1e3
        err = torch.where(r.empty.bool(), torch.nan, err)
        e = figures.plot_error_over_time({"mean keypoint error": err}, plots / f"error_{name}.png", title=name)
        listing["sequences"][name] = {"curve": saved(c), "error_over_time": saved(e)}
    return listing


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


#: the files of a report folder that :func:`write_report` owns (and removes when the report no longer lists them)
_OWNED = (("plots", re.compile(r"(curve|error)_.+\.png")), (RESULTS_FOLDER, re.compile(r"\d{3,}_.+\.h5")))


def write_report(out: str | os.PathLike, report: dict, records: list[SequenceRecord], plots: bool = True) -> dict:
    """Write the report folder ``out``: ``per_sequence.csv``, ``plots/`` (when ``plots``) and ``report.json``.

    ``report.json`` is removed first and written last; it gains ``plots`` (:func:`write_plots`, or None) and
    ``files``: ``{path relative to out: {"bytes": n, "sha256": hex}}`` for the CSV, the plots and the sequences'
    result files (``results/``). Plots (``plots/curve_*.png``, ``plots/error_*.png``) and result files
    (``results/NNN_*.h5``) that the new report does not list are removed before ``report.json`` is written, so a
    report never sits beside files of another one; other files in the folder are left alone.

    Returns ``report`` (completed).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(FileNotFoundError):
        os.unlink(out / "report.json")
    sequences = report["sequences"]
    report["plots"] = write_plots(out, sequences, records, report["overall"]) if plots else None
    write_csv(out / "per_sequence.csv", sequences)
    listed = ["per_sequence.csv"]
    if report["plots"] is not None:
        listed.append(report["plots"]["overall_curve"])
        listed += [p for entry in report["plots"]["sequences"].values() for p in entry.values()]
    listed += [s["result"] for s in sequences]
    listed = [p for p in listed if p is not None]
    keep = {str(Path(p)) for p in listed}
    for folder, pattern in _OWNED:
        d = out / folder
        if not d.is_dir():
            continue
        for f in d.iterdir():
            if pattern.fullmatch(f.name) and f.is_file() and str(Path(folder) / f.name) not in keep:
                f.unlink()
        with contextlib.suppress(OSError):
            d.rmdir()  # only when nothing is left in it
    report["files"] = {p: {"bytes": (out / p).stat().st_size, "sha256": _sha256(out / p)} for p in listed}
    atomic_write_text(out / "report.json", json.dumps(report, indent=2) + "\n")
    return report
