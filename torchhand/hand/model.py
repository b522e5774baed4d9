"""HandModel: the 16-segment articulated hand as an ``nn.Module`` holding its constants as buffers.

Pose layout ``(..., 27)`` (:mod:`torchhand.layout`): palm centre ``c`` (3, metres, world), palm orientation
``omega`` (3, axis-angle, world), then the 21 joint angles (radians) in URDF order
(:data:`torchhand.layout.JOINT_NAMES`).

``HandModel.forward(pose)`` (so ``model(pose)``) returns a :class:`HandState`, smplx-style; the convenience
methods (:meth:`~HandModel.keypoints`, :meth:`~HandModel.gaussians`, ...) pick one field of it.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import nn

from torchhand import so3
from torchhand.errors import (
    DTypeError,
    ModelError,
    TorchhandError,
    TorchhandWarning,
    check_same_device,
    check_tensor,
    value_checks_enabled,
)
from torchhand.hand.kinematics import moving_joint_table, palm_transform, point_jacobian
from torchhand.hand.shape import HandShape, shape_geometry
from torchhand.hand.urdf import BACKENDS, HandDescription, parse_urdf
from torchhand.layout import (
    JOINT_NAMES,
    JOINTS,
    KEYPOINT_FRAMES,
    KEYPOINT_NAMES,
    NUM_JOINTS,
    NUM_KEYPOINTS,
    NUM_PARAMS,
    NUM_SEGMENTS,
    PALM,
    PALM_KEYPOINTS,
    PALM_R,
    PALM_T,
    PARAM_NAMES,
    SEGMENT_NAMES,
)
from torchhand.solver import SolverInfo, gauss_newton

__all__ = ["HandGeometry", "HandModel", "HandState", "Jacobians", "PARAM_NAMES", "retract_pose"]

#: what :meth:`HandModel.state` differentiates: nothing, the keypoints, the segments (means and rotations,
#: what the estimator needs) or all of them
Jacobians = Literal["none", "keypoints", "segments", "all"]
_JACOBIANS = ("none", "keypoints", "segments", "all")


#: :meth:`HandModel.fit_keypoints` compacts its batch once fewer than this fraction of it is still iterating
IK_COMPACT_FRACTION = 0.5

#: the bone-length ratios (keypoints over model) :meth:`HandModel.fit_keypoints` accepts
KEYPOINT_SCALE_RANGE = (0.5, 2.0)


def _bones() -> tuple[list[int], list[int]]:
    """The 20 bones no pose changes, as keypoint index pairs: the wrist to each digit's first keypoint, then
    along each digit."""
    a, b = [], []
    for first in range(1, NUM_KEYPOINTS, 4):
        chain = [0, first, first + 1, first + 2, first + 3]
        a += chain[:-1]
        b += chain[1:]
    return a, b


_BONES = _bones()


def _thumb_offset(keypoints: torch.Tensor) -> torch.Tensor:
    """The signed distances ``(...)`` of the thumb's CMC and MCP keypoints from the palm plane (wrist, index
    MCP, little MCP; normal ``(index - wrist) x (little - wrist)``), summed."""
    wrist = keypoints[..., 0, :]
    n = torch.linalg.cross(keypoints[..., 5, :] - wrist, keypoints[..., 17, :] - wrist)
    n = n / n.norm(dim=-1, keepdim=True)
    return (n[..., None, :] * (keypoints[..., 1:3, :] - wrist[..., None, :])).sum((-1, -2))


def _report(n: int, total: int, message: str) -> None:
    """A failed input check on ``n`` of ``total`` sets: an error when it is most of them, else a warning."""
    if 2 * n > total:
        raise ModelError(message)
    warnings.warn(f"{message}; all sets are fitted", TorchhandWarning, stacklevel=4)


def retract_pose(pose: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Apply an increment ``delta (..., 27)`` to ``pose (..., 27)``; the palm rotation on the manifold.

    ``R <- R exp(delta[3:6])`` (a local increment), translation and joints add.
    """
    out = pose + delta
    rotation = so3.compose_local(pose[..., PALM_R], delta[..., PALM_R])
    return torch.cat([out[..., PALM_T], rotation, out[..., JOINTS]], -1)


@dataclass
class HandState:
    """Everything forward kinematics gives for poses ``(..., 27)``; every field keeps the poses' leading dims.

    Attributes:
        T_world_segment: ``(..., 16, 4, 4)``. means: ``(..., 16, 3)``. covariances: ``(..., 16, 3, 3)``
        (``None`` with ``jacobians="segments"``: the estimator builds its precisions from the rotations).
        keypoints: ``(..., 21, 3)``.
        J_means: ``(..., 16, 3, 27)``, J_rotations: ``(..., 16, 3, 27)`` (world angular velocity per
        parameter), J_keypoints: ``(..., 21, 3, 27)``; ``None`` unless asked for.
    """

    T_world_segment: torch.Tensor
    means: torch.Tensor
    covariances: torch.Tensor | None
    keypoints: torch.Tensor
    J_means: torch.Tensor | None = None
    J_rotations: torch.Tensor | None = None
    J_keypoints: torch.Tensor | None = None

    def reshape(self, *lead: int) -> HandState:
        """The same state with the leading (batch) dims reshaped to ``lead``."""
        tails = {"T_world_segment": 3, "means": 2, "covariances": 3, "keypoints": 2}
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            n = tails.get(f.name, 3)
            out[f.name] = None if v is None else v.reshape(*lead, *v.shape[v.dim() - n :])
        return HandState(**out)


