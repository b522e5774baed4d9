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
- **Machine record** (:func:`torchhand.runtime.machine_info`): package versions, commit, cores, threads and
  device, written beside every result by :func:`write_json` (atomic, strict JSON: non-finite numbers become ``null``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from torchhand.errors import TorchhandError, check_device  # check_device: the package's one device check
from torchhand.runtime import jsonable, machine_info, print_table, sync, time_fn, write_json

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


# ---------------------------------------------------------------------------------------------- output
def print_targets(targets: dict, title: str = "targets") -> None:
    """Print ``{name: True | False | None | str}`` as met / NOT met / not measured (a string as it is)."""
    print(f"\n{title}:")
    for k, v in targets.items():
        word = v if isinstance(v, str) else {True: "met", False: "NOT met", None: "not measured"}[v]
        print(f"  {k}: {word}")
