"""Sequence files in and out of the tensor stages: the one path from a file to the tracker's inputs.

``torchhand track``, ``torchhand eval`` and ``torchhand carve`` share it:

- :func:`load_for_tracking` reads a sequence file, checks it holds what the task needs (the ground truth of the
  start, the keypoints for scoring), and carves its silhouettes into voxels when it has no ``/points``;
- :func:`stack_inputs` pads one or more loaded sequences into the tracker's ``points (S, T, N, 3)``,
  ``mask (S, T, N)`` and the frame-0 start (``init_pose (S, 27)`` or ``init_keypoints (S, 21, 3)``);
- :func:`carve_sequence` is the carving (:func:`torchhand.observe.simulate.visual_hull` of the file's
  silhouettes and cameras), :func:`with_carved_voxels` the sequence with those voxels in place of its own;
- :func:`simulate_sequence` builds a whole sequence file's content from simulated observations.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Literal

import torch

from torchhand.data.sequence import SequenceData, read_sequence
from torchhand.errors import ObservationError, TorchhandError
from torchhand.hand.model import HandModel
from torchhand.observe.cameras import Cameras
from torchhand.observe.simulate import SimulationConfig, simulate_observations, visual_hull
from torchhand.observe.voxels import pad_stack

__all__ = [
    "UnusableSequenceError",
    "TrackInput",
    "load_for_tracking",
    "stack_inputs",
    "carve_sequence",
    "with_carved_voxels",
    "simulate_sequence",
]

Init = Literal["pose", "keypoints"]


class UnusableSequenceError(TorchhandError):
    """A readable sequence file that cannot serve the task: it lacks the ground truth the task needs, or has
    neither voxels nor silhouettes to carve, or its carving failed.

    Attributes:
        path: the file. reason: what is wrong, without the path (``str(error)`` is ``"PATH: REASON"``).
    """

    def __init__(self, path: str, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason


@dataclass
class TrackInput:
    """One sequence file ready to track.

    Attributes:
        path: the file. sequence: its content (CPU tensors). points: ``(T, N, 3)`` voxel centres and
        mask: ``(T, N)`` bool, the file's or, when ``carved``, carved from its silhouettes (CPU, float32).
    """

    path: str
    sequence: SequenceData
    points: torch.Tensor
    mask: torch.Tensor
    carved: bool

    @property
    def num_frames(self) -> int:
        """T."""
        return int(self.points.shape[0])


def carve_sequence(
    seq: SequenceData, voxel_size: float = 0.003, min_cameras: int | None = None, dilate: int = 1, device="cpu"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Visual-hull voxels ``points (T, N, 3)`` float32 and ``mask (T, N)`` (on the CPU) of a sequence's
    silhouettes and cameras, carved on ``device`` (see :func:`torchhand.observe.simulate.visual_hull`).

    Raises:
        ObservationError: the sequence has no silhouettes or no cameras, or carving finds nothing.
    """
    cameras = seq.cameras
    if seq.silhouettes is None or cameras is None:
        raise ObservationError("the sequence has no silhouettes to carve")
    cameras = cameras.to(device=device)
    points, mask, _ = visual_hull(seq.silhouettes.to(device), cameras, voxel_size, min_cameras, dilate)
    return points.float().cpu(), mask.cpu()


def with_carved_voxels(
    seq: SequenceData, voxel_size: float = 0.003, min_cameras: int | None = None, dilate: int = 1, device="cpu"
) -> SequenceData:
    """``seq`` with the voxels :func:`carve_sequence` gives in place of its own (and no ``labels``)."""
    points, mask = carve_sequence(seq, voxel_size, min_cameras, dilate, device)
    return dataclasses.replace(seq, points=points, mask=mask, voxel_size=voxel_size, labels=None)


