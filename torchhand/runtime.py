"""What the package needs to know of the process it runs in: timing, the machine record, JSON, torchrun.

- Timing: :func:`sync` (wait for a CUDA device's queued work) and :func:`time_fn` (warm-up, then the median and
  spread of synchronised repeats), used by the demo and the benchmark suites under ``scripts/benchmarks``.
- The machine record (:func:`machine_info`): package versions, commit, cores, threads and device, written beside
  every benchmark result and into eval and demo reports; :func:`print_table`, :func:`jsonable` and
  :func:`write_json` (atomic, strict JSON: non-finite numbers become ``null``).
- The place in a ``torchrun`` job (:class:`Place`): without torchrun (``WORLD_SIZE`` unset or 1) everything here
  is a no-op for one process. Under torchrun each process learns its ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK``
  from the environment; :func:`setup_distributed` joins the process group (gloo on CPU; nccl on CUDA, with the
  device ``cuda:LOCAL_RANK``) unless the caller already did, and :func:`teardown_distributed` leaves it again when
  :func:`setup_distributed` joined it. :func:`shard` splits work round robin, :func:`all_gather` collects it.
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
from typing import Any

import torch

from torchhand.atomic import atomic_write_text
from torchhand.errors import TorchhandError
from torchhand.version import __version__

__all__ = [
    "sync",
    "time_fn",
    "machine_info",
    "print_table",
    "jsonable",
    "write_json",
    "Place",
    "place_from_env",
    "setup_distributed",
    "shard",
    "all_gather",
    "teardown_distributed",
]


# ---------------------------------------------------------------------------------------------- timing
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


# ---------------------------------------------------------------------------------------------- torchrun
@dataclass
class Place:
    """A process's place in the job: ``world_size`` processes, this one's ``rank`` and ``local_rank`` (on its
    machine), and whether :func:`setup_distributed` created the process group (and :func:`teardown_distributed`
    must destroy it)."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0
    initialized_here: bool = False


def place_from_env() -> Place:
    """The place torchrun gives this process (one process of one when not under torchrun)."""
    ws = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if ws <= 1:
        return Place()
    return Place(ws, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0")))


def setup_distributed(device: str) -> tuple[Place, str]:
    """Join the process group under torchrun; returns the process's place and the device it computes on
    (``device`` itself, or ``cuda:LOCAL_RANK`` for a CUDA device under torchrun)."""
    place = place_from_env()
    if place.world_size == 1:
        return place, device
    import torch.distributed as dist

    cuda = torch.device(device).type == "cuda"
    if cuda:
        device = f"cuda:{place.local_rank}"
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        kwargs = {"device_id": torch.device(device)} if cuda else {}
        dist.init_process_group("nccl" if cuda else "gloo", **kwargs)
        place.initialized_here = True
    return place, device


def shard(items: list[Any], place: Place) -> list[tuple[int, Any]]:
    """This process's share of ``items`` with their indices: those whose index ``i`` has
    ``i % world_size == rank`` (round robin, so the processes get sequences of mixed lengths)."""
    return [(i, x) for i, x in enumerate(items) if i % place.world_size == place.rank]


def all_gather(place: Place, obj: Any) -> list[Any]:
    """Every process's ``obj`` (picklable), in rank order, on every process (``[obj]`` for one process)."""
    if place.world_size == 1:
        return [obj]
    import torch.distributed as dist

    gathered: list[Any] = [None] * place.world_size
    dist.all_gather_object(gathered, obj)
    return gathered


def teardown_distributed(place: Place) -> None:
    """Wait for every process, then leave the process group if :func:`setup_distributed` joined it."""
    if not place.initialized_here:
        return
    import torch.distributed as dist

    try:
        dist.barrier()
    finally:
        dist.destroy_process_group()
