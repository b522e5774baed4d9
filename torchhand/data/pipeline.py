"""Sequence files in and out of the tensor stages: the one path from a file to the tracker's inputs.

``torchhand track``, ``torchhand eval`` and ``torchhand carve`` share it:

- :func:`load_for_tracking` reads a sequence file, checks it holds what the task needs (the ground truth of the
  start, the keypoints for scoring), and carves its silhouettes into voxels when it has no ``/points``;
- :func:`stack_inputs` pads one or more loaded sequences into the tracker's ``points (S, T, N, 3)``,
  ``mask (S, T, N)`` and the frame-0 start (``init_pose (S, 27)`` or ``init_keypoints (S, 21, 3)``), and
  :func:`stack_camera_centers` their cameras' centres ``(S, C, 3)`` for hull-aware tracking;
- :func:`carve_sequence` is the carving (:func:`torchhand.observe.simulate.visual_hull` of the file's
  silhouettes and cameras), :func:`with_carved_voxels` the sequence with those voxels in place of its own;
- :func:`simulate_sequence` builds a whole sequence file's content from simulated observations;
- :class:`HandSpec` is a hand as files store it (a :class:`~torchhand.hand.shape.HandShape` and a side, or a
  URDF text), and :func:`hand_for_file` decides which hand tracks a file: the one it records, unless the caller
  overrides it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch

from torchhand.data.sequence import SequenceData, read_sequence
from torchhand.errors import (
    FileFormatError,
    ModelError,
    ObservationError,
    ShapeError,
    TorchhandError,
    TorchhandWarning,
)
from torchhand.hand.model import HandModel
from torchhand.hand.shape import HandShape
from torchhand.observe.cameras import Cameras
from torchhand.observe.grid import check_voxel_size
from torchhand.observe.simulate import SimulationConfig, simulate_observations, visual_hull
from torchhand.observe.voxels import pad_stack

__all__ = [
    "UnusableSequenceError",
    "HandMismatchError",
    "HandSpec",
    "hand_for_file",
    "TrackInput",
    "default_init",
    "load_for_tracking",
    "stack_inputs",
    "stack_camera_centers",
    "carve_sequence",
    "with_carved_voxels",
    "simulate_sequence",
]

Init = Literal["pose", "keypoints", "auto"]


def default_init(seq: SequenceData) -> str:
    """The start a sequence allows by default: ``"pose"`` when it holds ``/pose``, else ``"keypoints"`` when it
    holds ``/keypoints``, else ``"auto"`` (:func:`torchhand.estimate.initialization.initialize`, no ground truth)."""
    if seq.pose is not None:
        return "pose"
    return "keypoints" if seq.keypoints is not None else "auto"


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


class HandMismatchError(ModelError):
    """A hand asked for (``--hand``, ``--side``) that contradicts the hand a file records."""


_ROBOT = re.compile(r'<robot\s+name="([^"]*)"')


@dataclass(frozen=True)
class HandSpec:
    """A hand as files record it: a :class:`~torchhand.hand.shape.HandShape` and a side, or a URDF's text.

    ``HandSpec()`` is the default right hand. Two specs are the same hand when their URDFs agree apart from the
    robot's name (:meth:`same_hand`): the dimensions decide, never the name.

    Attributes:
        shape: the dimensions (None for a hand given as a URDF). side: ``"right"`` or ``"left"`` (for a URDF:
        what its robot name says, as :class:`~torchhand.hand.model.HandModel` reads it). urdf_text: the URDF
        (None for a shape).
    """

    shape: HandShape | None = None
    side: str = "right"
    urdf_text: str | None = None

    def __post_init__(self) -> None:
        if self.side not in ("right", "left"):
            raise ModelError(f"side: expected 'right' or 'left', got {self.side!r}")
        if self.shape is not None and self.urdf_text is not None:
            raise ModelError("HandSpec: expected a shape or a URDF text, got both")
        if self.shape is None and self.urdf_text is None:
            object.__setattr__(self, "shape", HandShape())

    @classmethod
    def from_urdf(cls, text: str) -> HandSpec:
        """The hand of a URDF text (checked by building its model; :class:`ModelError` when unusable)."""
        return cls(None, HandModel(text).side, text)

    @classmethod
    def load(cls, path: str | os.PathLike | None, side: str = "right") -> HandSpec:
        """A hand file as :meth:`HandModel.load <torchhand.hand.model.HandModel.load>` reads it: ``None`` is the
        default hand, a ``.json`` a shape (of side ``side``), anything else a URDF (whose side is its own)."""
        if path is None:
            return cls(HandShape(), side)
        if os.fspath(path).endswith(".json"):
            return cls(HandShape.load(path), side)
        try:
            text = Path(path).read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise ModelError(f"URDF file {os.fspath(path)!r} cannot be read: {e}") from e
        return cls.from_urdf(text)

    @classmethod
    def of_model(cls, model: HandModel) -> HandSpec:
        """The spec of a built model: the default shape when it is the default hand, else its URDF."""
        default = cls(HandShape(), model.side)
        return default if default.same_urdf(model.urdf) else cls(None, model.side, model.urdf)

    @property
    def urdf(self) -> str:
        """The URDF text of the hand (generated from the shape for a shape)."""
        return self.shape.to_urdf(self.side) if self.shape is not None else self.urdf_text

    @property
    def name(self) -> str:
        """The robot name of the URDF, e.g. ``"torchhand_right_default_x0.85"``."""
        found = _ROBOT.search(self.urdf)
        return found.group(1) if found else "unnamed"

    def same_urdf(self, urdf: str) -> bool:
        """Whether ``urdf`` is this hand's URDF apart from the robot's name."""
        return _ROBOT.sub("<robot", urdf) == _ROBOT.sub("<robot", self.urdf)

    def same_hand(self, other: HandSpec) -> bool:
        """Whether ``other`` is the same hand: the same dimensions and side (names aside)."""
        return self.same_urdf(other.urdf)

    def with_side(self, side: str) -> HandSpec:
        """The same shape on ``side``; a URDF keeps its own side."""
        return dataclasses.replace(self, side=side) if self.shape is not None else self

    def model(self, dtype: torch.dtype = torch.float32) -> HandModel:
        """The :class:`~torchhand.hand.model.HandModel` of this hand (CPU)."""
        return HandModel(self.urdf, side=self.side, dtype=dtype)

    def describe(self) -> str:
        """``'NAME' (SIDE)`` for messages."""
        return f"{self.name!r} ({self.side})"

    def attrs(self) -> dict[str, str]:
        """The root attributes that record this hand in a sequence or result file: ``hand`` (the name), ``side``,
        and ``hand_shape`` (the shape as JSON, :meth:`HandShape.to_dict`) or ``hand_urdf`` (the URDF text)."""
        out = {"hand": self.name, "side": self.side}
        if self.shape is not None:
            out["hand_shape"] = json.dumps(self.shape.to_dict())
        else:
            out["hand_urdf"] = self.urdf_text
        return out

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any], where: str) -> HandSpec | None:
        """The hand a file's root attributes record (:meth:`attrs`); None when they record none (files of other
        writers, and of torchhand before it stored the hand). An unusable record raises :class:`FileFormatError`
        naming the file."""
        shape_text, urdf = attrs.get("hand_shape"), attrs.get("hand_urdf")
        if shape_text is None and urdf is None:
            return None
        try:
            if shape_text is not None:
                if not isinstance(shape_text, str):
                    raise ModelError(f"expected a JSON string, got {type(shape_text).__name__}")
                return cls(HandShape.from_dict(json.loads(shape_text)), attrs.get("side", "right"))
            if not isinstance(urdf, str):
                raise ModelError(f"expected a URDF string, got {type(urdf).__name__}")
            return cls.from_urdf(urdf)
        except (ModelError, ShapeError, json.JSONDecodeError) as e:
            what = "hand_shape" if shape_text is not None else "hand_urdf"
            raise FileFormatError(f"{where}: root attribute {what!r} is not a usable hand ({e})") from None


def hand_for_file(
    attrs: dict[str, Any],
    where: str,
    hand: HandSpec | None = None,
    side: str | None = None,
    override: bool = False,
) -> tuple[HandSpec, str | None]:
    """The hand to track a file with, and a notice when the file records none; used by ``track`` and ``eval``.

    Args:
        attrs: the file's root attributes (``SequenceData.meta``). where: the file, for messages.
        hand: the hand the caller asks for (``--hand``), or None. side: the side asked for (``--side``), or None.
        override: use ``hand``/``side`` even where they contradict the file.

    The file's hand (:meth:`HandSpec.from_attrs`) is used by default; a ``hand`` or ``side`` that contradicts it
    raises :class:`HandMismatchError` unless ``override`` (then ``hand`` replaces the file's dimensions and
    ``side`` its side). A file that records no hand is tracked with ``hand`` (default: the default hand) on
    ``side`` (default: the side the file records, else right), and a notice says so when no ``hand`` was given.
    """
    if side is not None and side not in ("right", "left"):
        raise ModelError(f"side: expected 'right' or 'left', got {side!r}")
    stored = HandSpec.from_attrs(attrs, where)
    recorded = attrs.get("side") if attrs.get("side") in ("right", "left") else None
    if stored is None:
        if side is not None and recorded is not None and side != recorded and not override:
            raise HandMismatchError(
                f"{where}: the file records a {recorded} hand, the side asked for is {side} "
                "(--override-hand to use it anyway)"
            )
        chosen_side = side or recorded or "right"
        if hand is not None:
            return hand.with_side(chosen_side), None
        notice = f"{where} records no hand: tracking it with the default {chosen_side} hand"
        return HandSpec(HandShape(), chosen_side), notice
    if override:
        return (hand if hand is not None else stored).with_side(side or stored.side), None
    if side is not None and side != stored.side:
        raise HandMismatchError(
            f"{where}: the file's hand is {stored.describe()}, the side asked for is {side} "
            "(--override-hand to use it anyway)"
        )
    if hand is not None and not hand.with_side(stored.side).same_hand(stored):
        raise HandMismatchError(
            f"{where}: the file's hand is {stored.describe()}, the hand asked for is "
            f"{hand.with_side(stored.side).describe()}, of other dimensions (--override-hand to use it anyway)"
        )
    return stored, None


@dataclass
class TrackInput:
    """One sequence file ready to track.

    Attributes:
        path: the file. sequence: its content (CPU tensors). points: ``(T, N, 3)`` voxel centres and
        mask: ``(T, N)`` bool, the file's or, when ``carved``, carved from its silhouettes (CPU, float32).
        hand: the hand to track it with (:func:`hand_for_file`). init: how frame 0 starts (``"pose"``,
        ``"keypoints"`` or ``"auto"``).
    """

    path: str
    sequence: SequenceData
    points: torch.Tensor
    mask: torch.Tensor
    carved: bool
    hand: HandSpec = field(default_factory=HandSpec)
    init: str = "pose"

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
    check_voxel_size(voxel_size)
    cameras = seq.cameras
    if seq.silhouettes is None or cameras is None:
        raise ObservationError("the sequence has no silhouettes to carve")
    cameras = cameras.to(device=device)
    points, mask, _ = visual_hull(seq.silhouettes.to(device), cameras, voxel_size, min_cameras, dilate)
    return points.float().cpu(), mask.cpu()


def with_carved_voxels(
    seq: SequenceData, voxel_size: float = 0.003, min_cameras: int | None = None, dilate: int = 1, device="cpu"
) -> SequenceData:
    """``seq`` with the voxels :func:`carve_sequence` gives in place of its own, its metadata saying so
    (``meta["voxels"] = "hull"``; the voxel size is that of ``/points``) and everything else kept.

    The ``labels`` belong to the old voxels: they are kept only when the carving gives exactly the old voxels
    (the same points and mask), else dropped (a hull's voxels carry no segment).
    """
    points, mask = carve_sequence(seq, voxel_size, min_cameras, dilate, device)
    same = seq.points is not None and seq.points.shape == points.shape and torch.equal(seq.points, points)
    same = same and seq.mask is not None and torch.equal(seq.mask.bool(), mask.bool())
    meta = {**seq.meta, "voxels": "hull"}
    labels = seq.labels if same else None
    return dataclasses.replace(seq, points=points, mask=mask, voxel_size=voxel_size, labels=labels, meta=meta)


def load_for_tracking(
    path: str | os.PathLike,
    init: Init | None = "pose",
    voxel_size: float = 0.003,
    device="cpu",
    for_metrics: bool = False,
    hand: HandSpec | None = None,
    side: str | None = None,
    override_hand: bool = False,
) -> TrackInput:
    """Read a sequence file and make it ready to track; carves it (on ``device``) when it has no ``/points``.

    Args:
        init: what frame 0 starts from: the true ``"pose"``, the true ``"keypoints"`` (fitted), ``"auto"`` (no
            ground truth: :func:`torchhand.estimate.initialization.initialize`), or None: the file's
            :func:`default_init` (recorded in :attr:`TrackInput.init`).
        voxel_size: of the carving (m). for_metrics: the file must also hold ``/keypoints``, to score against.
        hand, side, override_hand: the hand asked for, see :func:`hand_for_file` (its notice for a file that
            records no hand is a :class:`~torchhand.errors.TorchhandWarning`).

    Raises:
        FileNotFoundError, FileFormatError: the file is missing or not a valid sequence file, or its
            ``param_names`` are not the hand model's (:attr:`HandModel.param_names`), or its stored hand is unusable.
        HandMismatchError: ``hand`` or ``side`` contradicts the file's hand (without ``override_hand``).
        UnusableSequenceError: the file lacks the ground truth asked for, or voxels and silhouettes to carve, or
            its carving fails.
    """
    where = os.fspath(path)
    seq = read_sequence(path)
    if seq.param_names is not None and list(seq.param_names) != list(HandModel.param_names):
        i = next((i for i, (a, b) in enumerate(zip(seq.param_names, HandModel.param_names)) if a != b), 0)
        raise FileFormatError(
            f"{where}: root attribute 'param_names' is not the hand model's pose layout (column {i}: the file has "
            f"{seq.param_names[i]!r}, the model {HandModel.param_names[i]!r})"
        )
    if init is None:
        init = default_init(seq)
    if init not in ("pose", "keypoints", "auto"):
        raise TorchhandError(f"init: expected 'pose', 'keypoints', 'auto' or None, got {init!r}")
    if for_metrics and seq.keypoints is None:
        raise UnusableSequenceError(where, "no /keypoints ground truth for the metrics")
    if init == "pose" and seq.pose is None:
        raise UnusableSequenceError(where, "no /pose ground truth for init 'pose' (try init 'keypoints')")
    if init == "keypoints" and seq.keypoints is None:
        raise UnusableSequenceError(where, "no /keypoints ground truth for init 'keypoints'")
    spec, notice = hand_for_file(seq.meta, where, hand, side, override_hand)  # before carving: a mismatch is cheap
    if seq.points is not None:
        item = TrackInput(where, seq, seq.points, seq.mask.bool(), carved=False, hand=spec, init=init)
    else:
        if seq.silhouettes is None or seq.cameras_K.shape[0] == 0:
            raise UnusableSequenceError(where, "no /points and no silhouettes to carve")
        try:
            points, mask = carve_sequence(seq, voxel_size, None, 1, device)
        except TorchhandError as e:
            raise UnusableSequenceError(where, f"carving failed: {type(e).__name__}: {e}") from e
        item = TrackInput(where, seq, points, mask.bool(), carved=True, hand=spec, init=init)
    if notice:
        warnings.warn(notice, TorchhandWarning, stacklevel=2)
    return item


def stack_inputs(
    items: list[TrackInput], init: Init, device, dtype: torch.dtype, hull_aware: bool = False
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """The tracker's inputs for several loaded sequences, on ``device`` in ``dtype``.

    Returns:
        ``points (S, T, N, 3)`` and ``mask (S, T, N)`` (the longest sequence, the largest voxel set, N >= 1;
        padding masked out: shorter sequences end in empty frames), and the keyword arguments of
        :func:`torchhand.estimate.track` for frame 0's start: ``{"init_pose": (S, 27)}`` or
        ``{"init_keypoints": (S, 21, 3)}`` from each sequence's ground truth, or ``{"init": "auto"}``; with
        ``hull_aware`` (``TrackConfig.hull_aware``) also ``"camera_centers"`` (:func:`stack_camera_centers`).

    Raises:
        ObservationError: ``hull_aware`` and a sequence has no cameras.
    """
    points = pad_stack([it.points.to(dtype) for it in items], 0.0, ragged=2, min_size=(0, 1)).to(device)
    mask = pad_stack([it.mask for it in items], False, ragged=2, min_size=(0, 1)).to(device)
    if init == "auto":
        start = {"init": "auto"}
    elif init == "pose":
        start = {"init_pose": torch.stack([it.sequence.pose[0] for it in items]).to(device, dtype)}
    else:
        start = {"init_keypoints": torch.stack([it.sequence.keypoints[0] for it in items]).to(device, dtype)}
    if hull_aware:
        start["camera_centers"] = stack_camera_centers(items, device, dtype)
    return points, mask, start


def stack_camera_centers(items: list[TrackInput], device, dtype: torch.dtype) -> torch.Tensor:
    """The centres ``(S, C, 3)`` of the cameras of loaded sequences, for hull-aware tracking
    (:func:`torchhand.estimate.track` ``camera_centers``), on ``device`` in ``dtype`` (computed in float64). A
    sequence with fewer cameras than the most repeats its first camera (a repeated camera changes no hull test).

    Raises:
        ObservationError: a sequence has no cameras.
    """
    centers = []
    for it in items:
        if it.sequence.cameras is None or it.sequence.cameras.num_cameras == 0:
            raise ObservationError(
                f"{it.path}: hull-aware tracking needs the cameras' centres, the file has no cameras"
            )
        centers.append(it.sequence.cameras.to(dtype=torch.float64).centers())
    C = max(c.shape[0] for c in centers)
    padded = [torch.cat([c, c[:1].expand(C - c.shape[0], 3)]) for c in centers]
    return torch.stack(padded).to(device=device, dtype=dtype)


def simulate_sequence(
    model: HandModel,
    poses: torch.Tensor,
    config: SimulationConfig | None = None,
    cameras: Cameras | None = None,
    render_silhouettes: bool = True,
    hand: HandSpec | None = None,
) -> SequenceData:
    """A complete sequence (see :mod:`torchhand.data.sequence`): cameras, silhouettes, voxels, ground truth, on
    the CPU in the file's dtypes; the observations of :func:`torchhand.observe.simulate.simulate_observations`.

    Its ``meta`` records the hand (:meth:`HandSpec.attrs`): ``hand``, the model's spec by default
    (:meth:`HandSpec.of_model`; pass the spec the model was built from to store its shape), ``voxels`` and,
    for ``config.hand_model="realistic"``, ``hand_model`` (its keypoints are the model's skeleton's, the realistic
    hand's joint centres).
    """
    config = config or SimulationConfig()
    hand = hand if hand is not None else HandSpec.of_model(model)
    if not hand.same_urdf(model.urdf):
        raise ModelError(f"hand: {hand.describe()} is not the model's hand {model.description.name!r}")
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
        meta={**hand.attrs(), "voxels": config.voxels, **_hand_model_meta(config)},
    )


def _hand_model_meta(config: SimulationConfig) -> dict:
    """``{"hand_model": "realistic"}`` for a simulation of the realistic hand; nothing for the default cylinders
    (their files stay as they were)."""
    return {} if config.hand_model == "cylinders" else {"hand_model": config.hand_model}
