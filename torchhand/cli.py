"""The ``torchhand`` command line: parses arguments, calls the library, prints one-line errors.

Each subcommand is a ``(name, help, add_arguments, run)`` entry; ``run(args)`` returns an exit code.
"""

from __future__ import annotations

import argparse
import json
import sys

from . import __version__
from .errors import TorchhandError

__all__ = ["main", "build_parser"]


class CliError(Exception):
    """A user mistake on the command line (bad argument combination, missing file)."""


# ---------------------------------------------------------------------------------------------- model
def _add_model(p: argparse.ArgumentParser) -> None:
    p.add_argument("--hand", help="hand file: a URDF or a HandShape JSON (default: the built-in right hand)")
    p.add_argument("--side", choices=["right", "left"], default="right", help="for a HandShape JSON")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.add_argument("--urdf-out", metavar="PATH", help="write the URDF of the chosen hand")


def _run_model(args: argparse.Namespace) -> int:
    import math

    import torch

    from .io_utils import atomic_write_text
    from .model import HandModel

    model = HandModel.load(args.hand, side=args.side)
    lower, upper = model.lower.tolist(), model.upper.tolist()
    vol = model.segment_volumes.tolist()
    sd = model.segment_covariances_local.double()
    sizes = [[math.sqrt(max(v, 0.0)) for v in row] for row in torch.linalg.eigvalsh(sd).tolist()]
    info = {
        "name": model.description.name,
        "side": model.side,
        "parameters": [
            {"name": n, "lower": None if math.isinf(lo) else lo, "upper": None if math.isinf(hi) else hi}
            for n, lo, hi in zip(model.param_names, lower, upper)
        ],
        "segments": [
            {"name": n, "volume_cm3": v * 1e6, "std_mm": [s * 1e3 for s in sz]}
            for n, v, sz in zip(model.segment_names, vol, sizes)
        ],
        "keypoints": list(model.keypoint_names),
    }
    if args.urdf_out:
        atomic_write_text(args.urdf_out, model.urdf)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"hand {info['name']} ({info['side']}): 27 pose parameters, 16 segments, 21 keypoints")
    print(f"\n{'#':>2}  {'parameter':<16} {'lower':>10} {'upper':>10}  unit")
    for i, p in enumerate(info["parameters"]):
        unit = "m" if i < 3 else "rad"
        lo = "-inf" if p["lower"] is None else f"{p['lower']:.4f}"
        hi = "inf" if p["upper"] is None else f"{p['upper']:.4f}"
        print(f"{i:>2}  {p['name']:<16} {lo:>10} {hi:>10}  {unit}")
    print(f"\n{'#':>2}  {'segment':<16} {'volume cm3':>10}  principal std (mm)")
    for i, s in enumerate(info["segments"]):
        print(f"{i:>2}  {s['name']:<16} {s['volume_cm3']:>10.2f}  " + " ".join(f"{v:6.2f}" for v in s["std_mm"]))
    print("\nkeypoints: " + ", ".join(f"{i} {n}" for i, n in enumerate(info["keypoints"])))
    if args.urdf_out:
        print(f"\nwrote {args.urdf_out}")
    return 0


COMMANDS = [
    ("model", "show the hand model: parameters, limits, segments, keypoints", _add_model, _run_model),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchhand",
        description="Hand pose estimation from voxel data by Expectation-Constrained-Maximization.",
    )
    parser.add_argument("--version", action="version", version=f"torchhand {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text, add, run in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        add(p)
        p.set_defaults(_run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except (TorchhandError, CliError, OSError) as e:
        print(f"torchhand {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"torchhand {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
