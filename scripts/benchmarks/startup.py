"""Suite ``startup``: how long ``import torchhand`` and ``torchhand --help`` take beyond ``import torch``.

Each command runs as a fresh subprocess of this interpreter (``sys.executable``), from the folder that holds
the imported ``torchhand`` package (so the same source is measured), output discarded:

- ``python -c pass`` (the interpreter alone, for scale), ``python -c "import torch"`` (the reference),
  ``python -c "import torchhand"``, ``python -m torchhand --help``, and the ``torchhand`` console script beside
  the interpreter (``torchhand --help``) when it is installed.

The commands are interleaved: ``warmup`` untimed rounds (file caches), then ``repeats`` timed rounds, each
running every command once, in an order rotated from round to round. A command's cost beyond ``import torch``
is the median over rounds of the difference within a round (paired, so slow phases of a shared machine cancel
out); the ratio is that of the medians. Targets (issue 8): ``torchhand --help`` within 0.5 s of
``import torch``, ``import torchhand`` within 1 s of it. One extra run lists which of the heavy optional
modules (h5py, kornia, matplotlib, pytorch-kinematics) ``import torchhand`` and ``--help`` load.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import print_table, print_targets
from torchhand.errors import TorchhandError

__all__ = ["StartupBenchConfig", "LABELS", "commands", "heavy_modules", "run", "show", "SUITE"]

REFERENCE = "import torch"
#: the labels of the timed commands (the console script's only where it is installed)
LABELS = ("python -c pass", REFERENCE, "import torchhand", "python -m torchhand --help", "torchhand --help")
HELP_TARGET_S = 0.5
IMPORT_TARGET_S = 1.0
#: modules the package should load only when a command needs them
HEAVY = ("h5py", "kornia", "matplotlib", "pytorch_kinematics")


@dataclass
class StartupBenchConfig(SuiteConfig):
    """Settings of the ``startup`` suite.

    Attributes:
        repeats, warmup: timed rounds, after untimed ones.
        commands: labels of :func:`commands` to time (default all; ``import torch`` is always timed).
        console_script: also time the installed ``torchhand`` script (when ``commands`` is ``None``).
        probe_modules: also list the heavy modules that ``import torchhand`` and ``--help`` load.
        timeout_s: per subprocess.
    """

    repeats: int = 7
    warmup: int = 1
    commands: tuple[str, ...] | None = None
    console_script: bool = True
    probe_modules: bool = True
    timeout_s: float = 120.0

    QUICK: ClassVar[dict] = {"repeats": 3}

    def __post_init__(self) -> None:
        check_positive(self, ints=("repeats",), floats=("timeout_s",))
        if self.warmup < 0:
            raise TorchhandError(f"warmup: expected >= 0, got {self.warmup}")
        if self.commands is not None:
            unknown = [c for c in self.commands if c not in LABELS]
            if unknown:
                raise TorchhandError(f"commands: unknown {unknown[0]!r}; expected some of {list(LABELS)}")


def _source_root() -> Path:
    import torchhand

    return Path(torchhand.__file__).resolve().parent.parent


def _console_script() -> Path | None:
    name = "torchhand.exe" if os.name == "nt" else "torchhand"
    path = Path(sys.executable).with_name(name)
    return path if path.is_file() and os.access(path, os.X_OK) else None


def commands(console_script: bool = True) -> dict[str, list[str]]:
    """The timed commands, ``{label: argv}``, the reference ``import torch`` among them."""
    py = sys.executable
    argv = [[py, "-c", "pass"], [py, "-c", "import torch"], [py, "-c", "import torchhand"],
            [py, "-m", "torchhand", "--help"]]  # fmt: skip
    out = dict(zip(LABELS, argv))
    script = _console_script() if console_script else None
    if script is not None:
        out[LABELS[-1]] = [str(script), "--help"]
    return out


def _run(argv: list[str], cwd: Path, timeout_s: float) -> tuple[float, str]:
    t0 = time.perf_counter()
    try:
        done = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.SubprocessError) as e:
        raise TorchhandError(f"startup: could not run {' '.join(argv)}: {e}") from e
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise TorchhandError(f"startup: {' '.join(argv)} exited with {done.returncode}: {last}")
    return seconds, done.stdout


_PROBE = """import contextlib, io, sys
with contextlib.redirect_stdout(io.StringIO()):
    {body}
