"""Evaluation of the tracker on many sequence files: batched tracking, metrics, a report folder.

:func:`evaluate` reads the sequence files of :class:`EvalConfig` (a folder means all its ``*.h5``, sorted),
tracks them together in batches of ``batch_size`` sequences with :func:`torchhand.estimate.track` (shorter
sequences padded with empty frames, smaller voxel sets with masked points), scores every sequence and all
frames pooled with :func:`torchhand.eval.metrics.summarize` and writes into ``out``
(:mod:`torchhand.eval.report`):

- ``report.json``: format, machine, settings, timing, per-sequence and overall metrics, skipped files;
- ``per_sequence.csv``: one row of headline numbers per sequence;
- ``plots/``: the worst-keypoint curve (overall and per sequence) and the error over time per sequence.

A file that cannot be read (:class:`~torchhand.errors.FileFormatError`, ``OSError``), cannot be carved, or lacks
the ground truth needed (``/keypoints`` for the metrics, ``/pose`` for ``init="pose"``) is listed under
``"skipped"`` with the reason; if no file is left, :class:`EvaluationError` is raised. Files are loaded and
carved by :func:`torchhand.pipeline.load_for_tracking`, the same path as ``torchhand track``'s.

Scale-out (:mod:`torchhand.eval.distributed`): under ``torchrun`` (``WORLD_SIZE`` > 1 in the environment) every
process tracks the sequences whose sorted index ``i`` has ``i % WORLD_SIZE == RANK`` (gloo on CPU; nccl on CUDA
with ``cuda:LOCAL_RANK`` per process), the results are gathered on every rank and rank 0 alone writes the
report, which is identical to a single process's up to the ``timing`` entries and ``processes``.

Per-sequence results do not depend on which sequences share a batch to within float64 rounding (about 1e-12),
hence the default ``dtype="float64"``. In float32 the batch size and the padding change reductions at the
rounding level, which the iterative tracker can grow to about 1e-5 m and a different iteration count.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from torchhand.atomic import atomic_write_text
from torchhand.errors import FileFormatError, TorchhandError
from torchhand.estimate import ECMConfig
from torchhand.eval import distributed
from torchhand.eval.report import (
    REPORT_FORMAT,
    ProcessTiming,
    SequenceRecord,
    SkippedFile,
    build_report,
    write_csv,
    write_plots,
)

__all__ = [
    "REPORT_FORMAT",
    "EvalConfig",
    "EvaluationError",
    "find_sequences",
    "evaluate",
]

Record = SequenceRecord | SkippedFile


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


def _track_batch(model, items: list, config: EvalConfig) -> tuple[list[dict[str, torch.Tensor]], float]:
    """Track several loaded sequences in one :func:`track` call; returns their per-frame results and the seconds.

    Each result is a dict of CPU tensors cut to the sequence's length: ``pose (T, 27)``, ``keypoints (T, 21, 3)``,
    ``iterations``, ``converged``, ``empty`` ``(T,)``.
    """
    from torchhand.estimate import track
    from torchhand.pipeline import stack_inputs

    dev = model.device
    points, mask, start = stack_inputs(items, config.init, dev, model.dtype)
    ecm_config = ECMConfig(method=config.method, outliers=config.outliers)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    t0 = time.perf_counter()
    res = track(model, points, mask, config=ecm_config, velocity=config.velocity, **start)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    seconds = time.perf_counter() - t0
    out = []
    for s, it in enumerate(items):
        T = it.num_frames
        out.append({k: getattr(res, k)[s, :T].cpu() for k in ("pose", "keypoints", "iterations", "converged", "empty")})
    return out, seconds


def _track_shard(model, indexed: list[tuple[int, Path]], config: EvalConfig) -> tuple[list[Record], float]:
    """Load, track and collect the records of one process's sequences (in index order)."""
    from torchhand.pipeline import UnusableSequenceError, load_for_tracking

    records: list[Record] = []
    seconds = 0.0
    pending: list[tuple[int, object]] = []
    batch_no = 0

    def flush():
        nonlocal seconds, batch_no
        if not pending:
            return
        items = [it for _, it in pending]
        results, dt = _track_batch(model, items, config)
        seconds += dt
        frames = sum(it.num_frames for it in items)
        for (index, it), r in zip(pending, results):
            seq = it.sequence
            records.append(
                SequenceRecord(
                    index=index,
                    path=it.path,
                    carved=it.carved,
                    mean_voxels=float(it.mask.sum(-1).double().mean()),
                    true_keypoints=seq.keypoints.cpu().double(),
                    true_pose=None if seq.pose is None else seq.pose.cpu().double(),
                    batch=batch_no,
                    batch_seconds=dt,
                    batch_frames=frames,
                    **r,
                )
            )
        batch_no += 1
        pending.clear()

    limit = config.batch_size or len(indexed)
    for index, path in indexed:
        try:
            pending.append(
                (index, load_for_tracking(path, config.init, config.voxel_size, config.device, for_metrics=True))
            )
        except (FileFormatError, OSError) as e:
            records.append(SkippedFile(index, str(path), f"{type(e).__name__}: {e}"))
        except UnusableSequenceError as e:
            records.append(SkippedFile(index, str(path), e.reason))
        if len(pending) >= limit:
            flush()
    flush()
    records.sort(key=lambda r: r.index)
    return records, seconds


