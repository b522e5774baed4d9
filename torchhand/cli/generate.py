"""``torchhand generate``: synthetic training labels in shards, resumable (torchrun too) -> DIR."""

from __future__ import annotations

import argparse
import os

from torchhand.cli.common import CliError
from torchhand.errors import check_device, check_output

HELP = "synthetic training labels in shards, resumable (torchrun too) -> DIR"


def add_arguments(p: argparse.ArgumentParser) -> None:
    # defaults are GenerateConfig's (or the --config file's); a flag given here overrides both
    p.add_argument("--config", metavar="GEN.json", help="a JSON object of GenerateConfig fields")
    p.add_argument("--preset", choices=["voxels", "multiview"], help="what each sample holds (default voxels)")
    p.add_argument("--samples", type=int, help="number of samples (default 1000)")
    p.add_argument("--shard-size", type=int, help="samples per shard file (default 256)")
    p.add_argument("--seed", type=int)
    p.add_argument("--shards", metavar="K,K,...", help="only these shards (e.g. for the jobs of a job array)")
    p.add_argument("--voxel-size", type=float, help="metres (default 0.003)")
    p.add_argument("--grid-size", type=int, help="cells per side of the occupancy cube (default 64)")
    p.add_argument("--poses", choices=["prior", "uniform"], help="the pose prior (default) or uniform angles")
    p.add_argument("--hands", choices=["random", "default"], help="a random hand per shard (default) or ours")
    p.add_argument("--cameras", type=int, help="multiview: cameras per rig (default 8)")
    p.add_argument("--resolution", type=int, help="multiview: image height = width in pixels (default 256)")
    p.add_argument("--jitter", metavar="LO,HI", help="per-sample voxel jitter std range (m)")
    p.add_argument("--outliers", metavar="LO,HI", help="per-sample clutter range (points per voxel)")
    p.add_argument("--wrist", type=float, help="probability of a forearm blob (voxels preset)")
    p.add_argument("--erode", metavar="LO,HI", help="multiview: per-sample silhouette erosion range (pixels)")
    p.add_argument("--dilate", metavar="LO,HI", help="multiview: per-sample silhouette dilation range (pixels)")
    p.add_argument("--flip", metavar="LO,HI", help="multiview: per-sample range of the fraction of flipped pixels")
    p.add_argument("--missing-camera", type=float, metavar="P", help="multiview: probability of a blank camera")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", required=True, metavar="DIR", help="folder of the shards and manifest.json")


def _numbers(text: str, flag: str, kind=float) -> list:
    try:
        return [kind(v) for v in text.split(",")]
    except ValueError:
        raise CliError(f"{flag}: expected comma-separated numbers, got {text!r}") from None


def run(args: argparse.Namespace) -> int:
    from torchhand.generate import GenerateConfig, generate

    check_device(args.device)
    check_output(args.out, folder=True, what="--out", inputs=[args.config])
    given = {
        "preset": args.preset, "samples": args.samples, "shard_size": args.shard_size, "seed": args.seed,
        "voxel_size": args.voxel_size, "grid_size": args.grid_size, "poses": args.poses, "hands": args.hands,
        "cameras": args.cameras, "resolution": args.resolution, "wrist": args.wrist,
        "shards": None if args.shards is None else _numbers(args.shards, "--shards", int),
        "jitter": None if args.jitter is None else _numbers(args.jitter, "--jitter"),
        "outliers": None if args.outliers is None else _numbers(args.outliers, "--outliers"),
        "erode": None if args.erode is None else _numbers(args.erode, "--erode", int),
        "dilate": None if args.dilate is None else _numbers(args.dilate, "--dilate", int),
        "flip": None if args.flip is None else _numbers(args.flip, "--flip"),
        "missing_camera": args.missing_camera,
    }  # fmt: skip
    given = {k: v for k, v in given.items() if v is not None}
    run = {"out": args.out, "device": args.device, "progress": True}
    cfg = GenerateConfig.from_json(args.config, **given, **run) if args.config else GenerateConfig(**given, **run)
    manifest = generate(cfg)
    if manifest is not None:
        total = sum(s["bytes"] for s in manifest["shards"])
        print(
            f"wrote {args.out}/manifest.json: {manifest['samples']} samples in {len(manifest['shards'])} shards "
            f"({manifest['made_now']} made now), {total / manifest['samples'] / 1024:.1f} kB per sample"
        )
    elif cfg.shards is not None and int(os.environ.get("RANK", "0") or 0) == 0:
        print(f"wrote shards {cfg.shards} of {args.out} (the manifest comes with the last missing shard)")
    return 0
