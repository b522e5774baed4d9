"""``torchhand calibrate``: the hand's shape estimated from a sequence file's voxels -> SHAPE.json."""

from __future__ import annotations

import argparse

from torchhand.cli.common import add_fit_flags, add_hand_choice, check_voxel_size
from torchhand.cli.track import calibrated_model, tracking_inputs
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
    p.add_argument("--method", choices=["exact", "paper"], default="exact")
    add_hand_choice(p)
    p.add_argument("--device", default="cpu")
    p.add_argument("--voxel-size", type=float, default=0.003, help="for carving when the file has no /points")
    add_fit_flags(p)


def run(args: argparse.Namespace) -> int:
    import time

    device = check_device(args.device)
    check_voxel_size(args.voxel_size)
    if args.frames < 1:
        raise TorchhandError(f"--frames: expected a number >= 1, got {args.frames}")
    item, model, points, mask, cfg, start = tracking_inputs(args, device)
    t0 = time.perf_counter()
    _, shape = calibrated_model(model, item.hand.shape, points, mask, start, cfg, True, True, args.frames)
    shape.save(args.out)
    print(f"wrote {args.out} in {time.perf_counter() - t0:.1f} s")
    return 0
