"""``torchhand bench``: the benchmark suites of a source checkout (``scripts/benchmarks``), run in-process.

The suites are not part of the installed library; this command finds them beside the package (an editable
install from a checkout) and passes its arguments on to their entry point, ``scripts/bench.py``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from torchhand.cli.common import CliError

HELP = "benchmark suites of a source checkout (scripts/benchmarks): tables and JSON; --help lists them"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("arguments", nargs=argparse.REMAINDER, help="the arguments of scripts/bench.py (see --help)")


def scripts_folder() -> Path:
    """The checkout's ``scripts`` folder beside the installed package; :class:`CliError` when there is none."""
    import torchhand

    scripts = Path(torchhand.__file__).resolve().parent.parent / "scripts"
    if not (scripts / "benchmarks" / "runner.py").is_file():
        raise CliError(
            "the benchmark suites live in a source checkout (scripts/benchmarks), and none is beside "
            f"{scripts.parent}: clone the repository, install it with scripts/setup.sh and run python scripts/bench.py"
        )
    return scripts


def run(args: argparse.Namespace) -> int:
    scripts = str(scripts_folder())
    if scripts not in sys.path:
        sys.path.insert(0, scripts)
    from benchmarks.runner import main

    return main(list(args.arguments), prog="torchhand bench")
