"""What several commands share: the user-mistake error, flag names in messages, warnings, the shared flags, and the
one translation of the tracking flags (and a ``--config TRACK.json`` file) into a
:class:`~torchhand.estimate.track_config.TrackConfig` (:func:`track_config`)."""

from __future__ import annotations

import argparse
import sys

__all__ = [
    "CliError",
    "flag_message",
    "warn",
    "check_voxel_size",
    "add_hand_choice",
    "add_track_flags",
    "track_config",
    "TRACK_DEFAULTS",
    "print_frame_flags",
    "print_lost_frames",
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


def add_track_flags(p: argparse.ArgumentParser) -> None:
    """The tracking flags of the commands that track files (track, calibrate, eval): ``--config TRACK.json`` and
    the switches that override it. Each defaults to None (not given), so that :func:`track_config` can tell a flag
    given from one left out."""
    p.add_argument(
        "--config",
        metavar="TRACK.json",
        help="tracking settings (TrackConfig.save; a file may name only some); the flags below override it",
    )
    p.add_argument("--method", choices=["exact", "paper"], default=None, help="the M-step (default: exact)")
    p.add_argument("--no-outliers", action="store_true", default=None, help="no uniform outlier component")
    p.add_argument(
        "--no-velocity",
        action="store_true",
        default=None,
        help="start each frame from the previous pose, not a constant-velocity one",
    )
    p.add_argument("--no-recover", action="store_true", default=None, help="do not re-initialise frames judged lost")
    p.add_argument(
        "--hull-aware",
        action="store_true",
        default=None,
        help="voxels are a visual hull: leave out the phantom volume the pose's own hull predicts (the file's cameras)",
    )
    p.add_argument(
        "--low-lag",
        action="store_true",
        default=None,
        help="stop each frame's EM on the pose step alone (ECMConfig.low_lag)",
    )
    p.add_argument(
        "--digit-restarts",
        action="store_true",
        default=None,
        help="fit each frame also with each digit reset to rest, keep the best (6x the work; frees stuck digits)",
    )


#: the settings the commands track with where neither a flag nor the ``--config`` file says otherwise: the
#: library's ``TrackConfig()`` with recovery on
TRACK_DEFAULTS = {"recover": True}


def track_config(args: argparse.Namespace):
    """The :class:`~torchhand.estimate.track_config.TrackConfig` of a command's tracking flags
    (:func:`add_track_flags`): ``TrackConfig(**TRACK_DEFAULTS)``, the settings the ``--config`` file names in
    their place, and the flags given on the command line in place of those."""
    from torchhand.estimate.track_config import TrackConfig, TrackConfigError

    base = TrackConfig(**TRACK_DEFAULTS)
    if args.config is not None:
        base = TrackConfig.load(args.config, base=base)
    try:
        return base.with_flags(
            method=args.method,
            outliers=False if args.no_outliers else None,
            low_lag=bool(args.low_lag),
            velocity=False if args.no_velocity else None,
            recover=False if args.no_recover else None,
            hull_aware=True if args.hull_aware else None,
            digit_restarts=True if args.digit_restarts else None,
        )
    except TrackConfigError as e:
        raise CliError(flag_message(str(e))) from None


def print_frame_flags(empty: int, sparse: int, frames: int) -> None:
    """The lines of ``track`` and ``eval`` about frames without (or with too few) voxels, when there are any."""
    if empty:
        print(f"{empty} of {frames} frames had no voxels (left out of the keypoint error)")
    if sparse:
        print(f"{sparse} of {frames} frames had far fewer voxels than the hand predicts (sparse, not fitted)")


def print_lost_frames(lost: int, frames: int) -> None:
    """The line of ``track`` and ``eval`` about fits judged lost by their quality, when there are any."""
    if lost:
        from torchhand.estimate.likelihood import LOST_QUALITY

        print(f"{lost} of {frames} frames lost: the fit is not where the voxels are (quality below {LOST_QUALITY})")
