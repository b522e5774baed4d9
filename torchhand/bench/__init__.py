"""Benchmarks: one method (:mod:`~torchhand.bench.timing`) and one suite per module, run by ``torchhand bench``.

- :mod:`~torchhand.bench.timing`: warm-up, CUDA sync, median and IQR, adaptive repeats, the contention
  calibration, the machine record, tables, atomic JSON.
- :mod:`~torchhand.bench.suite`: what a suite is (config dataclass, ``run(config) -> dict``, ``show``).
- :mod:`~torchhand.bench.workloads`: seeded random hand frames shared by the suites.
- suites: :mod:`~torchhand.bench.model`, :mod:`~torchhand.bench.observe`, :mod:`~torchhand.bench.ecm`,
  :mod:`~torchhand.bench.accuracy`, :mod:`~torchhand.bench.baseline`, :mod:`~torchhand.bench.startup`,
  :mod:`~torchhand.bench.prior`.
- :mod:`~torchhand.bench.runner`: the registry, the calibration around each suite, one JSON file.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchhand.lazy import lazy_exports

_LAZY = {
    "SUITES": "torchhand.bench.runner",
    "bench": "torchhand.bench.runner",
    "run_suites": "torchhand.bench.runner",
    "parse_suites": "torchhand.bench.runner",
}
__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

if TYPE_CHECKING:
    from torchhand.bench.runner import SUITES, bench, parse_suites, run_suites

__all__ = list(_LAZY)
