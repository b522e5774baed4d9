"""``torchhand carve``: visual-hull voxels carved from a sequence's silhouettes."""

from __future__ import annotations

import argparse

from torchhand.cli.common import CliError, check_voxel_size
from torchhand.errors import check_device, check_output

HELP = "add visual-hull voxels carved from a sequence's silhouettes"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequence", metavar="SEQ.h5")
    dest = p.add_mutually_exclusive_group(required=True)
    dest.add_argument("--out", metavar="OUT.h5", help="the carved sequence file (not SEQ.h5 itself)")
    dest.add_argument(
        "--in-place", action="store_true", help="replace SEQ.h5's voxels, keeping its other datasets and attributes"
    )
    p.add_argument("--voxel-size", type=float, default=0.003)
    p.add_argument("--min-cameras", type=int, default=None)
    p.add_argument("--dilate", type=int, default=1, help="silhouette dilation before carving (pixels)")
    p.add_argument("--device", default="cpu")


def run(args: argparse.Namespace) -> int:
    from torchhand.data.pipeline import with_carved_voxels
    from torchhand.data.sequence import foreign_objects, read_sequence, write_sequence

    device = check_device(args.device)
    check_voxel_size(args.voxel_size)
    if args.min_cameras is not None and args.min_cameras < 1:
        raise CliError(f"--min-cameras: expected >= 1, got {args.min_cameras}")
    if args.dilate < 0:
        raise CliError(f"--dilate: expected >= 0 pixels, got {args.dilate}")
    target = args.sequence if args.in_place else args.out
    check_output(target, [] if args.in_place else [args.sequence], what="--out")
    seq = read_sequence(args.sequence)
    if seq.silhouettes is None:
        raise CliError(f"{args.sequence} has no /silhouettes to carve")
    if args.in_place:
        foreign = foreign_objects(args.sequence)
        if foreign:
            raise CliError(
                f"{args.sequence}: holds {', '.join(foreign)}, which the sequence format does not know and a rewrite "
                "would lose: carve into another file with --out"
            )
    out = with_carved_voxels(seq, args.voxel_size, args.min_cameras, args.dilate, device)
    write_sequence(target, out)
    labels = ""
    if seq.labels is not None:
        labels = "; labels kept" if out.labels is not None else "; labels dropped: they label the old voxels"
    how = f"carved {target} in place" if args.in_place else f"wrote {target}"
    print(
        f"{how}: {out.num_frames} frames, {out.mask.sum(1).float().mean():.0f} mean voxels per frame "
        f"(visual hull, voxel size {args.voxel_size:g} m{labels})"
    )
    return 0
