"""``torchhand track``: one sequence file tracked with ECM -> RESULT.h5 (and the tracking inputs calibrate shares)."""

from __future__ import annotations

import argparse

from torchhand.cli.common import (
    add_hand_choice,
    add_track_flags,
    check_voxel_size,
    print_frame_flags,
    print_lost_frames,
    track_config,
)
from torchhand.errors import check_device, check_output

HELP = "track a sequence file with ECM -> RESULT.h5"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequence", metavar="SEQ.h5")
    p.add_argument("--out", required=True, metavar="RESULT.h5")
    p.add_argument(
        "--init",
        choices=["pose", "keypoints", "auto"],
        default=None,
        help="frame 0 from the true pose or keypoints, or auto (no ground truth: multi-start); default: pose, "
        "else keypoints, else auto, by what the file holds",
    )
    add_hand_choice(p)
    p.add_argument("--device", default="cpu")
    p.add_argument("--voxel-size", type=float, default=0.003, help="for carving when the file has no /points")
    p.add_argument(
        "--calibrate",
        action="store_true",
        help="calibrate the hand's shape first (as torchhand calibrate, 10 frames), then track with it",
    )
    add_track_flags(p)


def tracking_inputs(args: argparse.Namespace, device, config) -> tuple:
    """``track`` and ``calibrate``: the sequence file loaded with the hand asked for (``--hand``, ``--side``) and
    its tracker inputs for the :class:`~torchhand.estimate.track_config.TrackConfig` ``config``: ``item, model,
    points, mask, start`` (``start``: the ``track`` keywords of frame 0's start, and the camera centres when
    hull-aware)."""
    from torchhand.data.pipeline import HandSpec, load_for_tracking, stack_inputs

    check_output(args.out, [args.sequence, args.hand, args.config], what="--out")
    asked = HandSpec.load(args.hand, side=args.side or "right") if args.hand else None
    item = load_for_tracking(
        args.sequence, args.init, args.voxel_size, device, hand=asked, side=args.side, override_hand=args.override_hand
    )
    model = item.hand.model().to(device)
    points, mask, start = stack_inputs([item], item.init, model.device, model.dtype, hull_aware=config.hull_aware)
    return item, model, points, mask, start


def print_calibration(info, shape) -> None:
    """The line of ``track --calibrate`` and ``calibrate`` about the calibration."""
    frames = info.frames.tolist()
    print(f"calibrated the hand's shape on frames {frames} (hand length {shape.hand_length * 1e3:.1f} mm)")


def run(args: argparse.Namespace) -> int:
    import json
    import time

    from torchhand.data.result import write_result
    from torchhand.estimate import track
    from torchhand.estimate.calibrate import track_and_calibrate
    from torchhand.eval.metrics import mean_keypoint_error
    from torchhand.hand.model import HandModel

    device = check_device(args.device)
    check_voxel_size(args.voxel_size)
    config = track_config(args)
    item, model, points, mask, start = tracking_inputs(args, device, config)
    t0 = time.perf_counter()
    extra = {}
    if args.calibrate:
        shape, info = track_and_calibrate(model, points, mask, config=config, shape=item.hand.shape, **start)
        print_calibration(info, shape)
        model = HandModel.from_shape(shape, side=model.side, dtype=model.dtype).to(model.device)
        extra["calibrated"] = 1
    res = track(model, points, mask, config=config, progress=True, **start)
    dt = time.perf_counter() - t0
    write_result(
        args.out, res,
        {"method": config.ecm.method, **item.hand.attrs(), "init": item.init, "outliers": int(config.ecm.outliers),
         "recover": int(config.recover), "hull_aware": int(config.hull_aware),
         "digit_restarts": int(config.digit_restarts), "track": json.dumps(config.to_dict(), sort_keys=True),
         "source": str(args.sequence), **extra},
    )  # fmt: skip
    T = res.pose.shape[1]
    empty = res.empty[0].cpu()
    msg = f"wrote {args.out}: {T} frames in {dt:.2f} s ({T / dt:.1f} frames/s), method {config.ecm.method}"
    if item.sequence.keypoints is not None:
        err = (mean_keypoint_error(res.keypoints[0].cpu(), item.sequence.keypoints) * 1e3)[~empty]  # scored frames
        if err.numel():
            msg += f", mean keypoint error {err.mean():.2f} mm (worst frame {err.max():.2f} mm)"
        else:
            msg += ", no keypoint error: no frame had voxels"
    if item.init == "auto":
        msg += ", frame 0 initialised automatically"
    print(msg)
    print_frame_flags(int(empty.sum()), int(res.sparse[0].sum()), T)
    unhealthy, reinit = int((res.health[0] < 0).sum()), int(res.reinitialized[0].sum())
    if reinit:
        print(f"{reinit} of {T} frames judged lost and re-initialised")
    if unhealthy:
        then = "" if config.recover else ", not re-initialised"
        print(f"{unhealthy} of {T} frames below health 0 (judged lost{then})")
    print_lost_frames(int(res.lost[0].sum()), T)
    return 0
