"""``torchhand demo``: the paper's wave experiment on built-in data: table, figures, results.json."""

from __future__ import annotations

import argparse

from torchhand.cli.common import CliError, check_voxel_size

HELP = "run the paper's wave experiment on built-in data: table, figures, results.json"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo_out", help="folder for results.json and the figures")
    p.add_argument("--device", default="cpu")
    p.add_argument("--frames", type=int, default=50, help="frames of the wave to use (5 to 50)")
    p.add_argument("--voxel-size", type=float, default=0.003)
    p.add_argument("--cameras", type=int, default=8)
    p.add_argument("--view", action="store_true", help="also record OUT/demo.rrd for rerun (extra torchhand[view])")


def run(args: argparse.Namespace) -> int:
    from torchhand.demo import DemoConfig, run_demo

    if not 5 <= args.frames <= 50:
        raise CliError(f"--frames must be between 5 and 50, got {args.frames}")
    if args.cameras < 2:
        raise CliError(f"--cameras must be >= 2, got {args.cameras}")
    check_voxel_size(args.voxel_size)
    run_demo(DemoConfig(args.out, args.device, args.frames, args.voxel_size, args.cameras, view=args.view))
    return 0
