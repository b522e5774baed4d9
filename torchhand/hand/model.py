"""HandModel: the 16-segment articulated hand as an ``nn.Module`` holding its constants as buffers.

Pose layout ``(..., 27)`` (:mod:`torchhand.layout`): palm centre ``c`` (3, metres, world), palm orientation
``omega`` (3, axis-angle, world), then the 21 joint angles (radians) in URDF order
(:data:`torchhand.layout.JOINT_NAMES`).

``HandModel.forward(pose)`` (so ``model(pose)``) returns a :class:`~torchhand.hand.state.HandState`, smplx-style;
the convenience methods (:meth:`~HandModel.keypoints`, :meth:`~HandModel.gaussians`, ...) pick one field of it.
The inverse kinematics (:meth:`~HandModel.fit_keypoints`, ...) are the functions of :mod:`torchhand.hand.ik`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import get_args

import numpy as np
import torch
from torch import nn

from torchhand.errors import DTypeError, ModelError, TorchhandError, check_same_device, check_tensor
from torchhand.hand import ik
from torchhand.hand.kinematics import moving_joint_table, posed_state
from torchhand.hand.shape import HandShape
from torchhand.hand.state import HandGeometry, HandState, Jacobians, cylinder_geometry, principal_axes
from torchhand.hand.urdf import BACKENDS, HandDescription, parse_urdf
from torchhand.layout import (
    JOINT_NAMES,
    JOINTS,
    KEYPOINT_FRAMES,
    KEYPOINT_NAMES,
    NUM_JOINTS,
    NUM_PARAMS,
    PARAM_NAMES,
    SEGMENT_NAMES,
)
from torchhand.solver import SolverInfo

__all__ = ["HandModel"]

_JACOBIANS = get_args(Jacobians)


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


class HandModel(nn.Module):
    """The articulated hand: kinematics, segment Gaussians, keypoints, Jacobians and inverse kinematics.

    Build it with ``HandModel()`` (the default right hand, ``side="left"`` for its mirror image,
    ``shape=HandShape(...)`` for another hand), :meth:`from_urdf` or :meth:`from_shape`. ``.to(device, dtype)``
    moves everything, the pytorch-kinematics chain included.

    **A real module.** The hand is in the ``state_dict``: the tensors the kinematics use (``chain_offsets``,
    ``segment_volumes``, ``segment_means_local``, ``segment_covariances_local``, ``cylinder_ends_local``,
    ``cylinder_radius``; see :class:`~torchhand.hand.state.HandGeometry`), the joint ``axes`` and limits
    ``lower``/``upper``, ``shape_vector`` (the :meth:`HandShape.to_vector` of a hand built from a shape) and an
    extra state (side, name, the chain's frames and parents, the URDF text). ``load_state_dict`` of another
    hand's state_dict makes this model that hand (derived tensors, the chain and :attr:`description` follow);
    one of the other side, another topology or with tensors of other sizes raises
    :class:`~torchhand.errors.ModelError`.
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
    with shape vectors ``V (B, 52)`` and poses ``P (B, 27)``.

    **torch-native.** Forward kinematics is plain tensor code (:func:`~torchhand.hand.kinematics.chain_transforms`
    on the chain pytorch-kinematics parsed; ``backend="pk"`` runs pytorch-kinematics' own kernel, bit-identical).
    ``torch.compile(model.keypoints, fullgraph=True)`` (and :meth:`gaussians`, :meth:`state`) compile without
    graph breaks; ``torch.func.vmap``, ``jacrev``, ``jacfwd`` and second derivatives go through (:meth:`state`'s
    :class:`~torchhand.hand.state.HandState` is a pytree). The value checks (NaN poses: on by default,
    :func:`torchhand.set_value_checks` / :func:`torchhand.value_checks`) step aside by themselves under these
    transforms (:func:`torchhand.errors.value_checks_enabled`): check the inputs before one where they may hold
    NaN. Not transformable: :meth:`fit_keypoints` (an iterative solver whose elements stop one by one), and
    ``backend="pk"`` under ``vmap`` (pytorch-kinematics updates tensors in place) or ``jacrev`` (its analytic
    backward is an ``autograd.Function`` without ``setup_context``; ``analytical_grad=False`` goes through).
    Under ``torch.autocast`` the geometry runs in the model's dtype (float16/bfloat16 poses are cast up; 16-bit
    kinematics would be millimetres off).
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
        self.segment_variances, self.segment_axes_local = principal_axes(self.segment_covariances_local)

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
                cached = (key, principal_axes(self.geometry().segment_covariances_local))
            self.__dict__["_principal_cache"] = cached
        return cached[1]

    def geometry(self) -> HandGeometry:
        """The shape tensors the kinematics use (:class:`~torchhand.hand.state.HandGeometry`): the buffers, or
        for a learnable shape computed from ``shape_vector`` (differentiable in it)."""
        if self.learnable_shape:
            return cylinder_geometry(self.shape_vector, self.side, self.chain.frame_names, self.cylinder_segment)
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
        """Forward kinematics of poses ``(..., 27)``: a :class:`~torchhand.hand.state.HandState` (:meth:`state`)."""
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
                and is a value check: off with :func:`torchhand.errors.set_value_checks`, skipped under
                ``torch.compile`` and ``torch.func`` transforms).
                The estimator's loops pass ``False``: their poses come from checked inputs.
            analytical_grad: ``backend="pk"`` only: pytorch-kinematics' analytic backward (``False``: autograd
                through its forward, which supports double backward). The native backend (the default) is
                differentiated by plain autograd, to any order.

        Returns:
            A :class:`~torchhand.hand.state.HandState` whose fields keep the poses' leading dims.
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
        frames = T_chain[:, self._frames]
        return posed_state(pose, frames, means_local, covs_local, self.axes, self.point_joints, self.segment_moved_by,
                           jacobians)  # fmt: skip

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

    # ------------------------------------------------------------------ inverse kinematics (torchhand.hand.ik)
    def place_palm(self, keypoints: torch.Tensor, pose: torch.Tensor | None = None) -> torch.Tensor:
        """Pose ``(B, 27)`` whose palm is rigidly aligned (Kabsch) to the palm keypoints of ``(B, 21, 3)``; the
        joint angles of ``pose`` (default: the rest pose) kept (:func:`torchhand.hand.ik.place_palm`)."""
        return ik.place_palm(self, keypoints, pose)

    def keypoint_scale_and_side(self, keypoints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """How keypoints ``(..., 21, 3)`` compare with this hand: ``scale (...)`` (1 for this hand's bones,
        about 1000 in millimetres) and ``side (...)`` (about +2 for this side, negative for the mirror image);
        :func:`torchhand.hand.ik.keypoint_scale_and_side`."""
        return ik.keypoint_scale_and_side(self, keypoints)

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
        """Batched inverse kinematics: the in-limit pose ``(..., 27)`` whose keypoints best match ``keypoints
        (..., 21, 3)`` (``init (..., 27)``, ``weights (..., 21)``; and a :class:`~torchhand.solver.SolverInfo`
        with ``return_info``). Damped Gauss-Newton with joint limits, unit and side checks of the keypoints:
        :func:`torchhand.hand.ik.fit_keypoints` documents the arguments, the stopping rules and the checks."""
        return ik.fit_keypoints(self, keypoints, init, weights, max_iters, tolerance, return_info, rtol, step_tol)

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
