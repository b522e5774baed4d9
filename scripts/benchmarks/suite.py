"""What a benchmark suite is: a config dataclass, a function config -> JSON-ready dict, and its tables.

Every suite module (:mod:`~benchmarks.model`, :mod:`~benchmarks.observe`, :mod:`~benchmarks.ecm`,
:mod:`~benchmarks.accuracy`, :mod:`~benchmarks.baseline`, :mod:`~benchmarks.startup`,
:mod:`~benchmarks.prior`) defines a
subclass of :class:`SuiteConfig`, a ``run(config) -> dict`` and a ``show(result)`` that prints its tables, and
registers them as a :class:`Suite`. :mod:`benchmarks.runner` runs suites with the contention calibration
around each and writes one JSON file.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

from benchmarks.timing import QUICK_TIMING, TimingConfig, check_device
from torchhand.errors import TorchhandError

__all__ = ["SuiteConfig", "Suite", "check_positive"]


@dataclass
class SuiteConfig:
    """Settings every suite has; :meth:`for_device` gives a suite's standard (or ``quick``) settings.

    Attributes:
        device: ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
        quick: tiny settings, a smoke run of seconds (recorded in the result).
        timing: warm-up and repeats of the timed workloads.
        out_dir: folder for the suite's figures (none written without it).
    """

    device: str = "cpu"
    quick: bool = False
    timing: TimingConfig = field(default_factory=TimingConfig)
    out_dir: str | None = None

    #: the fields ``for_device(..., quick=True)`` changes
    QUICK: ClassVar[dict[str, Any]] = {}
    #: the fields the standard settings change on CUDA (larger batches)
    CUDA: ClassVar[dict[str, Any]] = {}

    @classmethod
    def for_device(cls, device: str = "cpu", quick: bool = False, **fields: Any) -> SuiteConfig:
        """The standard settings on ``device`` (``CUDA`` overrides there), the ``QUICK`` ones, then ``fields``."""
        dev = check_device(device)
        changes: dict[str, Any] = {}
        if quick:
            changes = {"timing": QUICK_TIMING, **cls.QUICK}
        elif dev.type == "cuda":
            changes = dict(cls.CUDA)
        return cls(device=str(dev), quick=quick, **{**changes, **fields})


def check_positive(config: object, ints: tuple[str, ...] = (), floats: tuple[str, ...] = ()) -> None:
    """Raise :class:`~torchhand.errors.TorchhandError` unless the named fields (numbers or tuples of them) are
    positive integers / positive numbers."""
    for name in ints + floats:
        value = getattr(config, name)
        values = value if isinstance(value, tuple) else (value,)
        ok = bool(values) and all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in values)
        if ok and name in ints:
            ok = all(int(v) == v for v in values)
        if not ok:
            kind = "positive integers" if name in ints else "positive numbers"
            raise TorchhandError(f"{name}: expected {kind}, got {value!r}")


@dataclass(frozen=True)
class Suite:
    """A registered suite: its ``name``, a one-line ``summary``, its ``config`` class, ``run`` and ``show``."""

    name: str
    summary: str
    config: type[SuiteConfig]
    run: Callable[[Any], dict]
    show: Callable[[dict], None]
