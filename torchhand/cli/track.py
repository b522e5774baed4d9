"""``torchhand track``: one sequence file tracked with ECM -> RESULT.h5 (and the tracking inputs calibrate shares)."""

from __future__ import annotations

import argparse

from torchhand.cli.common import add_fit_flags, add_hand_choice, check_voxel_size, print_frame_flags
from torchhand.errors import TorchhandError, check_device, check_output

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
    p.add_argument("--no-recover", action="store_true", help="do not re-initialise frames judged lost")
    p.add_argument("--method", choices=["exact", "paper"], default="exact")
    add_hand_choice(p)
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-outliers", action="store_true", help="no uniform outlier component")
    p.add_argument(
        "--no-velocity",
        action="store_true",
        help="start each frame from the previous pose, not a constant-velocity one",
    )
    p.add_argument("--voxel-size", type=float, default=0.003, help="for carving when the file has no /points")
    p.add_argument(
        "--calibrate",
        action="store_true",
        help="calibrate the hand's shape first (as torchhand calibrate, 10 frames), then track with it",
    )
    add_fit_flags(p)


def tracking_inputs(args: argparse.Namespace, device, outliers: bool = True) -> tuple:
    """``track`` and ``calibrate``: the sequence file loaded with the hand asked for (``--hand``, ``--side``), its
    tracker inputs and the fit flags' settings: ``item, model, points, mask, cfg, start`` (``start``: the
    ``track`` keywords)."""
    from torchhand.data.pipeline import HandSpec, load_for_tracking, stack_inputs

    check_output(args.out, [args.sequence, args.hand], what="--out")
    asked = HandSpec.load(args.hand, side=args.side or "right") if args.hand else None
    item = load_for_tracking(
        args.sequence, args.init, args.voxel_size, device, hand=asked, side=args.side, override_hand=args.override_hand
    )
    model = item.hand.model().to(device)
    points, mask, start = stack_inputs([item], item.init, model.device, model.dtype)
    cfg, fit_kw = fit_settings(args, item, model, outliers)
    start.update(fit_kw)
    return item, model, points, mask, cfg, start


def fit_settings(args: argparse.Namespace, item, model, outliers: bool = True) -> tuple:
    """The ECM settings and the extra ``track`` keywords of ``--low-lag``, ``--digit-restarts`` and ``--hull-aware``
    (the camera centres of the file ``item`` holds)."""
    from torchhand.estimate import ECMConfig

    make = ECMConfig.low_lag if args.low_lag else ECMConfig
    cfg = make(method=args.method, outliers=outliers)
    kw = {"digit_restarts": True} if args.digit_restarts else {}
    if not args.hull_aware:
        return cfg, kw
    if not outliers:
        raise TorchhandError("--hull-aware: needs the outlier component (drop --no-outliers)")
    cameras = item.sequence.cameras
    if cameras is None:
        raise TorchhandError(f"--hull-aware: {item.path} has no cameras")
    return cfg, {**kw, "camera_centers": cameras.to(device=model.device, dtype=model.dtype).centers()}


def run(args: argparse.Namespace) -> int:
    import time

    from torchhand.data.result import write_result
    from torchhand.estimate import track
    from torchhand.eval.metrics import mean_keypoint_error

    device = check_device(args.device)
    check_voxel_size(args.voxel_size)
    item, model, points, mask, cfg, start = tracking_inputs(args, device, outliers=not args.no_outliers)
    t0 = time.perf_counter()
    recover = not args.no_recover
    extra = {
        "hull_aware": int(args.hull_aware),
        "low_lag": int(args.low_lag),
        "digit_restarts": int(args.digit_restarts),
    }
    if getattr(args, "calibrate", False):
        velocity = not args.no_velocity
        model, _ = calibrated_model(model, item.hand.shape, points, mask, start, cfg, velocity, recover)
        extra["calibrated"] = 1
    res = track(model, points, mask, config=cfg, velocity=not args.no_velocity, progress=True, recover=recover, **start)
    dt = time.perf_counter() - t0
    write_result(
        args.out, res,
        {"method": args.method, **item.hand.attrs(), "init": item.init, "outliers": int(not args.no_outliers),
         "recover": int(recover), "source": str(args.sequence), **extra},
    )  # fmt: skip
    T = res.pose.shape[1]
    empty = res.empty[0].cpu()
    msg = f"wrote {args.out}: {T} frames in {dt:.2f} s ({T / dt:.1f} frames/s), method {args.method}"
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
    lost, reinit = int((res.health[0] < 0).sum()), int(res.reinitialized[0].sum())
    if reinit:
        print(f"{reinit} of {T} frames judged lost and re-initialised")
    if lost:
        print(f"{lost} of {T} frames below health 0 (judged lost{'' if recover else ', not re-initialised'})")
    return 0


def calibrated_model(model, shape, points, mask, start, cfg, velocity: bool, recover: bool, frames: int = 10):
    """Track the sequence with ``model``, calibrate the hand's shape on ``frames`` of its frames from the tracked
    poses (:func:`torchhand.estimate.calibrate.calibrate_shape`, starting from ``shape``, None for a URDF hand,
    which cannot be calibrated); return the calibrated hand's model and shape."""
    from torchhand.estimate import track
    from torchhand.estimate.calibrate import CalibrationConfig, calibrate_shape
    from torchhand.hand.model import HandModel

    first = track(model, points, mask, config=cfg, velocity=velocity, recover=recover, **start)
    shape, info = calibrate_shape(
        model, points[0], mask[0], poses=first.pose[0], config=CalibrationConfig(frames=frames, ecm=cfg), shape=shape
    )
    print(
        f"calibrated the hand's shape on frames {info.frames.tolist()} (hand length {shape.hand_length * 1e3:.1f} mm)"
    )
    return HandModel.from_shape(shape, side=model.side, dtype=model.dtype).to(model.device), shape