#: the tensors that define a hand's shape, persistent in the state_dict (a learnable-shape model derives them
#: from ``shape_vector`` on every call and writes them into its state_dict too)
_SHAPE_TENSORS = (
    "chain_offsets",
    "segment_volumes",
    "segment_means_local",
    "segment_covariances_local",
    "cylinder_ends_local",
    "cylinder_radius",
)
#: derived from the segment covariances: the principal axes (never in the state_dict)
_PRINCIPAL = ("segment_variances", "segment_axes_local")
#: the format tag of the model's extra state
_STATE_FORMAT = "torchhand.hand"


@dataclass
class HandGeometry:
    """The shape-derived tensors the kinematics use (differentiable in ``shape_vector`` for a learnable shape).

    Attributes:
        chain_offsets: ``(F, 4, 4)`` the fixed transform of each chain frame in its parent's (the joint origins).
        segment_volumes: ``(16,)``. segment_means_local: ``(16, 3)``. segment_covariances_local:
        ``(16, 3, 3)`` (the moments of each segment's uniformly filled solids, in the segment frame).
        cylinder_ends_local: ``(P, 2, 3)`` start and end of each solid cylinder in its segment frame.
        cylinder_radius: ``(P,)``.
    """

    chain_offsets: torch.Tensor
    segment_volumes: torch.Tensor
    segment_means_local: torch.Tensor
    segment_covariances_local: torch.Tensor
    cylinder_ends_local: torch.Tensor
    cylinder_radius: torch.Tensor


def _cylinder_geometry(
    vector: torch.Tensor, side: str, frame_names: tuple[str, ...], index: torch.Tensor
) -> HandGeometry:
    """:class:`HandGeometry` of a shape vector ``(52,)`` by :func:`~torchhand.hand.shape.shape_geometry`: the
    moments of each segment's cylinders combined by volume, as :meth:`HandDescription.segment_moments` does.
    ``index (P,)``: the segment of each cylinder (the model's ``cylinder_segment``, on the vector's device)."""
    offsets, cylinders = shape_geometry(vector, side)
    eye4 = torch.eye(4, dtype=vector.dtype, device=vector.device)
    chain_offsets = torch.stack([offsets.get(name, eye4) for name in frame_names])
    centre = torch.stack([c[1] for c in cylinders])  # (P, 3)
    R = torch.stack([c[2] for c in cylinders])  # (P, 3, 3)
    radius = torch.stack([c[3] for c in cylinders])  # (P,)
    length = torch.stack([c[4] for c in cylinders])
    vol = math.pi * radius * radius * length
    local = torch.diag_embed(torch.stack([radius * radius / 4, radius * radius / 4, length * length / 12], -1))
    C = R @ local @ R.transpose(-1, -2)
    zeros = vector.new_zeros(NUM_SEGMENTS)
    volume = zeros.index_add(0, index, vol)
    mean = vector.new_zeros(NUM_SEGMENTS, 3).index_add(0, index, vol[:, None] * centre) / volume[:, None]
    second = C + centre[:, :, None] * centre[:, None, :]
    second = vector.new_zeros(NUM_SEGMENTS, 3, 3).index_add(0, index, vol[:, None, None] * second)
    cov = second / volume[:, None, None] - mean[:, :, None] * mean[:, None, :]
    half = R[..., 2] * (length / 2)[:, None]
    ends = torch.stack([centre - half, centre + half], 1)
    return HandGeometry(chain_offsets, volume, mean, 0.5 * (cov + cov.transpose(-1, -2)), ends, radius)


