"""What several commands share: the user-mistake error, flag names in messages, warnings, the shared flags."""

from __future__ import annotations

import argparse
import sys

__all__ = [
    "CliError",
    "flag_message",
    "warn",
    "check_voxel_size",
    "add_hand_choice",
    "add_fit_flags",
    "print_frame_flags",
]


class CliError(Exception):
    """A user mistake on the command line (bad argument combination, missing file)."""


def flag_message(message: str) -> str:
    """A config error ``"name: ..."`` as the command-line flag ``"--name: ..."``."""
    name, sep, rest = message.partition(":")
    return f"--{name.replace('_', '-')}:{rest}" if sep and name.isidentifier() else message


def warn(args: argparse.Namespace, message: str) -> None:
    """A warning of the command: one line on stderr, the run goes on."""
    print(f"torchhand {args.command}: warning: {message}", file=sys.stderr)


def check_voxel_size(value: float) -> None:
    """``--voxel-size`` in the range :func:`torchhand.observe.grid.check_voxel_size` accepts."""
    from torchhand.observe.grid import check_voxel_size as check

    check(value, "--voxel-size")


def add_hand_choice(p: argparse.ArgumentParser) -> None:
    """``--hand``, ``--side`` and ``--override-hand`` of the commands that track files (track, eval)."""
    p.add_argument("--hand", help="hand file: a URDF or a HandShape JSON (default: the hand the file records)")
    p.add_argument(
        "--side", choices=["right", "left"], default=None, help="default: the file's (right for a file without one)"
    )
    p.add_argument(
        "--override-hand",
        action="store_true",
        help="track with --hand/--side even where they contradict the hand the file records",
    )


def add_fit_flags(p: argparse.ArgumentParser) -> None:
    """``--hull-aware``, ``--low-lag`` and ``--digit-restarts`` of the commands that track files."""
    p.add_argument(
        "--hull-aware",
        action="store_true",
        help="voxels are a visual hull: leave out the phantom volume the pose's own hull predicts (the file's cameras)",
    )
    p.add_argument(
        "--low-lag", action="store_true", help="stop each frame's EM on the pose step alone (ECMConfig.low_lag)"
    )
    p.add_argument(
        "--digit-restarts",
        action="store_true",
        help="fit each frame also with each digit reset to rest, keep the best (6x the work; frees stuck digits)",
    )


def print_frame_flags(empty: int, sparse: int, frames: int) -> None:
    """The lines of ``track`` and ``eval`` about frames without (or with too few) voxels, when there are any."""
    if empty:
        print(f"{empty} of {frames} frames had no voxels (left out of the keypoint error)")
    if sparse:
        print(f"{sparse} of {frames} frames had far fewer voxels than the hand predicts (sparse, not fitted)")
