"""The benchmark method: timing, contention calibration, the machine record, tables and JSON.

Method (after kornia's ``benchmarks/README.md``; house style principle 11):

- **Warm-up**: every workload runs untimed first (``TimingConfig.warmup`` calls); the first call's result is
  what the suites score (accuracy columns), its time sizes the repeats.
- **Synchronised**: on CUDA, ``torch.cuda.synchronize`` runs inside the timed region, before the clock stops.
- **Median and spread**: each workload reports the median, the interquartile range, min and max of its repeats.
- **Adaptive repeats**: ``budget_s / first call`` repeats, clipped to ``min_repeats..max_repeats``.
- **Contention calibration**: a fixed elementwise op (``x * x + x`` on 2^19 floats) is timed before and after
  every suite (:func:`calibration_ms`); the two numbers go into the JSON, so a run slowed down by a busy
  neighbour shows itself (their ratio far from 1, or both far above a quiet machine's).
- **Machine record** (:func:`machine_info`): package versions, commit, cores, threads and device, written beside
  every result by :func:`write_json` (atomic, strict JSON: non-finite numbers become ``null``).
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import torch

from torchhand.atomic import atomic_write_text
from torchhand.errors import TorchhandError, check_device  # check_device: the package's one device check

__all__ = [
    "TimingConfig",
    "QUICK_TIMING",
    "check_device",
    "sync",
    "time_fn",
    "measure",
    "timed_once",
    "per_frame",
    "calibration_ms",
    "machine_info",
    "print_table",
    "print_targets",
    "jsonable",
    "write_json",
]


@dataclass(frozen=True)
class TimingConfig:
    """How often a workload runs.

    Attributes:
        budget_s: seconds of timed calls to aim for per workload.
        min_repeats, max_repeats: bounds on the timed calls.
        warmup: untimed calls first (at least one: its result is returned, its time sizes the repeats).
    """

    budget_s: float = 3.0
    min_repeats: int = 3
    max_repeats: int = 10
    warmup: int = 1

    def __post_init__(self) -> None:
        if not self.budget_s > 0:
            raise TorchhandError(f"budget_s: expected > 0, got {self.budget_s}")
        if not 1 <= self.min_repeats <= self.max_repeats:
            raise TorchhandError(
                f"repeats: expected 1 <= min_repeats <= max_repeats, got {self.min_repeats}, {self.max_repeats}"
            )
        if self.warmup < 1:
            raise TorchhandError(f"warmup: expected >= 1, got {self.warmup}")


#: the timing of ``--quick`` runs: one or two repeats within a fifth of a second
QUICK_TIMING = TimingConfig(budget_s=0.2, min_repeats=1, max_repeats=2)


def sync(device: str | torch.device | None) -> None:
    """Wait for ``device``'s queued work (a no-op off CUDA)."""
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def _stats(times: list[float]) -> dict[str, float]:
    q = statistics.quantiles(times, n=4, method="inclusive") if len(times) >= 2 else [times[0]] * 3
    return {
        "median": statistics.median(times),
        "iqr": q[2] - q[0],
        "min": min(times),
        "max": max(times),
        "repeats": len(times),
    }


def time_fn(fn: Callable[[], object], repeats: int = 10, warmup: int = 2, device=None) -> dict[str, float]:
    """Run ``fn`` ``warmup`` times, then time ``repeats`` calls (CUDA synchronised inside the timed region).

    Returns seconds: ``median``, ``iqr``, ``min``, ``max`` and the number of ``repeats``.
    """
    if repeats < 1:
        raise TorchhandError(f"repeats: expected >= 1, got {repeats}")
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return _stats(times)


