"""Evaluation of the tracker on many sequence files: batched tracking, metrics, a report folder.

:func:`evaluate` reads the sequence files of :class:`EvalConfig` (a folder means all its ``*.h5``, sorted),
tracks them together in batches of ``batch_size`` sequences with :func:`torchhand.estimate.track` (shorter
sequences padded with empty frames, smaller voxel sets with masked points), scores every sequence and all
frames pooled with :func:`torchhand.eval.metrics.summarize` and writes into ``out``
(:mod:`torchhand.eval.report`):

- ``results/NAME.h5``: each sequence's result file (:func:`torchhand.data.write_result`), written as soon as its
  batch is tracked, with the settings it depends on and the identity of its input file (see "Resuming");
- ``report.json``: format, machine, settings, timing, per-sequence and overall metrics, skipped files, and the
  list of the report's files (written last: :func:`torchhand.eval.report.write_report`);
- ``per_sequence.csv``: one row of headline numbers per sequence;
- ``plots/``: the worst-keypoint curve (overall and per sequence) and the error over time per sequence.

The report scores what the result files hold (float32 estimates), so it can be rebuilt from them. Frames without
voxels are left out of the error statistics and counted; a sequence with no frame to score is reported as failed.

Resuming (``EvalConfig.resume``, ``torchhand eval --resume``): a sequence whose ``results/NAME.h5`` exists, reads,
and records the same input identity (size and SHA-256 of the file's bytes; the modification time is stored but
not compared, so a copy or a ``touch`` keeps the result) and the same :func:`result_settings` is not tracked
again; every other one is. A run killed at any point (even SIGKILL) and resumed gives the report an uninterrupted
run gives, timings aside: in float64 a sequence's result does not depend on the batch it was tracked in (below),
which is why the batch size is not among the settings compared. In float32 the resumed sequences keep the
results of their first run's batching. ``NAME`` is the report's ``NNN_stem``: inputs added before a sequence
renumber it, and it is tracked again.

A file that cannot be read (:class:`~torchhand.errors.FileFormatError`, ``OSError``), cannot be carved, or lacks
the ground truth needed (``/keypoints`` for the metrics, ``/pose`` for ``init="pose"``) is listed under
``"skipped"`` with the reason; if no file is left, :class:`EvaluationError` is raised. Files are loaded and
carved by :func:`torchhand.data.pipeline.load_for_tracking`, the same path as ``torchhand track``'s.

Scale-out (:mod:`torchhand.runtime`): under ``torchrun`` (``WORLD_SIZE`` > 1 in the environment) every
process tracks the sequences whose sorted index ``i`` has ``i % WORLD_SIZE == RANK`` (gloo on CPU; nccl on CUDA
with ``cuda:LOCAL_RANK`` per process), the results are gathered on every rank and rank 0 alone writes the
report, which is identical to a single process's up to the ``timing`` entries and ``processes``.

Per-sequence results do not depend on which sequences share a batch to within float64 rounding (about 1e-12),
hence the default ``dtype="float64"``. In float32 the batch size and the padding change reductions at the
rounding level, which the iterative tracker can grow to about 1e-5 m and a different iteration count.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from torchhand.errors import FileFormatError, TorchhandError, check_device, check_output
from torchhand.estimate.track_config import TrackConfig
from torchhand.eval.report import (
    REPORT_FORMAT,
    RESULTS_FOLDER,
    ProcessTiming,
    SequenceRecord,
    SkippedFile,
    build_report,
    sequence_name,
    write_report,
)
from torchhand.runtime import all_gather, machine_info, setup_distributed, shard, teardown_distributed

__all__ = [
    "REPORT_FORMAT",
    "EvalConfig",
    "EvaluationError",
    "find_sequences",
    "input_identity",
    "result_settings",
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
        track: how every sequence is tracked (:class:`~torchhand.estimate.track_config.TrackConfig`; default
            ``TrackConfig(recover=True)``, as ``torchhand eval``). With ``track.hull_aware`` each file's camera
            centres are used (:func:`torchhand.data.pipeline.stack_camera_centers`; sequences with fewer cameras
            than their batch's most repeat one).
        init: start frame 0 from the ground-truth ``"pose"``, from the ground-truth ``"keypoints"`` (fitted), or
            ``"auto"`` (no ground truth: :func:`torchhand.estimate.initialization.initialize`); None: per file, its
            :func:`torchhand.data.pipeline.default_init` (a batch holds sequences of one start).
        device: ``"cpu"``, ``"cuda"``, ``"cuda:1"``; under torchrun with CUDA each rank uses ``cuda:LOCAL_RANK``.
        dtype: ``"float64"`` (results independent of batching) or ``"float32"``.
        batch_size: sequences per :func:`track` call (0: all of a process's sequences in one call).
        voxel_size: voxel edge (m) for carving files without ``/points`` from their silhouettes.
        hand, side, override_hand: the hand asked for (a hand file, ``"right"``/``"left"``); each file is tracked
            with the hand it records unless ``override_hand`` (:func:`torchhand.data.pipeline.hand_for_file`).
        plots: write the PNG plots.
        failure_threshold: metres, see :func:`torchhand.eval.metrics.failure_rate`.
        resume: reuse the stored result of every sequence whose input file and settings match (module docstring).
    """

    inputs: list[str] = field(default_factory=list)
    out: str = "eval"
    track: TrackConfig = field(default_factory=lambda: TrackConfig(recover=True))
    init: str | None = "pose"
    device: str = "cpu"
    dtype: str = "float64"
    batch_size: int = 32
    voxel_size: float = 0.003
    hand: str | None = None
    side: str | None = None
    override_hand: bool = False
    plots: bool = True
    failure_threshold: float = 0.020
    resume: bool = False

    def __post_init__(self):
        if self.init not in ("pose", "keypoints", "auto", None):
            raise TorchhandError(f"init: expected 'pose', 'keypoints', 'auto' or None, got {self.init!r}")
        if self.dtype not in ("float32", "float64"):
            raise TorchhandError(f"dtype: expected 'float32' or 'float64', got {self.dtype!r}")
        if self.batch_size < 0:
            raise TorchhandError(f"batch_size: expected >= 0 (0 = all), got {self.batch_size}")
        if not self.voxel_size > 0:
            raise TorchhandError(f"voxel_size: expected > 0, got {self.voxel_size}")
        if not isinstance(self.track, TrackConfig):
            raise TorchhandError(f"track: expected a TrackConfig, got {type(self.track).__name__}")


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


