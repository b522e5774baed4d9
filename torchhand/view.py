"""``torchhand view``: a sequence and its tracking results as a rerun recording (extra ``torchhand[view]``).

Per frame (on the ``frame`` timeline, at the sequence's own frame indices): the voxels, coloured by segment label
when the file has labels (``world/input/voxels``) and otherwise, for each result, by the responsibilities of its
estimated Gaussians (``world/NAME/voxels``); each result's segment Gaussians as ellipsoids, its skeleton, the
true skeleton (``world/truth/skeleton``), the per-frame keypoint error, log-likelihood and fit quality as time
series (``metrics/keypoint_error_mm/NAME``, ``metrics/loglik/NAME``, ``metrics/quality/NAME``; result files without
a recorded quality have none), the lost frames as a series that is 1 where the fit is lost and 0 elsewhere
(``metrics/lost/NAME``), and the cameras as frustums
(``world/cameras/camC``) with their silhouettes (``world/cameras/camC/image``). A blueprint puts the results'
3D views side by side above the time series, the rig and the silhouettes.

The recording is written to an ``.rrd`` file (atomically: a temporary file renamed into place when complete) for
a viewer elsewhere (``rerun OUT.rrd``, or the web viewer), or streamed to a spawned viewer when there is a display.
rerun is imported only when a recording is made: ``import torchhand`` and ``torchhand --help`` never import it.

The logging itself is :func:`torchhand.viz.log_frame` / :func:`torchhand.viz.log_result`.
"""

from __future__ import annotations

import os
import re
import sys
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from torchhand.errors import TorchhandError, check_output

__all__ = ["ViewConfig", "parse_frames", "log_cameras", "make_blueprint", "record", "view"]


@dataclass
class ViewConfig:
    """Settings of :func:`view`: the sequence file, result files of it, an ``.rrd`` to write (None: spawn a
    viewer), a frame range ``"A:B"`` (Python slice syntax, default all), the ellipsoids' size in standard
    deviations, and whether to log the silhouette images."""

    sequence: str
    results: Sequence[str] = field(default_factory=list)
    save: str | None = None
    frames: str | None = None
    sigma: float = 2.0
    silhouettes: bool = True


def parse_frames(text: str | None, num_frames: int) -> list[int]:
    """The frame indices of a range ``"A:B"`` (or ``"A:B:S"``, ``"A:"``, ``":B"``, ``"K"``) in a sequence of
    ``num_frames`` frames, Python slice semantics (negative counts from the end); :class:`TorchhandError` when it
    is not a range or selects no frame."""
    if text is None:
        return list(range(num_frames))
    parts = text.split(":")
    try:
        nums = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise TorchhandError(f"--frames: expected a range A:B of frame indices, got {text!r}") from None
    if len(nums) == 1 and nums[0] is not None:
        k = nums[0] + num_frames if nums[0] < 0 else nums[0]
        frames = [k] if 0 <= k < num_frames else []
    elif 2 <= len(nums) <= 3:
        if len(nums) == 3 and nums[2] is not None and nums[2] <= 0:
            raise TorchhandError(f"--frames: expected a positive step, got {text!r}")
        frames = list(range(num_frames))[slice(*nums)]
    else:
        raise TorchhandError(f"--frames: expected a range A:B of frame indices, got {text!r}")
    if not frames:
        raise TorchhandError(f"--frames: {text!r} selects no frame of the {num_frames} in the sequence")
    return frames


def log_cameras(cameras, silhouettes=None, frames: Sequence[int] | None = None, recording=None) -> None:
    """Log a rig as frustums (static) at ``world/cameras/camC`` and, per frame, its silhouettes as images.

    Args:
        cameras: a :class:`~torchhand.observe.cameras.Cameras` rig of ``C`` cameras.
        silhouettes: ``(T, C, H, W)`` in {0, 1} (optional); frame ``i`` is logged at ``frames[i]`` (default ``i``).
    """
    from torchhand.viz import import_rerun

    rr = import_rerun()
    K = cameras.K.detach().double().cpu().numpy()
    T_cw = cameras.T_cam_world.detach().double().cpu().numpy()
    h, w = cameras.image_size
    for c in range(len(K)):
        base = f"world/cameras/cam{c}"
        rr.log(
            base,
            rr.Transform3D(
                translation=T_cw[c, :3, 3], mat3x3=T_cw[c, :3, :3], relation=rr.TransformRelation.ChildFromParent
            ),
            static=True,
            recording=recording,
        )
        rr.log(
            f"{base}/image",
            rr.Pinhole(
                image_from_camera=K[c], resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.08
            ),
            static=True,
            recording=recording,
        )
    if silhouettes is None:
        return
    sil = silhouettes.detach().cpu().numpy() if hasattr(silhouettes, "detach") else np.asarray(silhouettes)
    frames = list(range(len(sil))) if frames is None else list(frames)
    if sil.ndim != 4 or sil.shape[1] != len(K) or len(frames) != len(sil):
        raise TorchhandError(f"silhouettes: expected ({len(frames)}, {len(K)}, {h}, {w}), got {tuple(sil.shape)}")
    for i, t in enumerate(frames):
        rr.set_time("frame", sequence=int(t), recording=recording)
        for c in range(len(K)):
            rr.log(f"world/cameras/cam{c}/image", rr.Image((sil[i, c] > 0).astype(np.uint8) * 255),
                   recording=recording)  # fmt: skip


