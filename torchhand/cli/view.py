"""``torchhand view``: a sequence and its results in 3D with rerun, or a recording file."""

from __future__ import annotations

import argparse

from torchhand.cli.common import CliError

HELP = "show a sequence and its results in 3D with rerun (extra torchhand[view]) or save OUT.rrd"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequence", metavar="SEQ.h5", help="a sequence file (voxels, cameras, silhouettes, ground truth)")
    p.add_argument("results", nargs="*", metavar="RESULT.h5", help="result files of it (shown side by side)")
    p.add_argument("--save", metavar="OUT.rrd", help="write a recording for a viewer elsewhere (default: spawn one)")
    p.add_argument("--frames", metavar="A:B", help="a frame range, Python slice syntax (default all)")
    p.add_argument("--sigma", type=float, default=2.0, help="ellipsoid size in standard deviations")
    p.add_argument("--no-silhouettes", action="store_true", help="leave the silhouette images out")


def run(args: argparse.Namespace) -> int:
    from torchhand.view import ViewConfig, view

    if not args.sigma > 0:
        raise CliError(f"--sigma must be > 0, got {args.sigma}")
    cfg = ViewConfig(args.sequence, list(args.results), args.save, args.frames, args.sigma, not args.no_silhouettes)
    info = view(cfg)
    where = f"wrote {info['save']}" if info["save"] else "sent to the viewer"
    names = ", ".join(info["results"]) or "no results"
    print(f"{where}: {info['frames']} frames, {info['cameras']} cameras, results: {names}")
    return 0
