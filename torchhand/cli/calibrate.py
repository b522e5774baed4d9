"""``torchhand calibrate``: the hand's shape estimated from a sequence file's voxels -> SHAPE.json."""

from __future__ import annotations

import argparse

from torchhand.cli.common import add_hand_choice, add_track_flags, check_voxel_size, track_config
from torchhand.cli.track import print_calibration, tracking_inputs
from torchhand.errors import TorchhandError, check_device

HELP = "estimate the hand's shape from a sequence file's voxels -> SHAPE.json"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequence", metavar="SEQ.h5")
    p.add_argument("--out", required=True, metavar="SHAPE.json", help="the calibrated HandShape (HandShape.save)")
    p.add_argument(
        "--init",
        choices=["pose", "keypoints", "auto"],
        default=None,
        help="frame 0 of the tracking that gives the starting poses, as for track; default: by what the file holds",
    )
    p.add_argument("--frames", type=int, default=10, help="how many frames to calibrate on (picked by flexion)")
    add_hand_choice(p)
    p.add_argument("--device", default="cpu")
    p.add_argument("--voxel-size", type=float, default=0.003, help="for carving when the file has no /points")
    add_track_flags(p)


def run(args: argparse.Namespace) -> int:
    import time

    from torchhand.estimate.calibrate import CalibrationConfig, track_and_calibrate

    device = check_device(args.device)
    check_voxel_size(args.voxel_size)
    if args.frames < 1:
        raise TorchhandError(f"--frames: expected a number >= 1, got {args.frames}")
    config = track_config(args)
    item, model, points, mask, start = tracking_inputs(args, device, config)
    t0 = time.perf_counter()
    calibration = CalibrationConfig(frames=args.frames)  # its pose steps: the tracking's ECM settings
    shape, info = track_and_calibrate(
        model, points, mask, config=config, calibration=calibration, shape=item.hand.shape, **start
    )
    print_calibration(info, shape)
    shape.save(args.out)
    print(f"wrote {args.out} in {time.perf_counter() - t0:.1f} s")
    return 0