def make_blueprint(names: Sequence[str], num_cameras: int = 0):
    """The layout: one 3D view per result ``names`` side by side (each with the input voxels, the truth and that
    result), under them the keypoint error, log-likelihood and fit quality (with the lost frames) over time and the
    rig, then the silhouettes."""
    import rerun.blueprint as rrb

    shared = ["/world/input/**", "/world/truth/**"]
    views = [rrb.Spatial3DView(origin="/world", contents=[*shared, f"/world/{n}/**"], name=n) for n in names]
    if not views:
        views = [rrb.Spatial3DView(origin="/world", contents=shared, name="input")]
    lower = [
        rrb.TimeSeriesView(origin="/metrics/keypoint_error_mm", name="keypoint error (mm)"),
        rrb.TimeSeriesView(origin="/metrics/loglik", name="log-likelihood"),
        rrb.TimeSeriesView(
            origin="/metrics", contents=["/metrics/quality/**", "/metrics/lost/**"], name="fit quality (lost: 1)"
        ),
    ]
    if num_cameras:
        lower.append(rrb.Spatial3DView(origin="/world", contents=[*shared, "/world/cameras/**"], name="rig"))
        cams = [rrb.Spatial2DView(origin=f"/world/cameras/cam{c}/image", name=f"cam{c}") for c in range(num_cameras)]
        body = rrb.Vertical(rrb.Horizontal(*views), rrb.Horizontal(*lower), rrb.Grid(*cams), row_shares=[3, 2, 1])
    else:
        body = rrb.Vertical(rrb.Horizontal(*views), rrb.Horizontal(*lower), row_shares=[3, 2])
    return rrb.Blueprint(body, collapse_panels=True)


def record(log: Callable[[object], None], save: str | os.PathLike | None, blueprint=None, spawn: bool = True):
    """Run ``log(recording)`` on a new recording stream, written to ``save`` (an ``.rrd``, atomically) or
    streamed to a spawned viewer (``save`` None; needs a display); returns ``save``."""
    from torchhand.atomic import atomic_path
    from torchhand.viz import import_rerun

    rr = import_rerun()
    rec = rr.RecordingStream("torchhand", recording_id=str(uuid.uuid4()))
    if save is None:
        if not spawn:
            raise TorchhandError("nothing to do: no --save file and no viewer to spawn")
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise TorchhandError("no display to open a viewer on: write a recording with --save OUT.rrd instead")
        rec.spawn(default_blueprint=blueprint)
        log(rec)
        rec.flush()
        return None
    with atomic_path(save) as tmp:
        rec.save(tmp, default_blueprint=blueprint)
        log(rec)
        rec.flush()
        rec.disconnect()  # closes the file sink: the footer is written before the rename
    return save


def _entity_name(text: str, taken: set[str]) -> str:
    name = re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_") or "result"
    base, k = name, 2
    while name in taken or name in ("input", "truth", "cameras"):
        name, k = f"{base}_{k}", k + 1
    taken.add(name)
    return name


def view(config: ViewConfig) -> dict:
    """Make the recording of :class:`ViewConfig`; returns ``{"frames", "results" (entity names), "cameras",
    "save"}``.

    Inputs are checked before any output (unreadable files raise :class:`~torchhand.errors.FileFormatError`,
    a result whose frame count differs from the sequence's :class:`TorchhandError`); the ``--save`` path is checked
    like every command's output (:class:`~torchhand.errors.OutputError`). Raises
    :class:`~torchhand.viz.ViewUnavailable` when rerun is not installed.
    """
    from torchhand.data.pipeline import HandSpec
    from torchhand.data.result import read_result
    from torchhand.data.sequence import read_sequence
    from torchhand.viz import import_rerun, log_frame, log_result, log_segment_annotations

    import_rerun()
    if config.save is not None:
        check_output(config.save, [config.sequence, *config.results], what="--save")
    seq = read_sequence(config.sequence)
    T = seq.num_frames
    frames = parse_frames(config.frames, T)
    results, taken = [], set()
    for path in config.results:
        res = read_result(path)
        if res["pose"].shape[0] != T:
            raise TorchhandError(f"{path}: {res['pose'].shape[0]} frames, but {config.sequence} has {T}")
        spec = HandSpec.from_attrs(res["attrs"], os.fspath(path)) or HandSpec.from_attrs(seq.meta, config.sequence)
        if spec is None:
            spec = HandSpec.load(None, side=str(res["attrs"].get("side", "right")))
        label = str(res["attrs"].get("method", Path(path).stem))
        if _entity_name(label, set(taken)) != label:  # two results of one method: named by their files
            label = Path(path).stem
        results.append((_entity_name(label, taken), res, spec.model()))
    cams = seq.cameras
    labelled = seq.labels is not None and seq.points is not None

    def log(rec) -> None:
        log_segment_annotations(rec)
        if cams is not None:
            log_cameras(cams, seq.silhouettes[frames] if config.silhouettes and seq.silhouettes is not None else None,
                        frames, recording=rec)  # fmt: skip
        for t in frames:
            log_frame(
                t,
                seq.points[t] if seq.points is not None and (labelled or not results) else None,
                seq.mask[t] if seq.mask is not None and (labelled or not results) else None,
                labels=seq.labels[t] if labelled else None,
                true_keypoints=seq.keypoints[t] if seq.keypoints is not None else None,
                name="input", recording=rec,
            )  # fmt: skip
        for name, res, model in results:
            with_voxels = seq.points is not None and not labelled
            log_result(
                res, model,
                seq.points if with_voxels else None, seq.mask if with_voxels else None,
                true_keypoints=seq.keypoints, frames=frames, name=name, truth=False, sigma=config.sigma,
                recording=rec,
            )  # fmt: skip

    blueprint = make_blueprint([n for n, _, _ in results], 0 if cams is None else cams.num_cameras)
    saved = record(log, config.save, blueprint)
    return {
        "frames": len(frames),
        "results": [n for n, _, _ in results],
        "cameras": 0 if cams is None else cams.num_cameras,
        "save": None if saved is None else os.fspath(saved),
    }