def input_identity(path: str | os.PathLike) -> dict[str, int | str]:
    """An input file's identity, stored in its result file: ``{"size": bytes, "mtime_ns": int, "sha256": hex}``
    (the SHA-256 of the file's bytes)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        st = os.fstat(f.fileno())
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": h.hexdigest()}


def result_settings(config: EvalConfig) -> dict[str, object]:
    """What a sequence's tracked result depends on besides its input file, as stored with the result and compared
    by ``resume``: every tracking setting (``track``: :meth:`TrackConfig.to_dict`), init, dtype, the carving voxel
    size, the hand asked for (SHA-256 of its URDF, or None), the side and ``override_hand``, the device type and
    the package version (the hand a file records is part of the file). Not the batch size, the plots or the
    failure threshold (the metrics are computed from the results every time)."""
    from torchhand.data.pipeline import HandSpec
    from torchhand.version import __version__

    asked = HandSpec.load(config.hand, config.side or "right") if config.hand else None
    return {
        "track": config.track.to_dict(),
        "init": config.init,
        "dtype": config.dtype,
        "voxel_size": float(config.voxel_size),
        "hand_urdf_sha256": None if asked is None else hashlib.sha256(asked.urdf.encode("utf-8")).hexdigest(),
        "side": config.side,
        "override_hand": bool(config.override_hand),
        "device": torch.device(config.device).type,
        "torchhand": __version__,
    }


def _track_batch(model, items: list, config: EvalConfig) -> tuple[list, float]:
    """Track several loaded sequences in one :func:`track` call; returns their results and the seconds.

    Each result is a :class:`~torchhand.estimate.TrackResult` of one sequence (``S = 1``) on the CPU, cut to the
    sequence's length.
    """
    from torchhand.data.pipeline import stack_inputs
    from torchhand.estimate import track

    dev = model.device
    points, mask, start = stack_inputs(items, items[0].init, dev, model.dtype, hull_aware=config.track.hull_aware)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    t0 = time.perf_counter()
    res = track(model, points, mask, config=config.track, **start)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    seconds = time.perf_counter() - t0
    out = []
    for s, it in enumerate(items):
        T = it.num_frames
        out.append(type(res)(**{f.name: getattr(res, f.name)[s : s + 1, :T].cpu() for f in dataclasses.fields(res)}))
    return out, seconds


def _stored_record(index: int, path: Path, identity: dict, settings: str, config: EvalConfig) -> SequenceRecord | None:
    """The record of a sequence from its stored result file when that matches the input and the settings."""
    from torchhand.data.result import read_result
    from torchhand.data.sequence import read_sequence

    name = sequence_name(index, str(path))
    stored = Path(config.out) / RESULTS_FOLDER / f"{name}.h5"
    if not stored.is_file():
        return None
    try:
        res = read_result(stored)
    except (FileFormatError, OSError):
        return None  # damaged or not a result file: tracked again, and overwritten
    a = res["attrs"]
    if (a.get("input_sha256"), a.get("input_size"), a.get("settings")) != (
        identity["sha256"],
        identity["size"],
        settings,
    ):
        return None
    seq = read_sequence(path)  # the ground truth (the same bytes as when the result was stored)
    T = int(res["pose"].shape[0])
    if seq.keypoints is None or seq.keypoints.shape[0] != T:
        return None
    return SequenceRecord(
        index=index,
        path=str(path),
        carved=bool(a.get("carved", 0)),
        mean_voxels=float(a.get("mean_voxels", 0.0)),
        true_keypoints=seq.keypoints.cpu().double(),
        true_pose=None if seq.pose is None else seq.pose.cpu().double(),
        pose=res["pose"],
        keypoints=res["keypoints"],
        iterations=res["iterations"],
        converged=res["converged"],
        empty=res["empty"],
        sparse=res["sparse"],
        quality=res["quality"],
        lost=res["lost"],
        batch=int(a.get("batch", -1)),
        batch_seconds=float(a.get("batch_seconds", 0.0)),
        batch_frames=int(a.get("batch_frames", T)),
        resumed=True,
        result=f"{RESULTS_FOLDER}/{name}.h5",
    )


def _hand_models(dtype: torch.dtype, device) -> Callable:
    """``model_of(hand)``: the :class:`HandModel` of a :class:`~torchhand.data.pipeline.HandSpec`, built once per
    hand."""
    built: dict[str, object] = {}

    def model_of(hand):
        if hand.urdf not in built:
            built[hand.urdf] = hand.model(dtype).to(device)
        return built[hand.urdf]

    return model_of


def _track_shard(model_of, indexed: list[tuple[int, Path]], config: EvalConfig) -> tuple[list[Record], float]:
    """Load, track, store and collect the records of one process's sequences (in index order); a batch holds
    sequences of one hand (``model_of(hand)`` gives its model). Each sequence's result file is written as soon as
    its batch is tracked; with ``config.resume`` a sequence with a matching stored result is read, not tracked."""
    from torchhand.data.pipeline import HandSpec, UnusableSequenceError, load_for_tracking
    from torchhand.data.result import write_result

    records: list[Record] = []
    seconds = 0.0
    pending: list[tuple[int, object, dict]] = []
    batch_no = 0
    settings = json.dumps(result_settings(config), sort_keys=True)
    results_dir = Path(config.out) / RESULTS_FOLDER

    def flush():
        nonlocal seconds, batch_no
        if not pending:
            return
        items = [it for _, it, _ in pending]
        results, dt = _track_batch(model_of(items[0].hand), items, config)
        seconds += dt
        frames = sum(it.num_frames for it in items)
        for (index, it, identity), r in zip(pending, results):
            seq = it.sequence
            name = sequence_name(index, it.path)
            mean_voxels = float(it.mask.sum(-1).double().mean())
            attrs = {
                **it.hand.attrs(), "method": config.track.ecm.method, "init": it.init,
                "outliers": int(config.track.ecm.outliers), "velocity": int(config.track.velocity),
                "dtype": config.dtype, "source": it.path,
                "input_size": identity["size"], "input_mtime_ns": identity["mtime_ns"],
                "input_sha256": identity["sha256"], "settings": settings, "carved": int(it.carved),
                "mean_voxels": mean_voxels, "batch": batch_no, "batch_seconds": dt, "batch_frames": frames,
            }  # fmt: skip
            write_result(results_dir / f"{name}.h5", r, attrs)
            records.append(
                SequenceRecord(
                    index=index,
                    path=it.path,
                    carved=it.carved,
                    mean_voxels=mean_voxels,
                    true_keypoints=seq.keypoints.cpu().double(),
                    true_pose=None if seq.pose is None else seq.pose.cpu().double(),
                    pose=r.pose[0].float(),  # as stored: the report scores what the result files hold
                    keypoints=r.keypoints[0].float(),
                    iterations=r.iterations[0].int(),
                    converged=r.converged[0],
                    empty=r.empty[0],
                    sparse=r.sparse[0],
                    quality=r.quality[0].float(),  # as stored
                    lost=r.lost[0],
                    batch=batch_no,
                    batch_seconds=dt,
                    batch_frames=frames,
                    result=f"{RESULTS_FOLDER}/{name}.h5",
                )
            )
        batch_no += 1
        pending.clear()

    limit = config.batch_size or len(indexed)
    asked = HandSpec.load(config.hand, config.side or "right") if config.hand else None
    for index, path in indexed:
        try:
            identity = input_identity(path)
            stored = _stored_record(index, path, identity, settings, config) if config.resume else None
            if stored is not None:
                records.append(stored)
                continue
            it = load_for_tracking(
                path, config.init, config.voxel_size, config.device, for_metrics=True, hand=asked, side=config.side,
                override_hand=config.override_hand,
            )  # fmt: skip
            if pending and (not it.hand.same_hand(pending[0][1].hand) or it.init != pending[0][1].init):
                flush()  # another hand (another model) or another start: another batch
            pending.append((index, it, identity))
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
    t_start = time.perf_counter()
    check_device(config.device)  # before any work, and before the report folder exists
    check_output(config.out, [*config.inputs, config.hand], folder=True, what="report folder")
    files = find_sequences(config.inputs)
    place, device = setup_distributed(config.device)
    if place.rank == 0:  # while the evaluation runs, the folder holds no finished report (report.write_report)
        (Path(config.out) / "report.json").unlink(missing_ok=True)
    try:
        dtype = torch.float64 if config.dtype == "float64" else torch.float32
        error: str | None = None
        own_error: Exception | None = None
        records: list[Record] = []
        seconds = 0.0
        try:
            local = dataclasses.replace(config, device=device)
            records, seconds = _track_shard(_hand_models(dtype, device), shard(files, place), local)
        except Exception as e:  # under torchrun: report it to the other processes instead of leaving them waiting
            if place.world_size == 1:
                raise
            error, own_error = f"{type(e).__name__}: {e}", e
        tracked = [r for r in records if isinstance(r, SequenceRecord) and not r.resumed]
        resumed = sum(isinstance(r, SequenceRecord) and r.resumed for r in records)
        mine = ProcessTiming(place.rank, device, len(tracked), sum(r.frames for r in tracked), seconds, resumed)
        gathered = all_gather(place, (error, records, mine))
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
            "resumed_sequences": sum(p.resumed for p in per_process),
            "per_process": [asdict(p) for p in per_process],
        }
        report = build_report(config, done, skipped, place.world_size, timing, machine_info())
        report["timing"]["wall_seconds"] = time.perf_counter() - t_start
        return write_report(config.out, report, done, plots=config.plots)
    finally:
        teardown_distributed(place)