def _principal_axes(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ascending variances ``(16, 3)`` and principal axes ``(16, 3, 3)`` (columns, proper rotations) of segment
    covariances ``(16, 3, 3)``, decomposed in float64 on the CPU and cast back (no gradient)."""
    variances, U = torch.linalg.eigh(cov.detach().double().cpu())
    U[:, :, 2] *= torch.linalg.det(U).sign()[:, None]
    return variances.to(cov.device, cov.dtype), U.to(cov.device, cov.dtype)


class HandModel(nn.Module):
    """The articulated hand: kinematics, segment Gaussians, keypoints, Jacobians and inverse kinematics.

    Build it with ``HandModel()`` (the default right hand, ``side="left"`` for its mirror image,
    ``shape=HandShape(...)`` for another hand), :meth:`from_urdf` or :meth:`from_shape`. ``.to(device, dtype)``
    moves everything, the pytorch-kinematics chain included.

    **A real module.** The hand is in the ``state_dict``: the tensors the kinematics use (``chain_offsets``,
    ``segment_volumes``, ``segment_means_local``, ``segment_covariances_local``, ``cylinder_ends_local``,
    ``cylinder_radius``; see :class:`HandGeometry`), the joint ``axes`` and limits ``lower``/``upper``,
    ``shape_vector`` (the :meth:`HandShape.to_vector` of a hand built from a shape) and an extra state (side,
    name, the chain's frames and parents, the URDF text). ``load_state_dict`` of another hand's state_dict
    makes this model that hand (derived tensors, the chain and :attr:`description` follow); one of the other
    side, another topology or with tensors of other sizes raises :class:`~torchhand.errors.ModelError`.
    ``torch.save(model.state_dict())`` loads back with ``torch.load(..., weights_only=True)``.

    **A learnable shape.** ``HandModel(learnable_shape=True)`` (or ``from_shape(shape, learnable_shape=True)``)
    holds the shape as the parameter ``model.shape_vector``, an ``nn.Parameter (52,)`` in
    :meth:`HandShape.vector_names` order (metres and radians; the same vector for a left hand, which mirrors
    it). The shape tensors above are then computed from it on every call (the URDF's geometry, unrounded:
    :func:`~torchhand.hand.shape.shape_geometry`), so keypoints, Gaussians, :meth:`state` and the attributes
    ``model.segment_covariances_local`` etc. are differentiable in it to any order: ``loss.backward()`` leaves
    the gradient in ``model.shape_vector.grad``, or take ``torch.autograd.grad(loss, model.shape_vector)``.
    The principal axes (``segment_variances``, ``segment_axes_local``, used by the estimator's M-step) are
    computed from it without gradient. :meth:`hand_shape` gives the current :class:`HandShape`. One hand per pose:
    ``torch.func.vmap(lambda v, p: torch.func.functional_call(model, {"shape_vector": v}, (p,)).keypoints)(V, P)``
    with shape vectors ``V (B, 52)`` and poses ``P (B, 27)`` (value checks off).

    **torch-native.** Forward kinematics is plain tensor code (:func:`~torchhand.hand.kinematics.chain_transforms`
    on the chain pytorch-kinematics parsed; ``backend="pk"`` runs pytorch-kinematics' own kernel, bit-identical).
    With value checks off (:func:`torchhand.errors.set_value_checks`) ``torch.compile(model.keypoints,
    fullgraph=True)`` (and :meth:`gaussians`, :meth:`state`) compile without graph breaks; ``torch.func.vmap``,
    ``jacrev`` and second derivatives go through; under ``torch.autocast`` the geometry runs in the model's
    dtype (float16/bfloat16 poses are cast up; 16-bit kinematics would be millimetres off).
    """

    param_names: tuple[str, ...] = PARAM_NAMES
    keypoint_names: tuple[str, ...] = KEYPOINT_NAMES
    segment_names: tuple[str, ...] = SEGMENT_NAMES
    joint_names: tuple[str, ...] = JOINT_NAMES

    def __init__(
        self,
        urdf: str | None = None,
        side: str = "right",
        dtype: torch.dtype = torch.float32,
        *,
        shape: HandShape | None = None,
        learnable_shape: bool = False,
        backend: str = "native",
    ):
        super().__init__()
        if backend not in BACKENDS:
            raise ModelError(f"HandModel: backend must be one of {BACKENDS}, got {backend!r}")
        if urdf is not None and shape is not None:
            raise ModelError("HandModel: give a urdf or a shape, not both")
        if urdf is None:
            shape = HandShape() if shape is None else shape
            if not isinstance(shape, HandShape):
                raise ModelError(f"HandModel: shape must be a HandShape, got {type(shape).__name__}")
            urdf = shape.to_urdf(side)
        elif learnable_shape:
            raise ModelError(
                "HandModel: learnable_shape=True needs a HandShape (HandModel(shape=...) or HandModel.from_shape); "
                "a URDF has no shape vector"
            )
        if learnable_shape and backend != "native":
            raise ModelError("HandModel: learnable_shape=True needs backend='native'")
        self.backend = backend
        self.learnable_shape = bool(learnable_shape)
        desc, chain = parse_urdf(urdf)
        self.description: HandDescription = desc
        self.side = "left" if "_left_" in desc.name else side
        self.has_boxes = any(p.kind == "box" for p in desc.primitives)
        self._shape_name = None if shape is None else shape.name
        self.chain = chain.to(dtype=dtype)
        # one gather of every frame we need: segments, keypoints, joint child frames
        names = SEGMENT_NAMES + KEYPOINT_FRAMES + desc.joint_child
        self._frames = [chain.frame_index(n) for n in names]
        # floating-point constants are kept in float64 on the CPU and re-derived on every move (see _apply), so
        # float32 -> float64 keeps no float32 rounding
        self._constants: dict[str, torch.Tensor] = {}

        def buf(name, value, dt=None, persistent=False):
            t = torch.as_tensor(np.asarray(value) if not isinstance(value, torch.Tensor) else value)
            if dt is None:
                t = t.to(torch.float64)
                self._constants[name] = t
                t = t.to(dtype)
            self.register_buffer(name, t.to(dt) if dt is not None else t, persistent=persistent)

        if self.learnable_shape:
            self.shape_vector = nn.Parameter(shape.to_vector(dtype=dtype))
        else:
            if shape is not None:
                buf("shape_vector", shape.to_vector(), persistent=True)
            vol, mean, cov = desc.segment_moments()
            buf("chain_offsets", chain._offsets, persistent=True)
            buf("segment_volumes", vol, persistent=True)
            buf("segment_means_local", mean, persistent=True)
            buf("segment_covariances_local", cov, persistent=True)
        buf("axes", desc.axes, persistent=True)
        inf = np.full(3, np.inf)
        buf("lower", np.concatenate([-inf, -inf, desc.lower]), persistent=True)
        buf("upper", np.concatenate([inf, inf, desc.upper]), persistent=True)
        if not self.learnable_shape:
            self.register_buffer("segment_variances", torch.empty(0, dtype=dtype), persistent=False)
            self.register_buffer("segment_axes_local", torch.empty(0, dtype=dtype), persistent=False)
            self._principal_axes()
        seg_moved = [[float(j in desc.moving_joints(s)) for j in JOINT_NAMES] for s in SEGMENT_NAMES]
        kp_moved = [[float(j in desc.moving_joints(f)) for j in JOINT_NAMES] for f in KEYPOINT_FRAMES]
        buf("segment_moved_by", seg_moved)
        buf("keypoint_moved_by", kp_moved)
        jidx, _ = moving_joint_table(np.array(seg_moved + kp_moved))
        buf("point_joints", jidx, torch.long)
        # solids, for simulators: cylinders only (start/end in the segment frame), boxes listed apart
        cyl = [p for p in desc.primitives if p.kind == "cylinder"]
        if not self.learnable_shape:
            ends = []
            for p in cyl:
                a = p.T_link_prim[:3, 2] * p.size[1] / 2
                ends.append([p.T_link_prim[:3, 3] - a, p.T_link_prim[:3, 3] + a])
            buf("cylinder_ends_local", np.array(ends).reshape(-1, 2, 3), persistent=True)
            buf("cylinder_radius", [p.size[0] for p in cyl], persistent=True)
        buf("cylinder_segment", [p.segment for p in cyl], torch.long)
        # the segment each joint drives directly (through a zero-length knuckle link where there is one)
        child_segment = []
        for link in desc.joint_child:
            while link not in SEGMENT_NAMES:
                link = next(c for c, p in desc.parent.items() if p == link)
            child_segment.append(SEGMENT_NAMES.index(link))
        buf("joint_segment", child_segment, torch.long)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_urdf(
        cls, path_or_text: str | os.PathLike, dtype: torch.dtype = torch.float32, backend: str = "native"
    ) -> HandModel:
        """Load a hand from a URDF file path or URDF text."""
        text = str(path_or_text)
        if not text.lstrip().startswith("<"):
            try:
                text = Path(path_or_text).read_text()
            except (OSError, UnicodeDecodeError) as e:
                raise ModelError(f"URDF file {str(path_or_text)!r} cannot be read: {e}") from e
        return cls(text, dtype=dtype, backend=backend)

    @classmethod
    def from_shape(
        cls,
        shape: HandShape,
        side: str = "right",
        dtype: torch.dtype = torch.float32,
        learnable_shape: bool = False,
        backend: str = "native",
    ) -> HandModel:
        """The hand of a :class:`HandShape` (right, or its mirror image with ``side="left"``); its shape vector
        is a parameter with ``learnable_shape=True``."""
        return cls(side=side, dtype=dtype, shape=shape, learnable_shape=learnable_shape, backend=backend)

    @classmethod
    def load(cls, path: str | os.PathLike | None, side: str = "right", dtype=torch.float32) -> HandModel:
        """A hand from a file: a URDF (``.urdf``/``.xml``) or a shape JSON; ``None`` gives the default."""
        if path is None:
            return cls(side=side, dtype=dtype)
        if str(path).endswith(".json"):
            return cls.from_shape(HandShape.load(path), side=side, dtype=dtype)
        return cls.from_urdf(path, dtype=dtype)

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse)
        device, dtype = self.lower.device, self.lower.dtype
        for name, value in self._constants.items():
            setattr(self, name, value.to(device, dtype))
        self.chain = self.chain.to(dtype=dtype, device=device)
        if not self.learnable_shape:
            self._principal_axes()
        return self

    def _principal_axes(self) -> None:
        """The fixed shape of each segment: ``segment_variances (16, 3)`` ascending and the local principal axes
        ``segment_axes_local (16, 3, 3)`` (columns, a proper rotation), ``Sigma_local = U diag(lambda) U^T``.

        Decomposed in float64 from the covariances as the model's dtype holds them, then cast to that dtype.
        """
        self.segment_variances, self.segment_axes_local = _principal_axes(self.segment_covariances_local)

    # ------------------------------------------------------------------ the shape
    def __getattr__(self, name: str):
        # a learnable shape: the shape tensors are functions of the parameter, computed where they are read
        if name in _SHAPE_TENSORS or name in _PRINCIPAL:
            params = self.__dict__.get("_parameters")
            if params is not None and "shape_vector" in params:
                if name in _PRINCIPAL:
                    return self._learned_principal_axes()[_PRINCIPAL.index(name)]
                return getattr(self.geometry(), name)
        return super().__getattr__(name)

    def _learned_principal_axes(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The principal axes of a learnable shape, cached until ``shape_vector`` changes (no gradient)."""
        v = self._parameters["shape_vector"]
        key = (v._version, v.data_ptr(), v.dtype, v.device)
        cached = self.__dict__.get("_principal_cache")
        if cached is None or cached[0] != key:
            with torch.no_grad():
                cached = (key, _principal_axes(self.geometry().segment_covariances_local))
            self.__dict__["_principal_cache"] = cached
        return cached[1]

    def geometry(self) -> HandGeometry:
        """The shape tensors the kinematics use (:class:`HandGeometry`): the buffers, or for a learnable shape
        computed from ``shape_vector`` (differentiable in it)."""
        if self.learnable_shape:
            return _cylinder_geometry(self.shape_vector, self.side, self.chain.frame_names, self.cylinder_segment)
        return HandGeometry(*(self._buffers[n] for n in _SHAPE_TENSORS))

    def hand_shape(self) -> HandShape | None:
        """The current :class:`HandShape` of a hand built from one (``None`` for a URDF's): from
        ``shape_vector``, which a learnable shape changes as it trains."""
        v = self.__dict__["_parameters"].get("shape_vector")
        if v is None:
            v = self._buffers.get("shape_vector")
        if v is None:
            return None
        return HandShape.from_vector(v.detach(), name=self._shape_name or "from_vector")

    def get_extra_state(self) -> dict:
        urdf = self.description.urdf
        if self.learnable_shape:
            try:  # the URDF of the shape as it is now
                urdf = self.hand_shape().to_urdf(self.side)
            except TorchhandError:  # a shape trained into non-positive sizes: the tensors still define the hand
                pass
        return {
            "format": _STATE_FORMAT,
            "version": 1,
            "side": self.side,
            "name": self.description.name,
            "frames": list(self.chain.frame_names),
            "parents": list(self.chain.parent),
            "urdf": urdf,
        }

    def set_extra_state(self, state) -> None:
        # checked in _load_from_state_dict; the description follows the loaded hand
        if state["urdf"] != self.description.urdf:
            desc, _ = parse_urdf(state["urdf"])
            self.description = desc
            self.has_boxes = any(p.kind == "box" for p in desc.primitives)

    def _save_to_state_dict(self, destination, prefix, keep_vars):
        super()._save_to_state_dict(destination, prefix, keep_vars)
        if self.learnable_shape:  # the derived tensors too, so a fixed-shape model loads this state_dict
            g = self.geometry()
            for name in _SHAPE_TENSORS:
                t = getattr(g, name)
                destination[prefix + name] = t if keep_vars else t.detach()

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):  # fmt: skip
        where = f"state_dict{f' (prefix {prefix!r})' if prefix else ''}"
        own = ("shape_vector",) if "shape_vector" in self._parameters or "shape_vector" in self._buffers else ()
        required = (*own, *_SHAPE_TENSORS, "axes", "lower", "upper")
        present = [n for n in (*required, "shape_vector") if prefix + n in state_dict]
        extra = state_dict.get(prefix + "_extra_state")
        if extra is None and not present:
            # nothing of a hand: missing keys, which a strict load reports and a non-strict one skips
            missing_keys.extend(prefix + n for n in (*required, "_extra_state"))
            return
        if not isinstance(extra, dict) or extra.get("format") != _STATE_FORMAT:
            raise ModelError(f"{where}: not a HandModel's state_dict (no hand description '{prefix}_extra_state')")
        if extra.get("side") != self.side:
            raise ModelError(
                f"{where}: holds a {extra.get('side')} hand, this model is a {self.side} hand "
                f"(load it into HandModel(side={extra.get('side')!r}))"
            )
        if tuple(extra.get("frames", ())) != self.chain.frame_names or tuple(extra.get("parents", ())) != tuple(
            self.chain.parent
        ):
            raise ModelError(f"{where}: a hand of another topology (frames {extra.get('frames')}), this model has "
                             f"frames {list(self.chain.frame_names)}")  # fmt: skip
        missing = [n for n in required if prefix + n not in state_dict]
        if missing:
            hint = ""
            if "shape_vector" in missing:
                hint = " (a hand built from a URDF has no shape vector: load it into HandModel.from_urdf)"
            raise ModelError(f"{where}: the hand lacks {missing}{hint}")
        if not own and prefix + "shape_vector" in state_dict:
            raise ModelError(f"{where}: holds a hand built from a HandShape ('shape_vector'); this model was built "
                             "from a URDF: load it into HandModel() or HandModel.from_shape")  # fmt: skip
        g = self.geometry()
        for n in required:
            have = getattr(g, n) if n in _SHAPE_TENSORS else getattr(self, n)
            got = state_dict[prefix + n]
            if not isinstance(got, torch.Tensor) or tuple(got.shape) != tuple(have.shape):
                shown = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
                raise ModelError(f"{where}: {prefix}{n}: expected shape {tuple(have.shape)}, got {shown}")
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)  # fmt: skip
        if self.learnable_shape:  # derived from the loaded vector
            derived = {prefix + n for n in _SHAPE_TENSORS}
            unexpected_keys[:] = [k for k in unexpected_keys if k not in derived]
        # the float64 masters from the loaded values (a float64 state_dict keeps its precision)
        for n in required:
            if n in self._constants:
                self._constants[n] = state_dict[prefix + n].detach().to("cpu", torch.float64)
                setattr(self, n, self._constants[n].to(self.device, self.dtype))
        offsets = self._constants["chain_offsets"] if not self.learnable_shape else self.chain._offsets
        self.chain.set_offsets(offsets, self._constants["axes"])
        if not self.learnable_shape:
            self._principal_axes()

    @property
    def dtype(self) -> torch.dtype:
        return self.lower.dtype

    @property
    def device(self) -> torch.device:
        return self.lower.device

    @property
    def urdf(self) -> str:
        return self.description.urdf

    # ------------------------------------------------------------------ poses
    def rest_pose(self, *batch_shape: int) -> torch.Tensor:
        """The zero pose ``(*batch_shape, 27)``: palm at the origin, identity rotation, straight fingers."""
        p = torch.zeros(*batch_shape, NUM_PARAMS, dtype=self.dtype, device=self.device)
        return self.clamp(p)

    def clamp(self, pose: torch.Tensor) -> torch.Tensor:
        """Joint angles clamped into their limits; the palm is left as it is."""
        return torch.maximum(torch.minimum(pose, self.upper), self.lower)

    def _check_pose(self, pose: torch.Tensor) -> None:
        check_tensor(pose, "... 27", "pose")
        check_same_device(pose, self.lower, names=("pose", "model"))
        if pose.dtype != self.dtype:
            raise DTypeError(f"pose: expected {self.dtype} like the model, got {pose.dtype} (use model.to(dtype))")

    # ------------------------------------------------------------------ kinematics
    def forward(self, pose: torch.Tensor, jacobians: Jacobians = "none") -> HandState:
        """Forward kinematics of poses ``(..., 27)``: the :class:`HandState` (see :meth:`state`)."""
        return self.state(pose, jacobians)

    def state(
        self, pose: torch.Tensor, jacobians: Jacobians = "none", check: bool = True, analytical_grad: bool = True
    ) -> HandState:
        """Forward kinematics of poses ``(..., 27)``, with the Jacobians asked for.

        Args:
            pose: ``(..., 27)`` in the model's dtype and on its device (under ``torch.autocast`` a float16 or
                bfloat16 pose is cast to the model's dtype: the geometry always runs in it, autocast off).
            jacobians: ``"none"``; ``"keypoints"`` (``J_keypoints``); ``"segments"`` (``J_means`` and
                ``J_rotations``, no covariances: what the estimator needs); ``"all"``.
            check: check the pose (shape, dtype, device and finiteness; the finiteness check syncs with a GPU
                and is a value check, off with :func:`torchhand.errors.set_value_checks`).
                The estimator's loops pass ``False``: their poses come from checked inputs.
            analytical_grad: ``backend="pk"`` only: pytorch-kinematics' analytic backward (``False``: autograd
                through its forward, which supports double backward). The native backend (the default) is
                differentiated by plain autograd, to any order.

        Returns:
            A :class:`HandState` whose fields keep the poses' leading dims.
        """
        if jacobians not in _JACOBIANS:
            raise TorchhandError(f"jacobians: expected one of {_JACOBIANS}, got {jacobians!r}")
        device_type = pose.device.type if isinstance(pose, torch.Tensor) else "cpu"
        autocast = torch.is_autocast_enabled(device_type)
        if autocast and isinstance(pose, torch.Tensor) and pose.dtype in (torch.float16, torch.bfloat16):
            pose = pose.to(self.dtype)
        if check:
            self._check_pose(pose)
        lead = pose.shape[:-1]
        if autocast:
            with torch.autocast(device_type, enabled=False):
                st = self._flat_state(pose.reshape(-1, NUM_PARAMS), jacobians, analytical_grad)
        else:
            st = self._flat_state(pose.reshape(-1, NUM_PARAMS), jacobians, analytical_grad)
        return st if len(lead) == 1 else st.reshape(*lead)

    def _flat_state(self, pose: torch.Tensor, jacobians: str, analytical_grad: bool) -> HandState:
        K, J = NUM_SEGMENTS, NUM_KEYPOINTS
        if self.learnable_shape:
            g = self.geometry()
            offsets, means_local, covs_local = g.chain_offsets, g.segment_means_local, g.segment_covariances_local
        else:
            offsets = self.chain_offsets
            means_local, covs_local = self.segment_means_local, self.segment_covariances_local
        if self.backend == "native":
            T_chain = self.chain.forward(pose[:, JOINTS], backend="native", offsets=offsets)  # (B, F, 4, 4)
        else:
            T_chain = self.chain.forward(pose[:, JOINTS], analytical_grad=analytical_grad, backend="pk")
        T_palm = palm_transform(pose)[:, None]
        T_all = T_palm @ T_chain[:, self._frames]
        T_seg, T_kp, T_j = T_all[:, :K], T_all[:, K : K + J], T_all[:, K + J :]
        R = T_seg[..., :3, :3]
        means = (R @ means_local[..., None]).squeeze(-1) + T_seg[..., :3, 3]
        covs = None if jacobians == "segments" else R @ covs_local @ R.transpose(-1, -2)
        keypoints = T_kp[..., :3, 3]
        st = HandState(T_seg, means, covs, keypoints)
        if jacobians == "none":
            return st
        axes = (T_j[..., :3, :3] @ self.axes[..., None]).squeeze(-1)
        origins = T_j[..., :3, 3]
        R_palm, c = T_palm[:, 0, :3, :3], pose[:, PALM_T]
        if jacobians == "keypoints":
            st.J_keypoints = point_jacobian(keypoints, self.point_joints[K:], axes, origins, R_palm, c)
            return st
        if jacobians == "segments":
            st.J_means = point_jacobian(means, self.point_joints[:K], axes, origins, R_palm, c)
        else:
            points = torch.cat([means, keypoints], 1)
            Jp = point_jacobian(points, self.point_joints, axes, origins, R_palm, c)
            st.J_means, st.J_keypoints = Jp[:, :K], Jp[:, K:]
        Jr = pose.new_zeros(pose.shape[0], K, 3, NUM_PARAMS)
        Jr[..., PALM_R] = R_palm[:, None]
        Jr[..., JOINTS] = (axes[:, None] * self.segment_moved_by[None, :, :, None]).transpose(-1, -2)
        st.J_rotations = Jr
        return st

    def segment_frames(self, pose: torch.Tensor) -> torch.Tensor:
        """World transforms ``T_world_segment (..., 16, 4, 4)`` of poses ``(..., 27)``."""
        return self.state(pose).T_world_segment

    def gaussians(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Segment means ``(..., 16, 3)`` and covariances ``(..., 16, 3, 3)``.

        Each covariance is the second moment of the segment's uniformly filled solids, rotated into the world.
        """
        st = self.state(pose)
        return st.means, st.covariances

    def keypoints(self, pose: torch.Tensor) -> torch.Tensor:
        """The 21 keypoints ``(..., 21, 3)`` in :attr:`keypoint_names` order."""
        return self.state(pose).keypoints

    def keypoint_jacobian(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keypoints ``(..., 21, 3)`` and their Jacobian ``(..., 21, 3, 27)``."""
        st = self.state(pose, jacobians="keypoints")
        return st.keypoints, st.J_keypoints

    def segment_jacobians(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Jacobians of the segment means ``(..., 16, 3, 27)`` and orientations ``(..., 16, 3, 27)``.

        The orientation Jacobian maps a parameter change to the segment's world angular velocity ``w``, so
        ``dR = [w]_x R``; the palm rotation is a local increment ``R_palm exp(delta)``.
        """
        st = self.state(pose, jacobians="segments")
        return st.J_means, st.J_rotations

    def cylinders(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The hand's solid cylinders posed: ``start, end (..., P, 3)``, ``radius (P,)``, ``segment (P,)``."""
        T = self.segment_frames(pose)[..., self.cylinder_segment, :, :]  # (..., P, 4, 4)
        ends = (T[..., None, :3, :3] @ self.cylinder_ends_local[..., None]).squeeze(-1) + T[..., None, :3, 3]
        return ends[..., 0, :], ends[..., 1, :], self.cylinder_radius, self.cylinder_segment

    # ------------------------------------------------------------------ inverse kinematics
    def place_palm(self, keypoints: torch.Tensor, pose: torch.Tensor | None = None) -> torch.Tensor:
        """Pose ``(B, 27)`` whose palm is rigidly aligned (Kabsch) to the palm keypoints of ``(B, 21, 3)``.

        Joint angles come from ``pose`` (default: the rest pose) and are kept.
        """
        B = keypoints.shape[0]
        pose = self.rest_pose(B) if pose is None else pose.clone()
        zero_palm = torch.cat([torch.zeros_like(pose[:, PALM]), pose[:, JOINTS]], -1)
        src = self.state(zero_palm, check=False).keypoints[:, PALM_KEYPOINTS]
        R, t = so3.kabsch(src, keypoints[:, PALM_KEYPOINTS])
        pose[:, PALM_T] = t
        pose[:, PALM_R] = so3.log(R)
        return pose

    def keypoint_scale_and_side(self, keypoints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """How keypoints ``(..., 21, 3)`` compare with this hand: their ``scale (...)`` and ``side (...)``.

        ``scale``: the median over the 20 bones that no pose changes (wrist to each digit's base, then along
        each digit) of the bone's length over the model's (1 for this hand, about 1000 for keypoints in
        millimetres). ``side``: the signed distance of the thumb's CMC and MCP keypoints from the palm plane
        (wrist, index and little MCP, oriented by the cross product of the two palm edges), over the model's
        own at rest: about +2 (from +0.5 to +3) for a hand of the model's side, the negative for its mirror
        image (NaN for degenerate sets).
        """
        check_tensor(keypoints, f"... {NUM_KEYPOINTS} 3", "keypoints")
        check_same_device(keypoints, self.lower, names=("keypoints", "model"))
        rest = self.state(self.rest_pose(), check=False).keypoints.to(keypoints.dtype)
        a, b = _BONES
        length = (keypoints[..., b, :] - keypoints[..., a, :]).norm(dim=-1)
        scale = (length / (rest[b] - rest[a]).norm(dim=-1)).median(-1).values
        return scale, _thumb_offset(keypoints) / _thumb_offset(rest)

    def _check_keypoint_sets(self, keypoints: torch.Tensor) -> None:
        """The scale and side checks of :meth:`fit_keypoints` on ``keypoints (B, 21, 3)``."""
        scale, side = self.keypoint_scale_and_side(keypoints)
        bad_scale = ~((scale >= KEYPOINT_SCALE_RANGE[0]) & (scale <= KEYPOINT_SCALE_RANGE[1]))  # NaN too
        mirrored = ~bad_scale & (side < -0.5)
        B = keypoints.shape[0]
        other = "left" if self.side == "right" else "right"
        n = int(bad_scale.sum())
        if n:
            typical = float(scale[bad_scale].nan_to_num(0.0).median())
            hint = " (keypoints in millimetres? the model is in metres)" if 300 < typical < 3000 else ""
            lo, hi = KEYPOINT_SCALE_RANGE
            _report(
                n,
                B,
                f"keypoints: {n} of {B} sets are not the size of the model's hand: their bones are {typical:.3g}x "
                f"its bones (expected {lo:g}x to {hi:g}x){hint}",
            )
        n = int(mirrored.sum())
        if n:
            _report(
                n,
                B,
                f"keypoints: {n} of {B} sets are the mirror image of the model's {self.side} hand (the thumb lies on "
                f"the other side of the palm): keypoints of a {other} hand? (HandModel(side={other!r}))",
            )

    def fit_keypoints(
        self,
        keypoints: torch.Tensor,
        init: torch.Tensor | None = None,
        weights: torch.Tensor | None = None,
        max_iters: int = 100,
        tolerance: float = 1e-5,
        return_info: bool = False,
        rtol: float = 1e-4,
        step_tol: float = 1e-6,
    ) -> torch.Tensor | tuple[torch.Tensor, SolverInfo]:
        """Batched inverse kinematics: the in-limit pose whose keypoints best match ``keypoints (..., 21, 3)``.

        Damped Gauss-Newton (:func:`torchhand.solver.gauss_newton`) with joint limits. ``init (..., 27)``
        defaults to the rest pose with the palm rigidly aligned to the palm keypoints. ``weights (..., 21)``
        weigh the keypoints.

        An element stops, ``converged``, once its residual's RMS per coordinate is below ``tolerance`` metres
        (exact keypoints of this hand), or once an accepted step lowers the cost by less than ``rtol`` of it or
        moves the pose by less than ``step_tol`` (noisy keypoints, or those of another hand, whose residual
        cannot fall to ``tolerance``: 1,000 sets with 3 mm noise stop after 8 iterations on average, each within
        0.2% of the residual that 100 iterations reach, where they ran 23 iterations on average and up to 100
        with the old ``rtol=1e-7``). Elements that have
        stopped leave the working batch (``compact_fraction`` of :func:`~torchhand.solver.gauss_newton`), so a few
        slow ones cost little. The fit runs near the origin (shifted by the keypoints' centroid rounded to whole
        metres, which is exact), so keypoints far from the origin fit as well as near it.

        Checks (value checks: off with :func:`torchhand.errors.set_value_checks`), from
        :meth:`keypoint_scale_and_side`: a set whose bones are not 0.5x to 2x the model's (keypoints in
        millimetres are 1000x) or that is the mirror image of the model's hand (the other side's keypoints).
        When more than half of the sets fail a check, that is a :class:`~torchhand.errors.ModelError` (the whole
        input is of the wrong unit or side); when fewer do, a :class:`~torchhand.errors.TorchhandWarning` with
        their count, and all are fitted.

        Returns ``pose (..., 27)`` (and a :class:`SolverInfo` with ``return_info``).
        """
        check_tensor(keypoints, f"... {NUM_KEYPOINTS} 3", "keypoints")
        lead = keypoints.shape[:-2]
        target = keypoints.reshape(-1, NUM_KEYPOINTS, 3)
        if target.dtype != self.dtype:
            raise DTypeError(f"keypoints: expected {self.dtype} like the model, got {target.dtype}")
        check_same_device(target, self.lower, names=("keypoints", "model"))
        B = target.shape[0]
        if B and value_checks_enabled():
            self._check_keypoint_sets(target)
        # near the origin: an exact shift (zero within half a metre of it), added back to the palm at the end
        offset = target.mean(1).round()  # (B, 3)
        target = target - offset[:, None]
        if init is None:
            x0 = self.place_palm(target)
        else:
            self._check_pose(init)
            x0 = init.reshape(-1, NUM_PARAMS)
            if x0.shape[0] != B:
                raise ModelError(f"init: expected {B} poses to match the keypoints, got {x0.shape[0]}")
            x0 = x0.clone()
            x0[:, PALM_T] = x0[:, PALM_T] - offset
        sw = None
        if weights is not None:
            check_tensor(weights, f"... {NUM_KEYPOINTS}", "weights")
            sw = weights.reshape(B, NUM_KEYPOINTS, 1, 1).clamp(min=0).sqrt()
        M = 3 * NUM_KEYPOINTS

        def residual(x, rows):
            st = self.state(x, "keypoints", check=False)
            r = st.keypoints - target[rows]
            J = st.J_keypoints
            if sw is not None:
                r, J = r * sw[rows, ..., 0], J * sw[rows]
            return r.reshape(-1, M), J.reshape(-1, M, NUM_PARAMS)

        cost_tol = 0.5 * M * tolerance**2
        pose, info = gauss_newton(
            residual,
            x0,
            retract_pose,
            self.lower,
            self.upper,
            max_iters=max_iters,
            cost_tol=cost_tol,
            rtol=rtol,
            step_tol=step_tol,
            compact_fraction=IK_COMPACT_FRACTION,
        )
        pose[:, PALM_T] = pose[:, PALM_T] + offset
        pose = pose.reshape(*lead, NUM_PARAMS)
        return (pose, info) if return_info else pose

    def random_pose(self, *batch_shape: int, generator: torch.Generator | None = None, margin: float = 0.0):
        """Joint angles uniform within the limits (shrunk by ``margin`` rad), palm at the origin unrotated."""
        n = int(np.prod(batch_shape)) if batch_shape else 1
        u = torch.rand(n, NUM_JOINTS, generator=generator, dtype=torch.float64).to(self.device, self.dtype)
        lo, hi = self.lower[JOINTS] + margin, self.upper[JOINTS] - margin
        pose = self.rest_pose(n)
        pose[:, JOINTS] = lo + u * (hi - lo)
        return pose.reshape(*batch_shape, NUM_PARAMS)

    def extra_repr(self) -> str:
        return f"side={self.side!r}, name={self.description.name!r}, dtype={self.dtype}"
