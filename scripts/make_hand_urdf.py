"""Regenerate assets/hand_right.urdf (and assets/hand_left.urdf) from the default HandShape.

Usage: python scripts/make_hand_urdf.py [--check]
With --check nothing is written; the exit code says whether the committed files are up to date.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from torchhand.atomic import atomic_write_text
from torchhand.hand.shape import HandShape

ASSETS = Path(__file__).resolve().parent.parent / "assets"


def expected() -> dict[Path, str]:
    shape = HandShape()
    return {ASSETS / f"hand_{side}.urdf": shape.to_urdf(side) for side in ("right", "left")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check that the committed files are current")
    args = parser.parse_args()
    stale = [p for p, text in expected().items() if not p.exists() or p.read_text() != text]
    if args.check:
        for p in stale:
            print(f"out of date: {p}")
        return 1 if stale else 0
    for p, text in expected().items():
        atomic_write_text(p, text)
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