def measure(fn: Callable[[], object], device, timing: TimingConfig | None = None) -> tuple[object, dict[str, float]]:
    """Warm up, fit the repeats to the budget, time; returns the first call's result and :func:`time_fn`'s dict."""
    timing = timing or TimingConfig()
    out, first = timed_once(fn, device)
    for _ in range(timing.warmup - 1):
        fn()
    repeats = int(min(timing.max_repeats, max(timing.min_repeats, timing.budget_s // max(first, 1e-9))))
    return out, time_fn(fn, repeats=repeats, warmup=0, device=device)


def timed_once(fn: Callable[[], object], device) -> tuple[object, float]:
    """One synchronised call of ``fn``: its result and wall time in seconds (for workloads run once)."""
    sync(device)
    t0 = time.perf_counter()
    out = fn()
    sync(device)
    return out, time.perf_counter() - t0


def per_frame(t: dict[str, float], batch: int) -> dict[str, float]:
    """A :func:`time_fn` dict of calls on ``batch`` frames as per-frame numbers (ms) and the call's own."""
    return {
        "ms_per_frame": t["median"] * 1e3 / batch,
        "ms_per_frame_iqr": t["iqr"] * 1e3 / batch,
        "ms_per_frame_min": t["min"] * 1e3 / batch,
        "frames_per_s": batch / t["median"],
        "call_ms": t["median"] * 1e3,
        "repeats": t["repeats"],
    }


def calibration_ms(device: str | torch.device = "cpu") -> float:
    """Median time (ms) of ``x * x + x`` on 2^19 floats: the contention probe run before and after each suite.

    The result goes to a preallocated tensor: an allocating ``x * x + x`` would time the memory allocator
    (a fresh process pays page faults for every 2 MB result, a process that has run a suite does not).
    """
    x = torch.rand(1 << 19, generator=torch.Generator().manual_seed(0)).to(device)
    y = torch.empty_like(x)

    def probe() -> None:
        torch.mul(x, x, out=y)
        y.add_(x)

    return time_fn(probe, repeats=15, warmup=3, device=device)["median"] * 1e3


# ---------------------------------------------------------------------------------------------- machine
def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", *args], capture_output=True, text=True, timeout=5, cwd=Path(__file__).resolve().parent
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def machine_info(device: str | torch.device | None = None) -> dict[str, object]:
    """Machine, versions and commit, recorded beside every benchmark result (and eval/demo reports).

    ``commit`` is the checkout's short hash (``"unknown"`` outside git) and ``dirty`` whether it has uncommitted
    changes; ``cores`` counts the machine's CPUs, ``cores_usable`` those this process may run on. With
    ``device``, its name is recorded too.
    """
    from torchhand import __version__

    status = _git("status", "--porcelain", "--untracked-files=no")
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        usable = os.cpu_count()
    info: dict[str, object] = {
        "torchhand": __version__,
        "commit": _git("rev-parse", "--short", "HEAD") or "unknown",
        "dirty": None if status is None else bool(status),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "kornia": _version("kornia"),
        "pytorch_kinematics": _version("pytorch-kinematics") or _version("pytorch_kinematics"),
        "numpy": _version("numpy"),
        "platform": platform.platform(),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "cuda_runtime": torch.version.cuda,
    }
    if device is not None:
        dev = torch.device(device)
        info["device"] = str(dev)
        info["device_name"] = torch.cuda.get_device_name(dev) if dev.type == "cuda" else info["cpu"]
    return info


# ---------------------------------------------------------------------------------------------- output
def print_table(rows: list[dict], columns: list[str], title: str | None = None) -> None:
    """Print ``rows`` as an aligned text table with the given column keys (``None`` shows as ``-``)."""
    if title:
        print(title)
    cells = [[_fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths)))
    print("  ".join("-" * w for w in widths))
    for row in cells:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)))


def print_targets(targets: dict, title: str = "targets") -> None:
    """Print ``{name: True | False | None | str}`` as met / NOT met / not measured (a string as it is)."""
    print(f"\n{title}:")
    for k, v in targets.items():
        word = v if isinstance(v, str) else {True: "met", False: "NOT met", None: "not measured"}[v]
        print(f"  {k}: {word}")


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def jsonable(x):
    """``x`` with tuples as lists, tensors and numpy scalars as numbers, non-finite floats as ``None``."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, torch.Tensor):
        return jsonable(x.tolist())
    if isinstance(x, (torch.dtype, torch.device, Path)):
        return str(x)
    if hasattr(x, "item") and callable(x.item):  # numpy scalars
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path: str | os.PathLike, payload: dict) -> Path:
    """Write ``payload`` as JSON to ``path`` atomically, with the machine record unless it has one."""
    body = payload if "machine" in payload else {"machine": machine_info(), **payload}
    atomic_write_text(path, json.dumps(jsonable(body), indent=2, allow_nan=False) + "\n")
    return Path(path)