def load_for_tracking(
    path: str | os.PathLike,
    init: Init = "pose",
    voxel_size: float = 0.003,
    device="cpu",
    for_metrics: bool = False,
) -> TrackInput:
    """Read a sequence file and make it ready to track; carves it (on ``device``) when it has no ``/points``.

    Args:
        init: what frame 0 starts from: the true ``"pose"`` or the true ``"keypoints"`` (fitted).
        voxel_size: of the carving (m). for_metrics: the file must also hold ``/keypoints``, to score against.

    Raises:
        FileNotFoundError, FileFormatError: the file is missing or not a valid sequence file.
        UnusableSequenceError: the file lacks the ground truth asked for, or voxels and silhouettes to carve, or
            its carving fails.
    """
    where = os.fspath(path)
    seq = read_sequence(path)
    if for_metrics and seq.keypoints is None:
        raise UnusableSequenceError(where, "no /keypoints ground truth for the metrics")
    if init == "pose" and seq.pose is None:
        raise UnusableSequenceError(where, "no /pose ground truth for init 'pose' (try init 'keypoints')")
    if init == "keypoints" and seq.keypoints is None:
        raise UnusableSequenceError(where, "no /keypoints ground truth for init 'keypoints'")
    if seq.points is not None:
        return TrackInput(where, seq, seq.points, seq.mask.bool(), carved=False)
    if seq.silhouettes is None or seq.cameras_K.shape[0] == 0:
        raise UnusableSequenceError(where, "no /points and no silhouettes to carve")
    try:
        points, mask = carve_sequence(seq, voxel_size, None, 1, device)
    except TorchhandError as e:
        raise UnusableSequenceError(where, f"carving failed: {type(e).__name__}: {e}") from e
    return TrackInput(where, seq, points, mask.bool(), carved=True)


def stack_inputs(
    items: list[TrackInput], init: Init, device, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """The tracker's inputs for several loaded sequences, on ``device`` in ``dtype``.

    Returns:
        ``points (S, T, N, 3)`` and ``mask (S, T, N)`` (the longest sequence, the largest voxel set, N >= 1;
        padding masked out: shorter sequences end in empty frames), and the keyword arguments of
        :func:`torchhand.estimate.track` for frame 0's start: ``{"init_pose": (S, 27)}`` or
        ``{"init_keypoints": (S, 21, 3)}`` from each sequence's ground truth.
    """
    points = pad_stack([it.points.to(dtype) for it in items], 0.0, ragged=2, min_size=(0, 1)).to(device)
    mask = pad_stack([it.mask for it in items], False, ragged=2, min_size=(0, 1)).to(device)
    if init == "pose":
        start = {"init_pose": torch.stack([it.sequence.pose[0] for it in items]).to(device, dtype)}
    else:
        start = {"init_keypoints": torch.stack([it.sequence.keypoints[0] for it in items]).to(device, dtype)}
    return points, mask, start


def simulate_sequence(
    model: HandModel,
    poses: torch.Tensor,
    config: SimulationConfig | None = None,
    cameras: Cameras | None = None,
    render_silhouettes: bool = True,
) -> SequenceData:
    """A complete sequence (see :mod:`torchhand.data.sequence`): cameras, silhouettes, voxels, ground truth, on
    the CPU in the file's dtypes; the observations of :func:`torchhand.observe.simulate.simulate_observations`.
    """
    config = config or SimulationConfig()
    obs = simulate_observations(model, poses, config, cameras, render_silhouettes)
    return SequenceData(
        cameras_K=obs.cameras.K.float().cpu(),
        cameras_T_cam_world=obs.cameras.T_cam_world.float().cpu(),
        image_size=torch.tensor(obs.cameras.image_size),
        silhouettes=None if obs.silhouettes is None else obs.silhouettes.to(torch.uint8).cpu(),
        points=None if obs.points is None else obs.points.float().cpu(),
        mask=None if obs.mask is None else obs.mask.cpu(),
        voxel_size=config.voxel_size if obs.points is not None else None,
        labels=None if obs.labels is None else obs.labels.cpu(),
        pose=poses.float().cpu(),
        keypoints=model.keypoints(poses).float().cpu(),
        param_names=list(model.param_names),
        meta={"hand": model.description.name, "side": model.side, "voxels": config.voxels},
    )
