"""``torchhand simulate``: a motion, cameras, silhouettes and voxels -> SEQ.h5."""

from __future__ import annotations

import argparse

from torchhand.cli.common import CliError, flag_message
from torchhand.errors import TorchhandError, check_device, check_output

HELP = "simulate a sequence: motion, cameras, silhouettes, voxels -> SEQ.h5"
#: the names of torchhand.hand.motions.MOTIONS, written out so that --help imports no model code
MOTION_CHOICES = ["wave", "random", "fist-closing", "open", "fist", "pinch", "point"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--motion",
        choices=MOTION_CHOICES,
        default="wave",
        help="fist-closing: open to fist in 2/3 of the frames, then held",
    )
    src.add_argument("--poses", metavar="POSES.npy", help="a (T, 27) array of poses")
    p.add_argument("--frames", type=int, default=50, help="number of frames (ignored with --poses; the wave: >= 5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cameras", type=int, default=8)
    p.add_argument("--rig", metavar="RIG.json", help="a camera rig file (Cameras.save) instead of the default rig")
    p.add_argument("--resolution", type=int, default=256, help="image height = width in pixels")
    p.add_argument("--distance", type=float, default=0.45, help="camera distance from the hand (m)")
    p.add_argument("--voxel-size", type=float, default=0.003, help="metres")
    p.add_argument("--voxels", choices=["cylinders", "hull", "none"], default="cylinders")
    p.add_argument(
        "--hand-model",
        choices=["cylinders", "realistic"],
        default="cylinders",
        help="the observed hand: the model's cylinders, or a smooth realistic surface on the same skeleton "
        "(torchhand.observe.realistic; --voxels cylinders then fills it)",
    )
    p.add_argument("--hand", help="hand file: a URDF or a HandShape JSON")
    p.add_argument("--side", choices=["right", "left"], default="right")
    n = p.add_argument_group("noise")
    n.add_argument("--jitter", type=float, default=0.0, help="voxel position noise std (m)")
    n.add_argument("--outliers", type=float, default=0.0, help="fraction of clutter voxels")
    n.add_argument("--drop", type=float, default=0.0, help="fraction of voxels removed as a missing part")
    n.add_argument("--wrist", action="store_true", help="add a forearm blob below the palm")
    n.add_argument("--erode", type=int, default=0, help="silhouette erosion (pixels)")
    n.add_argument("--dilate", type=int, default=0, help="silhouette dilation (pixels)")
    n.add_argument("--flip", type=float, default=0.0, help="fraction of flipped silhouette pixels")
    n.add_argument("--missing-camera", type=int, default=None, help="blank this camera's silhouettes")
    n.add_argument("--min-cameras", type=int, default=None, help="hull: occupied in at least k cameras")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", required=True, metavar="SEQ.h5")


def _simulation_config(args: argparse.Namespace):
    from torchhand.hand.motions import MIN_FRAMES
    from torchhand.observe.simulate import SimulationConfig

    if not args.poses:
        least = MIN_FRAMES.get(args.motion, 1)
        if args.frames < least:
            raise CliError(f"--frames: the {args.motion} motion needs at least {least} frame(s), got {args.frames}")
    try:
        return SimulationConfig(
            voxel_size=args.voxel_size, voxels=args.voxels, cameras=args.cameras, resolution=args.resolution,
            distance=args.distance, jitter=args.jitter, outliers=args.outliers, drop=args.drop, wrist=args.wrist,
            erode=args.erode, dilate=args.dilate, flip=args.flip, missing_camera=args.missing_camera,
            min_cameras=args.min_cameras, seed=args.seed, hand_model=args.hand_model,
        )  # fmt: skip
    except TorchhandError as e:  # name the flag: "voxel_size: ..." -> "--voxel-size: ..."
        raise CliError(flag_message(str(e))) from None


def run(args: argparse.Namespace) -> int:
    from torchhand.data.pipeline import HandSpec, simulate_sequence
    from torchhand.data.poses import load_poses
    from torchhand.data.sequence import write_sequence
    from torchhand.hand.motions import motion

    device = check_device(args.device)
    cfg = _simulation_config(args)
    check_output(args.out, [args.poses, args.rig, args.hand], what="--out")
    spec = HandSpec.load(args.hand, side=args.side)
    model = spec.model().to(device)
    poses = load_poses(args.poses, model) if args.poses else motion(model, args.motion, args.frames, args.seed)
    cameras = None
    if args.rig:
        from torchhand.observe.cameras import Cameras

        cameras = Cameras.load(args.rig)
    seq = simulate_sequence(model, poses, cfg, cameras=cameras, hand=spec)
    write_sequence(args.out, seq)
    n = "no" if seq.mask is None else f"{seq.mask.sum(1).float().mean():.0f} mean"
    n_cams = seq.cameras_K.shape[0]
    print(f"wrote {args.out}: {seq.num_frames} frames, {n_cams} cameras, {n} voxels per frame ({args.voxels})")
    return 0
