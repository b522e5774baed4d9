"""The ``torchhand`` command line: parses arguments, calls the library, prints one-line errors.

Each subcommand is a ``(name, help, add_arguments, run)`` entry; ``run(args)`` returns an exit code.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys

from torchhand import __version__
from torchhand.errors import TorchhandError, check_device, check_output
from torchhand.layout import NUM_KEYPOINTS, NUM_PARAMS, NUM_SEGMENTS, PALM_T

__all__ = ["main", "build_parser"]


class CliError(Exception):
    """A user mistake on the command line (bad argument combination, missing file)."""


# ---------------------------------------------------------------------------------------------- model
def _add_model(p: argparse.ArgumentParser) -> None:
    p.add_argument("--hand", help="hand file: a URDF or a HandShape JSON (default: the built-in right hand)")
    p.add_argument("--side", choices=["right", "left"], default="right", help="for a HandShape JSON")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.add_argument("--urdf-out", metavar="PATH", help="write the URDF of the chosen hand")


def _run_model(args: argparse.Namespace) -> int:
    import math

    import torch

    from torchhand.atomic import atomic_write_text
    from torchhand.hand.model import HandModel

    if args.urdf_out:
        check_output(args.urdf_out, [args.hand], what="--urdf-out")
    model = HandModel.load(args.hand, side=args.side)
    lower, upper = model.lower.tolist(), model.upper.tolist()
    vol = model.segment_volumes.tolist()
    sd = model.segment_covariances_local.double()
    sizes = [[math.sqrt(max(v, 0.0)) for v in row] for row in torch.linalg.eigvalsh(sd).tolist()]
    info = {
        "name": model.description.name,
        "side": model.side,
        "parameters": [
            {"name": n, "lower": None if math.isinf(lo) else lo, "upper": None if math.isinf(hi) else hi}
            for n, lo, hi in zip(model.param_names, lower, upper)
        ],
        "segments": [
            {"name": n, "volume_cm3": v * 1e6, "std_mm": [s * 1e3 for s in sz]}
            for n, v, sz in zip(model.segment_names, vol, sizes)
        ],
        "keypoints": list(model.keypoint_names),
    }
    if args.urdf_out:
        atomic_write_text(args.urdf_out, model.urdf)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(
        f"hand {info['name']} ({info['side']}): {NUM_PARAMS} pose parameters, {NUM_SEGMENTS} segments, "
        f"{NUM_KEYPOINTS} keypoints"
    )
    print(f"\n{'#':>2}  {'parameter':<16} {'lower':>10} {'upper':>10}  unit")
    for i, p in enumerate(info["parameters"]):
        unit = "m" if i < PALM_T.stop else "rad"
        lo = "-inf" if p["lower"] is None else f"{p['lower']:.4f}"
        hi = "inf" if p["upper"] is None else f"{p['upper']:.4f}"
        print(f"{i:>2}  {p['name']:<16} {lo:>10} {hi:>10}  {unit}")
    print(f"\n{'#':>2}  {'segment':<16} {'volume cm3':>10}  principal std (mm)")
    for i, s in enumerate(info["segments"]):
        print(f"{i:>2}  {s['name']:<16} {s['volume_cm3']:>10.2f}  " + " ".join(f"{v:6.2f}" for v in s["std_mm"]))
    print("\nkeypoints: " + ", ".join(f"{i} {n}" for i, n in enumerate(info["keypoints"])))
    if args.urdf_out:
        print(f"\nwrote {args.urdf_out}")
    return 0


# ---------------------------------------------------------------------------------------------- simulate
def _add_simulate(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--motion",
        choices=["wave", "random", "fist-closing", "open", "fist", "pinch", "point"],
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


def _read_poses(path: str):
    """A ``(T, 27)`` pose array from a ``.npy`` file (numbers only: nothing is unpickled)."""
    import numpy as np

    advice = "expected a .npy file of a (T, 27) float array, as numpy.save writes it"
    try:
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise CliError(f"cannot read poses from {path!r}: no such file") from None
    except IsADirectoryError:
        raise CliError(f"cannot read poses from {path!r}: it is a folder") from None
    except (OSError, ValueError, EOFError):
        raise CliError(f"cannot read poses from {path!r}: not a NumPy array file ({advice})") from None
    if not isinstance(arr, np.ndarray):  # an .npz archive
        arr.close()
        raise CliError(f"cannot read poses from {path!r}: an .npz archive ({advice})")
    return arr


def _load_poses(args, model):
    from torchhand.hand import motions

    if args.poses:
        import torch

        from torchhand.layout import JOINTS

        arr = _read_poses(args.poses)
        try:
            poses = motions.from_array(model, arr)
        except TorchhandError as e:
            raise CliError(f"{args.poses}: {e}") from None
        given = torch.as_tensor(arr, dtype=torch.float64)[:, JOINTS]
        moved = (poses.detach().cpu().double()[:, JOINTS] - given).abs() > 1e-6
        if bool(moved.any()):
            _warn(
                args,
                f"{args.poses}: {int(moved.any(1).sum())} of {poses.shape[0]} frames have joint angles outside the "
                f"hand's limits ({int(moved.sum())} values): clamped onto the limits",
            )
        return poses
    if args.motion == "wave":
        return motions.wave(model, args.frames)
    if args.motion == "random":
        return motions.random_motion(model, args.frames, seed=args.seed)
    if args.motion == "fist-closing":
        return motions.fist_closing(model, args.frames, max(2, round(2 * args.frames / 3)))
    return motions.static(model, args.motion, args.frames)


def _simulation_config(args: argparse.Namespace):
    from torchhand.observe.simulate import SimulationConfig

    if not args.poses:
        least = 5 if args.motion == "wave" else 1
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
        raise CliError(_flag_message(str(e))) from None


def _flag_message(message: str) -> str:
    """A config error ``"name: ..."`` as the command-line flag ``"--name: ..."``."""
    name, sep, rest = message.partition(":")
    return f"--{name.replace('_', '-')}:{rest}" if sep and name.isidentifier() else message


def _run_simulate(args: argparse.Namespace) -> int:
    from torchhand.data.sequence import write_sequence
    from torchhand.pipeline import HandSpec, simulate_sequence

    device = check_device(args.device)
    cfg = _simulation_config(args)
    check_output(args.out, [args.poses, args.rig, args.hand], what="--out")
    spec = HandSpec.load(args.hand, side=args.side)
    model = spec.model().to(device)
    poses = _load_poses(args, model)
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


# ---------------------------------------------------------------------------------------------- carve
def _add_carve(p: argparse.ArgumentParser) -> None:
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


def _check_voxel_size(value: float) -> None:
    from torchhand.observe.simulate import check_voxel_size

    check_voxel_size(value, "--voxel-size")


def _run_carve(args: argparse.Namespace) -> int:
    from torchhand.data.sequence import foreign_objects, read_sequence, write_sequence
    from torchhand.pipeline import with_carved_voxels

    device = check_device(args.device)
    _check_voxel_size(args.voxel_size)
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


# ---------------------------------------------------------------------------------------------- track
def _add_track(p: argparse.ArgumentParser) -> None:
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
    _add_hand_choice(p)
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
    _add_fit_flags(p)


def _tracking_inputs(args: argparse.Namespace, device, outliers: bool = True) -> tuple:
    """``track`` and ``calibrate``: the sequence file loaded with the hand asked for (``--hand``, ``--side``), its
    tracker inputs and the fit flags' settings: ``item, model, points, mask, cfg, start`` (``start``: the
    ``track`` keywords)."""
    from torchhand.pipeline import HandSpec, load_for_tracking, stack_inputs

    check_output(args.out, [args.sequence, args.hand], what="--out")
    asked = HandSpec.load(args.hand, side=args.side or "right") if args.hand else None
    item = load_for_tracking(
        args.sequence, args.init, args.voxel_size, device, hand=asked, side=args.side, override_hand=args.override_hand
    )
    model = item.hand.model().to(device)
    points, mask, start = stack_inputs([item], item.init, model.device, model.dtype)
    cfg, fit_kw = _fit_settings(args, item, model, outliers)
    start.update(fit_kw)
    return item, model, points, mask, cfg, start


def _fit_settings(args: argparse.Namespace, item, model, outliers: bool = True) -> tuple:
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


def _add_fit_flags(p: argparse.ArgumentParser) -> None:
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


def _add_hand_choice(p: argparse.ArgumentParser) -> None:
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


def _run_track(args: argparse.Namespace) -> int:
    import time

    from torchhand.data.result import write_result
    from torchhand.estimate import track
    from torchhand.eval.metrics import mean_keypoint_error

    device = check_device(args.device)
    _check_voxel_size(args.voxel_size)
    item, model, points, mask, cfg, start = _tracking_inputs(args, device, outliers=not args.no_outliers)
    t0 = time.perf_counter()
    recover = not args.no_recover
    extra = {
        "hull_aware": int(args.hull_aware),
        "low_lag": int(args.low_lag),
        "digit_restarts": int(args.digit_restarts),
    }
    if getattr(args, "calibrate", False):
        velocity = not args.no_velocity
        model, _ = _calibrated_model(model, item.hand.shape, points, mask, start, cfg, velocity, recover)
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
    _print_frame_flags(int(empty.sum()), int(res.sparse[0].sum()), T)
    lost, reinit = int((res.health[0] < 0).sum()), int(res.reinitialized[0].sum())
    if reinit:
        print(f"{reinit} of {T} frames judged lost and re-initialised")
    if lost:
        print(f"{lost} of {T} frames below health 0 (judged lost{'' if recover else ', not re-initialised'})")
    return 0


def _calibrated_model(model, shape, points, mask, start, cfg, velocity: bool, recover: bool, frames: int = 10):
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


def _print_frame_flags(empty: int, sparse: int, frames: int) -> None:
    """The lines of ``track`` and ``eval`` about frames without (or with too few) voxels, when there are any."""
    if empty:
        print(f"{empty} of {frames} frames had no voxels (left out of the keypoint error)")
    if sparse:
        print(f"{sparse} of {frames} frames had far fewer voxels than the hand predicts (sparse, not fitted)")


# ---------------------------------------------------------------------------------------------- calibrate
def _add_calibrate(p: argparse.ArgumentParser) -> None:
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
    _add_hand_choice(p)
    p.add_argument("--device", default="cpu")
    p.add_argument("--voxel-size", type=float, default=0.003, help="for carving when the file has no /points")
    _add_fit_flags(p)


def _run_calibrate(args: argparse.Namespace) -> int:
    import time

    device = check_device(args.device)
    _check_voxel_size(args.voxel_size)
    if args.frames < 1:
        raise TorchhandError(f"--frames: expected a number >= 1, got {args.frames}")
    item, model, points, mask, cfg, start = _tracking_inputs(args, device)
    t0 = time.perf_counter()
    _, shape = _calibrated_model(model, item.hand.shape, points, mask, start, cfg, True, True, args.frames)
    shape.save(args.out)
    print(f"wrote {args.out} in {time.perf_counter() - t0:.1f} s")
    return 0


# ---------------------------------------------------------------------------------------------- eval
def _add_eval(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="SEQ.h5|DIR", help="sequence files, or folders of *.h5 files")
    p.add_argument("--out", required=True, metavar="REPORT_DIR", help="report folder (report.json, CSV, plots)")
    p.add_argument("--method", choices=["exact", "paper"], default="exact")
    p.add_argument(
        "--init",
        choices=["pose", "keypoints", "auto"],
        default="pose",
        help="frame 0 from the true pose or keypoints, or auto (multi-start, no ground truth used)",
    )
    p.add_argument("--no-recover", action="store_true", help="do not re-initialise frames judged lost")
    p.add_argument("--device", default="cpu", help="cpu or cuda; under torchrun with CUDA: cuda:LOCAL_RANK")
    p.add_argument("--no-outliers", action="store_true", help="no uniform outlier component")
    p.add_argument(
        "--no-velocity",
        action="store_true",
        help="start each frame from the previous pose, not a constant-velocity one",
    )
    p.add_argument("--dtype", choices=["float64", "float32"], default="float64",
                   help="float64 (default) makes results independent of batching; float32 is faster")  # fmt: skip
    p.add_argument("--batch-size", type=int, default=32, help="sequences tracked together (0: all)")
    p.add_argument("--voxel-size", type=float, default=0.003, help="for carving files without /points")
    _add_hand_choice(p)
    _add_fit_flags(p)
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the stored results (REPORT_DIR/results) of sequences whose file and settings are unchanged",
    )


def _run_eval(args: argparse.Namespace) -> int:
    from torchhand.eval.evaluate import EvalConfig, evaluate

    if args.batch_size < 0:
        raise CliError(f"--batch-size must be >= 0, got {args.batch_size}")
    _check_voxel_size(args.voxel_size)
    cfg = EvalConfig(
        inputs=list(args.inputs), out=args.out, method=args.method, outliers=not args.no_outliers, init=args.init,
        recover=not args.no_recover, velocity=not args.no_velocity, device=args.device, dtype=args.dtype,
        batch_size=args.batch_size,
        voxel_size=args.voxel_size, hand=args.hand, side=args.side, override_hand=args.override_hand,
        plots=not args.no_plots, resume=args.resume, hull_aware=args.hull_aware, low_lag=args.low_lag,
        digit_restarts=args.digit_restarts,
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
    _print_frame_flags(m["empty_frames"], m["sparse_frames"], m["frames"])
    for s in report["sequences"]:
        if s["status"] == "failed":
            print(f"failed {s['path']}: {s['reason']}")
    for skipped in report["skipped"]:  # each file and why (the reason without the path it often repeats)
        print(f"skipped {skipped['path']}: {skipped['reason'].replace(skipped['path'] + ': ', '', 1)}")
    if not m["scored_frames"]:  # the report says what happened; nothing was measured
        print("torchhand eval: error: no sequence had a frame with voxels to score", file=sys.stderr)
        return 1
    return 0


# ---------------------------------------------------------------------------------------------- demo
def _add_demo(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo_out", help="folder for results.json and the figures")
    p.add_argument("--device", default="cpu")
    p.add_argument("--frames", type=int, default=50, help="frames of the wave to use (5 to 50)")
    p.add_argument("--voxel-size", type=float, default=0.003)
    p.add_argument("--cameras", type=int, default=8)
    p.add_argument("--view", action="store_true", help="also record OUT/demo.rrd for rerun (extra torchhand[view])")


def _run_demo(args: argparse.Namespace) -> int:
    from torchhand.demo import DemoConfig, run_demo

    if not 5 <= args.frames <= 50:
        raise CliError(f"--frames must be between 5 and 50, got {args.frames}")
    if args.cameras < 2:
        raise CliError(f"--cameras must be >= 2, got {args.cameras}")
    _check_voxel_size(args.voxel_size)
    run_demo(DemoConfig(args.out, args.device, args.frames, args.voxel_size, args.cameras, view=args.view))
    return 0


# ---------------------------------------------------------------------------------------------- view
def _add_view(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequence", metavar="SEQ.h5", help="a sequence file (voxels, cameras, silhouettes, ground truth)")
    p.add_argument("results", nargs="*", metavar="RESULT.h5", help="result files of it (shown side by side)")
    p.add_argument("--save", metavar="OUT.rrd", help="write a recording for a viewer elsewhere (default: spawn one)")
    p.add_argument("--frames", metavar="A:B", help="a frame range, Python slice syntax (default all)")
    p.add_argument("--sigma", type=float, default=2.0, help="ellipsoid size in standard deviations")
    p.add_argument("--no-silhouettes", action="store_true", help="leave the silhouette images out")


def _run_view(args: argparse.Namespace) -> int:
    from torchhand.view import ViewConfig, view

    if not args.sigma > 0:
        raise CliError(f"--sigma must be > 0, got {args.sigma}")
    cfg = ViewConfig(args.sequence, list(args.results), args.save, args.frames, args.sigma, not args.no_silhouettes)
    info = view(cfg)
    where = f"wrote {info['save']}" if info["save"] else "sent to the viewer"
    names = ", ".join(info["results"]) or "no results"
    print(f"{where}: {info['frames']} frames, {info['cameras']} cameras, results: {names}")
    return 0


# ---------------------------------------------------------------------------------------------- generate
def _add_generate(p: argparse.ArgumentParser) -> None:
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


def _run_generate(args: argparse.Namespace) -> int:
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


# ---------------------------------------------------------------------------------------------- bench
def _add_bench(p: argparse.ArgumentParser) -> None:
    # the names of torchhand.bench.runner.SUITES, written out so that --help imports no benchmark code
    p.add_argument(
        "--suite",
        metavar="NAMES",
        help="comma-separated suites among model, observe, ecm, accuracy, baseline, startup, prior, labels, init, "
        "refiner, calibrate, mismatch, or 'all' (default: carving, tracking and the Adam baseline)",
    )
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--quick", action="store_true", help="tiny settings (a smoke run of a few seconds)")
    p.add_argument(
        "--json", metavar="PATH", help="write the results here (default: DIR/bench_<device>.json, with --suite "
        "DIR/bench_<suites>_<device>.json)"
    )  # fmt: skip
    p.add_argument("--out", metavar="DIR", default="out", help="folder of the JSON and the figures")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")


def _run_bench(args: argparse.Namespace) -> int:
    from torchhand.bench.runner import bench, default_json_path, parse_suites

    suites = parse_suites(args.suite)
    check_device(args.device)
    check_output(args.out, folder=True, what="--out")
    check_output(args.json or default_json_path(suites, args.device, args.out), what="--json")
    bench(suites, args.device, quick=args.quick, json_path=args.json, out_dir=args.out, threads=args.threads)
    return 0


COMMANDS = [
    ("demo", "run the paper's wave experiment on built-in data: table, figures, results.json", _add_demo, _run_demo),
    ("model", "show the hand model: parameters, limits, segments, keypoints", _add_model, _run_model),
    ("simulate", "simulate a sequence: motion, cameras, silhouettes, voxels -> SEQ.h5", _add_simulate, _run_simulate),
    ("carve", "add visual-hull voxels carved from a sequence's silhouettes", _add_carve, _run_carve),
    ("track", "track a sequence file with ECM -> RESULT.h5", _add_track, _run_track),
    (
        "calibrate",
        "estimate the hand's shape from a sequence file's voxels -> SHAPE.json",
        _add_calibrate,
        _run_calibrate,
    ),
    (
        "bench",
        "benchmark suites: model, observe, ecm, accuracy, baseline, startup, prior (tables and JSON)",
        _add_bench,
        _run_bench,
    ),
    ("eval", "track many sequence files and score them against ground truth -> REPORT_DIR", _add_eval, _run_eval),
    ("generate", "synthetic training labels in shards, resumable (torchrun too) -> DIR", _add_generate, _run_generate),
    (
        "view",
        "show a sequence and its results in 3D with rerun (extra torchhand[view]) or save OUT.rrd",
        _add_view,
        _run_view,
    ),
]


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line, like the commands' errors (``--help`` has the rest)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="torchhand",
        description="Hand pose estimation from voxel data by Expectation-Constrained-Maximization.",
    )
    parser.add_argument("--version", action="version", version=f"torchhand {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text, add, run in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        add(p)
        p.set_defaults(_run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    previous = _sigterm_like_ctrl_c()
    try:
        return int(_run_showing_warnings(args) or 0)
    except (TorchhandError, CliError, OSError) as e:
        print(f"torchhand {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM as atomic.Interrupted: temporary files are removed
        signum = int(getattr(e, "signum", signal.SIGINT))
        word = "terminated" if signum == signal.SIGTERM else "interrupted"
        print(f"torchhand {args.command}: {word}", file=sys.stderr)
        return 128 + signum  # 130 for SIGINT, 143 for SIGTERM, as the shell reports a process killed by them
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _sigterm_like_ctrl_c():
    """Handle SIGTERM like Ctrl-C while a command runs (an exception, so that writes clean up); returns the
    previous handler (None when not in the main thread, where handlers cannot be set)."""
    from torchhand.atomic import raise_interrupted

    try:
        return signal.signal(signal.SIGTERM, raise_interrupted)
    except ValueError:
        return None


def _warn(args: argparse.Namespace, message: str) -> None:
    """A warning of the command: one line on stderr, the run goes on."""
    print(f"torchhand {args.command}: warning: {message}", file=sys.stderr)


def _run_showing_warnings(args: argparse.Namespace) -> int:
    """Run the command; the package's warnings (:class:`~torchhand.errors.TorchhandWarning`: clamped input, a hand
    outside an image, a file without a hand) become one line each on stderr, other warnings show as usual."""
    import warnings

    from torchhand.errors import TorchhandWarning

    with warnings.catch_warnings():
        warnings.simplefilter("always", TorchhandWarning)
        show = warnings.showwarning

        def one_line(message, category, filename, lineno, file=None, line=None):
            if issubclass(category, TorchhandWarning):
                _warn(args, str(message))
            else:
                show(message, category, filename, lineno, file, line)

        warnings.showwarning = one_line
        return args._run(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