def evaluate(config: EvalConfig) -> dict | None:
    """Track and score every sequence of ``config.inputs``; write the report folder ``config.out``.

    Returns the report dict (on rank 0; ``None`` on the other ranks under torchrun).

    Raises:
        FileNotFoundError: an input path does not exist. EvaluationError: no files, an empty folder, or no
        sequence could be evaluated (every file skipped).
    """
    from torchhand.bench.timing import machine_info
    from torchhand.hand.model import HandModel

    t_start = time.perf_counter()
    files = find_sequences(config.inputs)
    place, device = distributed.setup(config.device)
    try:
        dtype = torch.float64 if config.dtype == "float64" else torch.float32
        error: str | None = None
        own_error: Exception | None = None
        records: list[Record] = []
        seconds = 0.0
        try:
            model = HandModel.load(config.hand, side=config.side, dtype=dtype).to(device)
            local = EvalConfig(**{**asdict(config), "device": device})
            records, seconds = _track_shard(model, distributed.shard(files, place), local)
        except Exception as e:  # under torchrun: report it to the other processes instead of leaving them waiting
            if place.world_size == 1:
                raise
            error, own_error = f"{type(e).__name__}: {e}", e
        tracked = [r for r in records if isinstance(r, SequenceRecord)]
        mine = ProcessTiming(place.rank, device, len(tracked), sum(r.frames for r in tracked), seconds)
        gathered = distributed.all_gather(place, (error, records, mine))
        if own_error is not None:
            raise own_error
        failed = [(rank, e) for rank, (e, _, _) in enumerate(gathered) if e]
        if failed:
            raise EvaluationError(f"process {failed[0][0]} failed: {failed[0][1]}")
        records = sorted((r for _, rs, _ in gathered for r in rs), key=lambda r: r.index)
        per_process = [p for _, _, p in gathered]
        done = [r for r in records if isinstance(r, SequenceRecord)]
        skipped = [r for r in records if isinstance(r, SkippedFile)]
        if not done:
            why = f" (first: {skipped[0].path}: {skipped[0].reason})" if skipped else ""
            raise EvaluationError(f"none of the {len(files)} sequence files could be evaluated{why}")
        if place.rank != 0:
            return None
        frames = sum(p.frames for p in per_process)
        track_seconds = max(p.track_seconds for p in per_process)
        timing = {
            "track_seconds": track_seconds,
            "frames_per_second": frames / max(track_seconds, 1e-12),
            "per_process": [asdict(p) for p in per_process],
        }
        report = build_report(config, done, skipped, place.world_size, timing, machine_info())
        out = Path(config.out)
        out.mkdir(parents=True, exist_ok=True)
        sequences = report["sequences"]
        report["plots"] = write_plots(out, sequences, done, report["overall"]) if config.plots else None
        write_csv(out / "per_sequence.csv", sequences)
        report["timing"]["wall_seconds"] = time.perf_counter() - t_start
        atomic_write_text(out / "report.json", json.dumps(report, indent=2) + "\n")
        return report
    finally:
        distributed.teardown(place)
