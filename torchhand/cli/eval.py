"""``torchhand eval``: many sequence files tracked and scored against their ground truth -> REPORT_DIR."""

from __future__ import annotations

import argparse
import sys

from torchhand.cli.common import (
    CliError,
    add_hand_choice,
    add_track_flags,
    check_voxel_size,
    print_frame_flags,
    print_lost_frames,
    track_config,
)

HELP = "track many sequence files and score them against ground truth -> REPORT_DIR"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="SEQ.h5|DIR", help="sequence files, or folders of *.h5 files")
    p.add_argument("--out", required=True, metavar="REPORT_DIR", help="report folder (report.json, CSV, plots)")
    p.add_argument(
        "--init",
        choices=["pose", "keypoints", "auto"],
        default="pose",
        help="frame 0 from the true pose or keypoints, or auto (multi-start, no ground truth used)",
    )
    p.add_argument("--device", default="cpu", help="cpu or cuda; under torchrun with CUDA: cuda:LOCAL_RANK")
    p.add_argument("--dtype", choices=["float64", "float32"], default="float64",
                   help="float64 (default) makes results independent of batching; float32 is faster")  # fmt: skip
    p.add_argument("--batch-size", type=int, default=32, help="sequences tracked together (0: all)")
    p.add_argument("--voxel-size", type=float, default=0.003, help="for carving files without /points")
    add_hand_choice(p)
    add_track_flags(p)
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the stored results (REPORT_DIR/results) of sequences whose file and settings are unchanged",
    )


def run(args: argparse.Namespace) -> int:
    from torchhand.eval.evaluation import EvalConfig, evaluate

    if args.batch_size < 0:
        raise CliError(f"--batch-size must be >= 0, got {args.batch_size}")
    check_voxel_size(args.voxel_size)
    cfg = EvalConfig(
        inputs=list(args.inputs), out=args.out, track=track_config(args), init=args.init, device=args.device,
        dtype=args.dtype, batch_size=args.batch_size, voxel_size=args.voxel_size, hand=args.hand, side=args.side,
        override_hand=args.override_hand, plots=not args.no_plots, resume=args.resume,
    )  # fmt: skip
    report = evaluate(cfg)
    if report is None:  # a torchrun process other than rank 0
        return 0
    m, t = report["overall"]["metrics"], report["timing"]
    score = "no keypoint error" if m["mean_mm"] is None else f"mean keypoint error {m['mean_mm']:.2f} mm"
    auc = "" if m["auc"] is None else f", AUC {m['auc']:.3f}"
    msg = (
        f"wrote {args.out}/report.json: {report['overall']['sequences']} sequences, {m['frames']} frames, "
        f"{score}{auc}, {t['frames_per_second']:.1f} frames/s"
    )
    failed = report["overall"]["failed"]
    if failed:
        msg += f", {len(failed)} failed"
    if t.get("resumed_sequences"):
        msg += f", {t['resumed_sequences']} resumed"
    if report["skipped"]:
        msg += f", {len(report['skipped'])} skipped"
    print(msg)
    print_frame_flags(m["empty_frames"], m["sparse_frames"], m["frames"])
    print_lost_frames(report["overall"]["tracking"]["lost_frames"], m["frames"])
    for s in report["sequences"]:
        if s["status"] == "failed":
            print(f"failed {s['path']}: {s['reason']}")
    for skipped in report["skipped"]:  # each file and why (the reason without the path it often repeats)
        print(f"skipped {skipped['path']}: {skipped['reason'].replace(skipped['path'] + ': ', '', 1)}")
    if not m["scored_frames"]:  # the report says what happened; nothing was measured
        print("torchhand eval: error: no sequence had a frame with voxels to score", file=sys.stderr)
        return 1
    return 0
