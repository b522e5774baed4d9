"""Runs benchmark suites: the registry, the contention calibration around each suite, tables, one JSON file.

``scripts/bench.py`` (and ``torchhand bench`` in a checkout) calls :func:`main`, which calls :func:`bench`;
:func:`run_suites` runs any ``{name: config}``. The JSON file holds the
machine record (:func:`benchmarks.timing.machine_info`) and, per suite, its config, its result, its wall
time and the calibration before and after it::

    {"machine": {...}, "benchmark": "torchhand bench", "suites_run": [...], "device": ..., "quick": ...,
     "wall_s": ..., "suites": {"model": {"config": {...}, "calibration_ms": {"before": ..., "after": ...,
     "ratio": ...}, "wall_s": ..., ...the suite's own keys...}, ...}}

Without ``--suite``, ``torchhand bench`` runs what it always ran (:data:`DEFAULT_RUN`): the carving sweep of
``observe``, the frame tracking of ``ecm`` and the ``baseline``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path

import torch

from benchmarks import (
    accuracy,
    baseline,
    calibrate,
    ecm,
    init,
    labels,
    likelihood,
    mismatch,
    model,
    observe,
    prior,
    refiner,
    startup,
)
from benchmarks.suite import Suite, SuiteConfig
from benchmarks.timing import calibration_ms, check_device, machine_info, write_json
from torchhand.errors import TorchhandError, check_output

__all__ = [
    "SUITES",
    "DEFAULT_RUN",
    "parse_suites",
    "suite_configs",
    "run_suites",
    "default_json_path",
    "bench",
    "build_parser",
    "main",
]

#: every suite, in the order ``all`` runs them
SUITES: dict[str, Suite] = {s.name: s for s in (model.SUITE, observe.SUITE, ecm.SUITE, accuracy.SUITE,
                                                baseline.SUITE, startup.SUITE, prior.SUITE, labels.SUITE,
                                                init.SUITE, refiner.SUITE, calibrate.SUITE,
                                                mismatch.SUITE, likelihood.SUITE)}  # fmt: skip
#: ``torchhand bench`` without ``--suite``: suites and the settings that keep it to what it ran before suites
DEFAULT_RUN: dict[str, dict] = {
    "observe": {"workloads": ("carving",)},
    "ecm": {"workloads": ("tracking",)},
    "baseline": {},
}
#: a calibration ratio (after / before) outside [1 / x, x] is flagged as a machine whose load changed
CALIBRATION_WARN = 1.5


def parse_suites(text: str | None) -> tuple[str, ...] | None:
    """``"model,ecm"`` -> ``("model", "ecm")``; ``"all"`` -> every suite; ``None`` -> ``None`` (the default run).

    Raises :class:`~torchhand.errors.TorchhandError` naming an unknown suite and the known ones.
    """
    if text is None:
        return None
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise TorchhandError(f"--suite: expected suite names separated by commas, got {text!r}")
    if "all" in names:
        return tuple(SUITES)
    unknown = [n for n in names if n not in SUITES]
    if unknown:
        raise TorchhandError(f"unknown suite {unknown[0]!r}; expected 'all' or some of: {', '.join(SUITES)}")
    return tuple(dict.fromkeys(names))


def suite_configs(
    suites: tuple[str, ...] | None, device: str = "cpu", quick: bool = False, out_dir: str | None = None
) -> dict[str, SuiteConfig]:
    """The standard (or ``quick``) config of each suite on ``device`` (``None``: the :data:`DEFAULT_RUN`)."""
    plan = DEFAULT_RUN if suites is None else {n: {} for n in suites}
    return {n: SUITES[n].config.for_device(device, quick, out_dir=out_dir, **extra) for n, extra in plan.items()}


def _check(configs: Mapping[str, SuiteConfig]) -> None:
    if not configs:
        raise TorchhandError("no suite to run")
    for name, cfg in configs.items():
        if name not in SUITES:
            raise TorchhandError(f"unknown suite {name!r}; expected some of: {', '.join(SUITES)}")
        if not isinstance(cfg, SUITES[name].config):
            raise TorchhandError(f"suite {name!r}: expected a {SUITES[name].config.__name__}, got {type(cfg).__name__}")
        check_device(cfg.device)


def run_suites(
    configs: Mapping[str, SuiteConfig],
    json_path: str | os.PathLike | None = None,
    threads: int = 0,
    show: bool = True,
) -> dict:
    """Run each suite of ``{name: config}`` with the calibration before and after it; print its tables.

    ``threads``: torch CPU threads during the run (0: leave torch's setting). Writes the result (with the
    machine record) atomically to ``json_path`` when given. Returns the result dict.
    """
    _check(configs)
    if threads < 0:
        raise TorchhandError(f"threads: expected >= 0, got {threads}")
    before_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        return _run(configs, json_path, show)
    finally:
        torch.set_num_threads(before_threads)


def _run(configs: Mapping[str, SuiteConfig], json_path, show: bool) -> dict:
    t_start = time.perf_counter()
    devices = sorted({str(check_device(c.device)) for c in configs.values()})
    machine = machine_info(devices[0] if len(devices) == 1 else None)
    result: dict = {
        "machine": machine,
        "benchmark": "torchhand bench",
        "suites_run": list(configs),
        "device": devices[0] if len(devices) == 1 else devices,
        "quick": all(c.quick for c in configs.values()),
        "suites": {},
    }
    if show:
        print(
            f"# torchhand bench: torchhand {machine['torchhand']} at {machine['commit']}"
            f"{' (uncommitted changes)' if machine['dirty'] else ''}, torch {machine['torch']}, python "
            f"{machine['python']}; {machine['cores_usable']} of {machine['cores']} cores, {machine['torch_threads']} "
            f"torch threads; {', '.join(devices)}"
        )
    for name, cfg in configs.items():
        suite = SUITES[name]
        dev = check_device(cfg.device)
        before = calibration_ms(dev)
        t0 = time.perf_counter()
        out = suite.run(cfg)
        wall = time.perf_counter() - t0
        after = calibration_ms(dev)
        res = {
            "config": dataclasses.asdict(cfg),
            "calibration_ms": {"before": before, "after": after, "ratio": after / before},
            "wall_s": wall,
            **out,
        }
        result["suites"][name] = res
        if show:
            _header(name, suite, cfg, res)
            suite.show(res)
    result["wall_s"] = time.perf_counter() - t_start
    if json_path is not None:
        write_json(json_path, result)
        if show:
            print(f"\nwrote {json_path}")
    return result


def _header(name: str, suite: Suite, cfg: SuiteConfig, res: dict) -> None:
    cal = res["calibration_ms"]
    flag = ""
    if not 1 / CALIBRATION_WARN <= cal["ratio"] <= CALIBRATION_WARN:
        flag = " -- the machine's load changed during the suite: compare its times with care"
    print(
        f"\n## {name}: {suite.summary}\n# on {cfg.device}{' (quick)' if cfg.quick else ''}, {res['wall_s']:.1f} s; "
        f"medians; calibration x*x+x on 2^19 floats {cal['before']:.3f} ms before, {cal['after']:.3f} ms after{flag}"
    )


def default_json_path(suites: tuple[str, ...] | None, device: str, out_dir: str | os.PathLike) -> Path:
    """``DIR/bench_<device>.json`` for the default run, ``DIR/bench_<suites>_<device>.json`` otherwise."""
    dev = check_device(device).type
    if suites is None:
        return Path(out_dir) / f"bench_{dev}.json"
    label = "all" if set(suites) == set(SUITES) else "-".join(suites)
    return Path(out_dir) / f"bench_{label}_{dev}.json"


def bench(
    suites: tuple[str, ...] | None = None,
    device: str = "cpu",
    quick: bool = False,
    json_path: str | os.PathLike | None = None,
    out_dir: str | os.PathLike | None = None,
    threads: int = 0,
) -> dict:
    """What ``torchhand bench`` does: the suites' standard (or ``quick``) configs on ``device``, run and written.

    ``suites=None`` is the default run (:data:`DEFAULT_RUN`). Figures go to ``out_dir``; the JSON to
    ``json_path``, by default :func:`default_json_path` in ``out_dir`` (no JSON without either).
    """
    configs = suite_configs(suites, device, quick, None if out_dir is None else str(out_dir))
    if json_path is None and out_dir is not None:
        json_path = default_json_path(suites, device, out_dir)
    return run_suites(configs, json_path, threads)


def build_parser(prog: str = "python scripts/bench.py") -> argparse.ArgumentParser:
    """The arguments of the benchmark entry point (``scripts/bench.py``, also ``torchhand bench`` in a checkout)."""
    p = argparse.ArgumentParser(prog=prog, description="Run torchhand's benchmark suites: tables and JSON.")
    p.add_argument(
        "--suite",
        metavar="NAMES",
        help="comma-separated suites among " + ", ".join(SUITES) + ", or 'all' (default: carving, tracking and the "
        "Adam baseline)",
    )
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--quick", action="store_true", help="tiny settings (a smoke run of a few seconds)")
    p.add_argument(
        "--json", metavar="PATH", help="write the results here (default: DIR/bench_<device>.json, with --suite "
        "DIR/bench_<suites>_<device>.json)"
    )  # fmt: skip
    p.add_argument("--out", metavar="DIR", default="out", help="folder of the JSON and the figures")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    return p


def main(argv: list[str] | None = None, prog: str = "python scripts/bench.py") -> int:
    """Parse ``argv`` and run :func:`bench`; a bad argument or input is one line on stderr and exit code 1 (2 for
    a usage error, as argparse gives)."""
    args = build_parser(prog).parse_args(argv)
    try:
        suites = parse_suites(args.suite)
        check_device(args.device)
        check_output(args.out, folder=True, what="--out")
        check_output(args.json or default_json_path(suites, args.device, args.out), what="--json")
        bench(suites, args.device, quick=args.quick, json_path=args.json, out_dir=args.out, threads=args.threads)
    except (TorchhandError, OSError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
    return 0
