"""Evaluation of the tracker on many sequence files: batched tracking, metrics, a report folder.

:func:`evaluate` reads the sequence files of :class:`EvalConfig` (a folder means all its ``*.h5``, sorted),
tracks them together in batches of ``batch_size`` sequences with :func:`torchhand.estimate.tracker.track` (shorter
sequences padded with empty frames, smaller voxel sets with masked points), scores every sequence and all
frames pooled with :func:`torchhand.eval.metrics.summarize` and writes into ``out``:

- ``report.json``: format, machine, settings, timing, per-sequence and overall metrics, skipped files;
- ``per_sequence.csv``: one row of headline numbers per sequence;
- ``plots/``: the worst-keypoint curve (overall and per sequence) and the error over time per sequence.

A file that cannot be read (:class:`~torchhand.errors.FileFormatError`, ``OSError``), cannot be carved, or lacks
the ground truth needed (``/keypoints`` for the metrics, ``/pose`` for ``init="pose"``) is listed under
``"skipped"`` with the reason; if no file is left, :class:`EvaluationError` is raised.

Scale-out: under ``torchrun`` (``WORLD_SIZE`` > 1 in the environment) every process tracks the sequences whose
sorted index ``i`` has ``i % WORLD_SIZE == RANK`` (gloo on CPU; nccl on CUDA with ``cuda:LOCAL_RANK`` per
process), the results are gathered on every rank and rank 0 alone writes the report, which is identical to a
single process's up to the ``timing`` entries and ``processes``.

Per-sequence results do not depend on which sequences share a batch to within float64 rounding (about 1e-12),
hence the default ``dtype="float64"``. In float32 the batch size and the padding change reductions at the
rounding level, which the iterative tracker can grow to about 1e-5 m and a different iteration count.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from torchhand.atomic import atomic_write_text
from torchhand.errors import FileFormatError, TorchhandError
from torchhand.estimate.ecm import ECMConfig

__all__ = [
    "REPORT_FORMAT",
    "EvalConfig",
    "EvaluationError",
    "find_sequences",
    "evaluate",
]

REPORT_FORMAT = "torchhand.eval"
REPORT_VERSION = 1


class EvaluationError(TorchhandError):
    """Nothing to evaluate: no input files, an empty folder, or no readable sequence with ground truth."""


@dataclass
class EvalConfig:
    """Settings of :func:`evaluate` (all recorded in the report).

    Attributes:
        inputs: sequence files and folders (a folder stands for its ``*.h5``, sorted by name).
        out: the report folder.
        method, outliers: the ECM M-step (``"exact"`` / ``"paper"``) and the uniform outlier component.
        init: start frame 0 from the ground-truth ``"pose"`` or from the ground-truth ``"keypoints"`` (fitted).
        velocity: start each frame from a constant-velocity prediction (else from the previous pose).
        device: ``"cpu"``, ``"cuda"``, ``"cuda:1"``; under torchrun with CUDA each rank uses ``cuda:LOCAL_RANK``.
        dtype: ``"float64"`` (results independent of batching) or ``"float32"``.
        batch_size: sequences per :func:`track` call (0: all of a process's sequences in one call).
        voxel_size: voxel edge (m) for carving files without ``/points`` from their silhouettes.
        hand, side: the hand model (:meth:`HandModel.load`).
        plots: write the PNG plots.
        failure_threshold: metres, see :func:`torchhand.eval.metrics.failure_rate`.
    """

    inputs: list[str] = field(default_factory=list)
    out: str = "eval"
    method: str = "exact"
    outliers: bool = True
    init: str = "pose"
    velocity: bool = True
    device: str = "cpu"
    dtype: str = "float64"
    batch_size: int = 32
    voxel_size: float = 0.003
    hand: str | None = None
    side: str = "right"
    plots: bool = True
    failure_threshold: float = 0.020

    def __post_init__(self):
        if self.init not in ("pose", "keypoints"):
            raise TorchhandError(f"init: expected 'pose' or 'keypoints', got {self.init!r}")
        if self.dtype not in ("float32", "float64"):
            raise TorchhandError(f"dtype: expected 'float32' or 'float64', got {self.dtype!r}")
        if self.batch_size < 0:
            raise TorchhandError(f"batch_size: expected >= 0 (0 = all), got {self.batch_size}")
        if not self.voxel_size > 0:
            raise TorchhandError(f"voxel_size: expected > 0, got {self.voxel_size}")
        ECMConfig(method=self.method)  # validates the method


# ---------------------------------------------------------------------------------------------- inputs
def find_sequences(inputs: list[str | os.PathLike]) -> list[Path]:
    """The sequence files of ``inputs``: files as given, folders expanded to their ``*.h5`` sorted by name.

    Repeated files are kept once (first occurrence). Raises ``FileNotFoundError`` for a missing path and
    :class:`EvaluationError` for no inputs or a folder without ``*.h5`` files.
    """
    if not inputs:
        raise EvaluationError("no sequence files or folders given")
    out: list[Path] = []
    seen: set[Path] = set()
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            files = sorted(f for f in p.glob("*.h5") if f.is_file())
            if not files:
                raise EvaluationError(f"folder {str(p)!r} holds no *.h5 sequence files")
        elif p.exists():
            files = [p]
        else:
            raise FileNotFoundError(2, "no such sequence file or folder", str(p))
        for f in files:
            key = f.resolve()
            if key not in seen:
                seen.add(key)
                out.append(f)
    return out


@dataclass
class _Item:
    """One sequence ready to track: CPU tensors ``points (T, N, 3)``, ``mask (T, N)``, ground truth."""

    index: int
    path: str
    points: torch.Tensor
    mask: torch.Tensor
    keypoints: torch.Tensor
    pose: torch.Tensor | None
    carved: bool


class _Skip(Exception):
    pass


def _carve(seq, voxel_size: float, device: str) -> tuple[torch.Tensor, torch.Tensor]:
    from torchhand.observe.simulate import carve_sequence

    if seq.silhouettes is None or seq.cameras_K.shape[0] == 0:
        raise _Skip("no /points and no silhouettes to carve")
    return carve_sequence(seq, voxel_size, None, 1, device)


def _load(index: int, path: str | os.PathLike, config: EvalConfig) -> _Item:
    """Read (and carve, when it has no ``/points``) one sequence; raises ``_Skip(reason)`` to skip the file."""
    from torchhand.data.io import read_sequence

    try:
        seq = read_sequence(path)
    except (FileFormatError, OSError) as e:
        raise _Skip(f"{type(e).__name__}: {e}") from e
    if seq.keypoints is None:
        raise _Skip("no /keypoints ground truth for the metrics")
    if config.init == "pose" and seq.pose is None:
        raise _Skip("no /pose ground truth for init 'pose' (try init 'keypoints')")
    if seq.num_frames == 0:
        raise _Skip("no frames")
    carved = seq.points is None
    if carved:
        try:
            points, mask = _carve(seq, config.voxel_size, config.device)
        except TorchhandError as e:
            raise _Skip(f"carving failed: {type(e).__name__}: {e}") from e
    else:
        points, mask = seq.points, seq.mask
    return _Item(index, str(path), points, mask.bool(), seq.keypoints, seq.pose, carved)


# ---------------------------------------------------------------------------------------------- tracking
def _pad(items: list[_Item], device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """``points (S, T, N, 3)`` and ``mask (S, T, N)``: longest sequence, largest voxel set; padding masked."""
    S = len(items)
    T = max(it.points.shape[0] for it in items)
    N = max(max(it.points.shape[1] for it in items), 1)
    points = torch.zeros(S, T, N, 3, dtype=dtype)
    mask = torch.zeros(S, T, N, dtype=torch.bool)
    for s, it in enumerate(items):
        t, n = it.points.shape[:2]
        points[s, :t, :n] = it.points.to(dtype)
        mask[s, :t, :n] = it.mask
    return points.to(device), mask.to(device)


def _track_batch(model, items: list[_Item], config: EvalConfig) -> tuple[list[dict[str, torch.Tensor]], float]:
    """Track several sequences in one :func:`track` call; returns their per-frame results and the seconds taken.

    Each result is a dict of CPU tensors cut to the sequence's length: ``pose (T, 27)``, ``keypoints (T, 21, 3)``,
    ``iterations``, ``converged``, ``empty`` ``(T,)``.
    """
    from torchhand.estimate.tracker import track

    dev, dt = model.device, model.dtype
    points, mask = _pad(items, dev, dt)
    if config.init == "pose":
        init = {"init_pose": torch.stack([it.pose[0] for it in items]).to(dev, dt)}
    else:
        init = {"init_keypoints": torch.stack([it.keypoints[0] for it in items]).to(dev, dt)}
    ecm_config = ECMConfig(method=config.method, outliers=config.outliers)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    t0 = time.perf_counter()
    res = track(model, points, mask, config=ecm_config, velocity=config.velocity, **init)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    seconds = time.perf_counter() - t0
    out = []
    for s, it in enumerate(items):
        T = it.points.shape[0]
        out.append(
            {
                "pose": res.pose[s, :T].cpu(),
                "keypoints": res.keypoints[s, :T].cpu(),
                "iterations": res.iterations[s, :T].cpu(),
                "converged": res.converged[s, :T].cpu(),
                "empty": res.empty[s, :T].cpu(),
            }
        )
    return out, seconds


def _track_shard(model, indexed: list[tuple[int, Path]], config: EvalConfig) -> tuple[list[dict], float]:
    """Load, track and collect the records of one process's sequences (in index order)."""
    records: list[dict] = []
    seconds = 0.0
    pending: list[_Item] = []
    batch_no = 0

    def flush():
        nonlocal seconds, batch_no
        if not pending:
            return
        results, dt = _track_batch(model, pending, config)
        seconds += dt
        frames = sum(it.points.shape[0] for it in pending)
        for it, r in zip(pending, results):
            records.append(
                {
                    "index": it.index,
                    "path": it.path,
                    "skipped": None,
                    "carved": it.carved,
                    "mean_voxels": float(it.mask.sum(-1).double().mean()),
                    "true_keypoints": it.keypoints.cpu().double(),
                    "true_pose": None if it.pose is None else it.pose.cpu().double(),
                    "batch": batch_no,
                    "batch_seconds": dt,
                    "batch_frames": frames,
                    **r,
                }
            )
        batch_no += 1
        pending.clear()

    limit = config.batch_size or len(indexed)
    for index, path in indexed:
        try:
            pending.append(_load(index, path, config))
        except _Skip as e:
            records.append({"index": index, "path": str(path), "skipped": str(e)})
        if len(pending) >= limit:
            flush()
    flush()
    records.sort(key=lambda r: r["index"])
    return records, seconds


# ---------------------------------------------------------------------------------------------- distributed
@dataclass
class _Dist:
    world_size: int = 1
    rank: int = 0
    local_rank: int = 0
    initialized_here: bool = False


def _dist_env() -> _Dist:
    ws = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if ws <= 1:
        return _Dist()
    return _Dist(ws, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0")))


def _dist_setup(config: EvalConfig) -> tuple[_Dist, str]:
    """Init the process group under torchrun; returns the process's place and its device."""
    d = _dist_env()
    device = config.device
    if d.world_size == 1:
        return d, device
    import torch.distributed as dist

    cuda = torch.device(device).type == "cuda"
    if cuda:
        device = f"cuda:{d.local_rank}"
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        kwargs = {"device_id": torch.device(device)} if cuda else {}
        dist.init_process_group("nccl" if cuda else "gloo", **kwargs)
        d.initialized_here = True
    return d, device


# ---------------------------------------------------------------------------------------------- report
def _name(index: int, path: str) -> str:
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(path).stem) or "sequence"
    return f"{index:03d}_{stem}"


def _tracking_stats(iterations: torch.Tensor, converged: torch.Tensor, empty: torch.Tensor) -> dict[str, float]:
    return {
        "mean_iterations": float(iterations.double().mean()) if iterations.numel() else 0.0,
        "converged_fraction": float(converged.double().mean()) if converged.numel() else 0.0,
        "empty_frames": int(empty.sum()),
    }


def _summary(records: list[dict], failure_threshold: float) -> dict:
    from torchhand.eval.metrics import joint_angle_summary, summarize

    kp = torch.cat([r["keypoints"].double() for r in records])
    true = torch.cat([r["true_keypoints"] for r in records])
    with_pose = [r for r in records if r["true_pose"] is not None]
    if len(with_pose) == len(records):
        pred_pose = torch.cat([r["pose"].double() for r in records])
        true_pose = torch.cat([r["true_pose"] for r in records])
        return summarize(kp, true, pred_pose, true_pose, failure_threshold=failure_threshold)
    out = summarize(kp, true, failure_threshold=failure_threshold)
    if with_pose:
        out["joint_angles"] = joint_angle_summary(
            torch.cat([r["pose"].double() for r in with_pose]), torch.cat([r["true_pose"] for r in with_pose])
        )
    return out


def _write_text(path: Path, text: str) -> None:
    atomic_write_text(path, text)


_CSV_COLUMNS = [
    "index", "name", "path", "frames", "mean_voxels", "carved", "mean_mm", "median_mm", "worst_frame_mm", "max_mm",
    "auc", "failure_rate", "joint_angle_mean_deg", "mean_iterations", "converged_fraction", "empty_frames",
    "batch_frames_per_second",
]  # fmt: skip


def _csv(sequences: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_CSV_COLUMNS, lineterminator="\n")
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
    return buf.getvalue()


def _plots(out: Path, sequences: list[dict], records: list[dict], overall: dict) -> dict:
    from torchhand import viz
    from torchhand.eval.metrics import mean_keypoint_error

    plots = out / "plots"
    listing: dict = {"overall_curve": None, "sequences": {}}

    def curve(m):
        return m["curve"]["thresholds_mm"], m["curve"]["fractions"]

    def saved(p: Path) -> str:
        return str(p.relative_to(out))

    listing["overall_curve"] = saved(
        viz.plot_curve(
            {
                f"all ({overall['metrics']['frames']} frames, AUC {overall['metrics']['auc']:.3f})": curve(
                    overall["metrics"]
                )
            },
            plots / "curve_overall.png",
            title="worst keypoint error, all sequences",
        )
    )
    for s, r in zip(sequences, records):
        name = s["name"]
        c = viz.plot_curve(
            {f"{name} (AUC {s['metrics']['auc']:.3f})": curve(s["metrics"])},
            plots / f"curve_{name}.png",
            title=f"worst keypoint error, {name}",
        )
        e = viz.plot_error_over_time(
            {"mean keypoint error": mean_keypoint_error(r["keypoints"].double(), r["true_keypoints"]) * 1e3},
            plots / f"error_{name}.png",
            title=name,
        )
        listing["sequences"][name] = {"curve": saved(c), "error_over_time": saved(e)}
    return listing


def _report(config: EvalConfig, records: list[dict], world_size: int, timing: dict) -> dict:
    from torchhand.bench.timing import machine_info

    done = [r for r in records if r["skipped"] is None]
    skipped = [{"index": r["index"], "path": r["path"], "reason": r["skipped"]} for r in records if r["skipped"]]
    sequences = []
    for r in done:
        T = int(r["keypoints"].shape[0])
        sequences.append(
            {
                "index": r["index"],
                "name": _name(r["index"], r["path"]),
                "path": r["path"],
                "frames": T,
                "mean_voxels": r["mean_voxels"],
                "carved": r["carved"],
                "metrics": _summary([r], config.failure_threshold),
                "tracking": _tracking_stats(r["iterations"], r["converged"], r["empty"]),
                "timing": {
                    "batch": r["batch"],
                    "batch_seconds": r["batch_seconds"],
                    "batch_frames_per_second": r["batch_frames"] / max(r["batch_seconds"], 1e-12),
                },
            }
        )
    overall = {
        "sequences": len(done),
        "frames": sum(s["frames"] for s in sequences),
        "metrics": _summary(done, config.failure_threshold),
        "tracking": _tracking_stats(
            torch.cat([r["iterations"] for r in done]),
            torch.cat([r["converged"] for r in done]),
            torch.cat([r["empty"] for r in done]),
        ),
    }
    settings = {k: v for k, v in asdict(config).items() if k not in ("inputs", "out")}
    settings["inputs"] = [str(p) for p in config.inputs]
    return {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "machine": machine_info(),
        "processes": world_size,
        "settings": settings,
        "timing": timing,
        "overall": overall,
        "sequences": sequences,
        "skipped": skipped,
    }


def _check_world_errors(errors: list[str | None]) -> None:
    bad = [(rank, e) for rank, e in enumerate(errors) if e]
    if bad:
        rank, e = bad[0]
        raise EvaluationError(f"process {rank} failed: {e}")


def evaluate(config: EvalConfig) -> dict | None:
    """Track and score every sequence of ``config.inputs``; write the report folder ``config.out``.

    Returns the report dict (on rank 0; ``None`` on the other ranks under torchrun).

    Raises:
        FileNotFoundError: an input path does not exist. EvaluationError: no files, an empty folder, or no
        sequence could be evaluated (every file skipped).
    """
    from torchhand.hand.model import HandModel

    t_start = time.perf_counter()
    files = find_sequences(config.inputs)
    d, device = _dist_setup(config)
    try:
        dtype = torch.float64 if config.dtype == "float64" else torch.float32
        error: str | None = None
        own_error: Exception | None = None
        records: list[dict] = []
        seconds = 0.0
        try:
            model = HandModel.load(config.hand, side=config.side, dtype=dtype).to(device)
            local = EvalConfig(**{**asdict(config), "device": device})
            shard = [(i, f) for i, f in enumerate(files) if i % d.world_size == d.rank]
            records, seconds = _track_shard(model, shard, local)
        except Exception as e:  # under torchrun: report it to the other processes instead of leaving them waiting
            if d.world_size == 1:
                raise
            error, own_error = f"{type(e).__name__}: {e}", e
        tracked = [r for r in records if r["skipped"] is None]
        n_frames = sum(int(r["keypoints"].shape[0]) for r in tracked)
        per_rank = [{"rank": d.rank, "device": device, "sequences": len(tracked), "frames": n_frames}]
        per_rank[0]["track_seconds"] = seconds
        if d.world_size > 1:
            import torch.distributed as dist

            gathered: list = [None] * d.world_size
            dist.all_gather_object(gathered, (error, records, per_rank[0]))
            if own_error is not None:
                raise own_error
            _check_world_errors([g[0] for g in gathered])
            records = sorted((r for g in gathered for r in g[1]), key=lambda r: r["index"])
            per_rank = [g[2] for g in gathered]
        done = [r for r in records if r["skipped"] is None]
        if not done:
            first = next((r for r in records if r["skipped"]), None)
            why = f" (first: {first['path']}: {first['skipped']})" if first else ""
            raise EvaluationError(f"none of the {len(files)} sequence files could be evaluated{why}")
        if d.rank != 0:
            return None
        frames = sum(p["frames"] for p in per_rank)
        track_seconds = max(p["track_seconds"] for p in per_rank)
        timing = {
            "track_seconds": track_seconds,
            "frames_per_second": frames / max(track_seconds, 1e-12),
            "per_process": per_rank,
        }
        report = _report(config, records, d.world_size, timing)
        out = Path(config.out)
        out.mkdir(parents=True, exist_ok=True)
        sequences = report["sequences"]
        report["plots"] = _plots(out, sequences, done, report["overall"]) if config.plots else None
        _write_text(out / "per_sequence.csv", _csv(sequences))
        report["timing"]["wall_seconds"] = time.perf_counter() - t_start
        _write_text(out / "report.json", json.dumps(report, indent=2) + "\n")
        return report
    finally:
        if d.initialized_here:
            import torch.distributed as dist

            try:
                dist.barrier()
            finally:
                dist.destroy_process_group()
