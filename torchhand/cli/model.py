"""``torchhand model``: the hand model's parameters, limits, segments and keypoints."""

from __future__ import annotations

import argparse
import json

from torchhand.errors import check_output

HELP = "show the hand model: parameters, limits, segments, keypoints"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--hand", help="hand file: a URDF or a HandShape JSON (default: the built-in right hand)")
    p.add_argument("--side", choices=["right", "left"], default="right", help="for a HandShape JSON")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.add_argument("--urdf-out", metavar="PATH", help="write the URDF of the chosen hand")


def run(args: argparse.Namespace) -> int:
    from torchhand.atomic import atomic_write_text
    from torchhand.hand.model import HandModel
    from torchhand.hand.summary import describe, format_description

    if args.urdf_out:
        check_output(args.urdf_out, [args.hand], what="--urdf-out")
    model = HandModel.load(args.hand, side=args.side)
    info = describe(model)
    if args.urdf_out:
        atomic_write_text(args.urdf_out, model.urdf)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(format_description(info))
    if args.urdf_out:
        print(f"\nwrote {args.urdf_out}")
    return 0