print(",".join(m for m in {heavy!r} if m in sys.modules))
"""


def heavy_modules(timeout_s: float = 120.0) -> dict[str, list[str]]:
    """Which of :data:`HEAVY` are loaded after ``import torchhand`` and after ``torchhand --help``."""
    help_body = "try:\n        from torchhand.cli import main; main(['--help'])\n    except SystemExit:\n        pass"
    probes = {"import torchhand": "import torchhand", "torchhand --help": help_body}
    out = {}
    for label, body in probes.items():
        _, stdout = _run([sys.executable, "-c", _PROBE.format(body=body, heavy=HEAVY)], _source_root(), timeout_s)
        lines = stdout.strip().splitlines()
        out[label] = [m for m in (lines[-1].split(",") if lines else []) if m]
    return out


def run(config: StartupBenchConfig) -> dict:
    """Per command: median, IQR, min, max (s) and the cost beyond ``import torch``; the targets; heavy modules."""
    cmds = commands(config.console_script or config.commands is not None)
    if config.commands is not None:
        missing = [c for c in config.commands if c not in cmds]
        if missing:
            raise TorchhandError(f"startup: {missing[0]!r} is not available here (no console script?)")
        cmds = {k: v for k, v in cmds.items() if k == REFERENCE or k in config.commands}
    labels = list(cmds)
    cwd = _source_root()
    times: dict[str, list[float]] = {k: [] for k in labels}
    for r in range(config.warmup + config.repeats):
        shift = r % len(labels)
        for label in labels[shift:] + labels[:shift]:
            seconds, _ = _run(cmds[label], cwd, config.timeout_s)
            if r >= config.warmup:
                times[label].append(seconds)
    ref = times[REFERENCE]
    ref_median = statistics.median(ref)
    rows = []
    for label in labels:
        t = times[label]
        q = statistics.quantiles(t, n=4, method="inclusive") if len(t) >= 2 else [t[0]] * 3
        rows.append(
            {
                "command": label,
                "median_s": statistics.median(t),
                "iqr_s": q[2] - q[0],
                "min_s": min(t),
                "max_s": max(t),
                "minus_torch_s": statistics.median(a - b for a, b in zip(t, ref)),
                "ratio_to_torch": statistics.median(t) / ref_median,
                "times_s": t,
            }
        )
    by = {r["command"]: r for r in rows}
    targets = {}
    for label, bound in (("import torchhand", IMPORT_TARGET_S), ("torchhand --help", HELP_TARGET_S),
                         ("python -m torchhand --help", HELP_TARGET_S)):  # fmt: skip
        if label in by:
            targets[f"{label} - import torch <= {bound:g} s"] = by[label]["minus_torch_s"] <= bound
    return {
        "python": sys.executable,
        "cwd": str(cwd),
        "repeats": config.repeats,
        "warmup": config.warmup,
        "rows": rows,
        "targets": targets,
        "passed": all(targets.values()),
        "heavy_modules_loaded": heavy_modules(config.timeout_s) if config.probe_modules else {},
    }


def show(result: dict) -> None:
    cols = ["command", "median_s", "iqr_s", "min_s", "max_s", "minus_torch_s", "ratio_to_torch"]
    title = (f"\nstart-up: {result['repeats']} interleaved rounds of fresh subprocesses (after {result['warmup']} "
             f"untimed); minus_torch_s = median over rounds of (command - import torch)")  # fmt: skip
    print_table(result["rows"], cols, title=title)
    for label, mods in result["heavy_modules_loaded"].items():
        print(f"heavy modules loaded by {label}: {', '.join(mods) if mods else 'none'}")
    print_targets(result["targets"], f"targets ({'all met' if result['passed'] else 'NOT all met'})")


SUITE = Suite("startup", "start-up time of import torchhand and torchhand --help beyond import torch",
              StartupBenchConfig, run, show)  # fmt: skip
