"""Timing helpers shared by the benchmark scripts: warm-up, CUDA sync, median and spread, machine record."""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import torch

from torchhand.atomic import atomic_write_text

__all__ = ["time_fn", "machine_info", "print_table", "write_json"]


def time_fn(fn: Callable[[], object], repeats: int = 10, warmup: int = 2, device=None) -> dict[str, float]:
    """Run ``fn`` ``warmup`` times, then time ``repeats`` runs; returns median/min/max/iqr in seconds."""
    cuda = device is not None and torch.device(device).type == "cuda"
    for _ in range(warmup):
        fn()
    if cuda:
        torch.cuda.synchronize()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    q = statistics.quantiles(times, n=4) if len(times) >= 2 else [times[0]] * 3
    return {"median": statistics.median(times), "min": min(times), "max": max(times), "iqr": q[2] - q[0]}


def machine_info() -> dict[str, object]:
    """Machine, versions and commit, recorded beside every benchmark result."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    import kornia
    import pytorch_kinematics

    from torchhand import __version__

    return {
        "torchhand": __version__,
        "commit": commit or "unknown",
        "python": platform.python_version(),
        "torch": torch.__version__,
        "kornia": kornia.__version__,
        "pytorch_kinematics": getattr(pytorch_kinematics, "__version__", "0.10"),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def print_table(rows: list[dict], columns: list[str], title: str | None = None) -> None:
    """Print ``rows`` as an aligned text table with the given column keys."""
    if title:
        print(title)
    cells = [[_fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths)))
    print("  ".join("-" * w for w in widths))
    for row in cells:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_json(path: str | os.PathLike, payload: dict) -> None:
    """Write ``payload`` with the machine record, atomically."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps({"machine": machine_info(), **payload}, indent=2) + "\n")
