"""Benchmarks: one method (:mod:`~benchmarks.timing`) and one suite per module, run by ``scripts/bench.py``.

- :mod:`~benchmarks.timing`: warm-up, CUDA sync, median and IQR, adaptive repeats, the contention
  calibration, the machine record, tables, atomic JSON.
- :mod:`~benchmarks.suite`: what a suite is (config dataclass, ``run(config) -> dict``, ``show``).
- :mod:`~benchmarks.workloads`: seeded random hand frames shared by the suites.
- suites: :mod:`~benchmarks.model`, :mod:`~benchmarks.observe`, :mod:`~benchmarks.ecm`,
  :mod:`~benchmarks.accuracy`, :mod:`~benchmarks.baseline`, :mod:`~benchmarks.startup`,
  :mod:`~benchmarks.prior`.
- :mod:`~benchmarks.runner`: the registry, the calibration around each suite, one JSON file.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchhand.lazy import lazy_exports

_LAZY = {
    "SUITES": "benchmarks.runner",
    "bench": "benchmarks.runner",
    "run_suites": "benchmarks.runner",
    "parse_suites": "benchmarks.runner",
}
__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

if TYPE_CHECKING:
    from benchmarks.runner import SUITES, bench, parse_suites, run_suites

__all__ = list(_LAZY)
