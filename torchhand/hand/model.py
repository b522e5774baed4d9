"""HandModel: the 16-segment articulated hand as an ``nn.Module`` holding its constants as buffers.

Pose layout ``(..., 27)`` (:mod:`torchhand.layout`): palm centre ``c`` (3, metres, world), palm orientation
``omega`` (3, axis-angle, world), then the 21 joint angles (radians) in URDF order
(:data:`torchhand.layout.JOINT_NAMES`).

``HandModel.forward(pose)`` (so ``model(pose)``) returns a :class:`HandState`, smplx-style; the convenience
methods (:meth:`~HandModel.keypoints`, :meth:`~HandModel.gaussians`, ...) pick one field of it.
"""

from __future__ import annotations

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
from torchhand.hand.shape import HandShape
from torchhand.hand.urdf import HandDescription, parse_urdf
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

__all__ = ["HandModel", "HandState", "Jacobians", "PARAM_NAMES", "retract_pose"]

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


class HandModel(nn.Module):
    """The articulated hand: kinematics, segment Gaussians, keypoints, Jacobians and inverse kinematics.

    Build it with ``HandModel()`` (the default right hand, ``side="left"`` for its mirror image),
    :meth:`from_urdf` or :meth:`from_shape`. ``.to(device, dtype)`` moves everything, the
    pytorch-kinematics chain included.
    """

    param_names: tuple[str, ...] = PARAM_NAMES
    keypoint_names: tuple[str, ...] = KEYPOINT_NAMES
    segment_names: tuple[str, ...] = SEGMENT_NAMES
    joint_names: tuple[str, ...] = JOINT_NAMES

    def __init__(self, urdf: str | None = None, side: str = "right", dtype: torch.dtype = torch.float32):
        super().__init__()
        if urdf is None:
            urdf = HandShape().to_urdf(side)
        desc, chain = parse_urdf(urdf)
        self.description: HandDescription = desc
        self.side = "left" if "_left_" in desc.name else side
        self.chain = chain.to(dtype=dtype)
        # one gather of every frame we need: segments, keypoints, joint child frames
        names = SEGMENT_NAMES + KEYPOINT_FRAMES + desc.joint_child
        self._frames = [chain.frame_index(n) for n in names]
        # floating-point constants are kept in float64 on the CPU and re-derived on every move (see _apply), so
        # float32 -> float64 keeps no float32 rounding
        self._constants: dict[str, torch.Tensor] = {}

        def buf(name, value, dt=None):
            t = torch.as_tensor(np.asarray(value))
            if dt is None:
                t = t.to(torch.float64)
                self._constants[name] = t
                t = t.to(dtype)
            self.register_buffer(name, t.to(dt) if dt is not None else t, persistent=False)

        vol, mean, cov = desc.segment_moments()
        buf("axes", desc.axes)
        inf = np.full(3, np.inf)
        buf("lower", np.concatenate([-inf, -inf, desc.lower]))
        buf("upper", np.concatenate([inf, inf, desc.upper]))
        buf("segment_volumes", vol)
        buf("segment_means_local", mean)
        buf("segment_covariances_local", cov)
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
        ends = []
        for p in cyl:
            a = p.T_link_prim[:3, 2] * p.size[1] / 2
            ends.append([p.T_link_prim[:3, 3] - a, p.T_link_prim[:3, 3] + a])
        buf("cylinder_ends_local", np.array(ends).reshape(-1, 2, 3))
        buf("cylinder_radius", [p.size[0] for p in cyl])
        buf("cylinder_segment", [p.segment for p in cyl], torch.long)
        self.has_boxes = any(p.kind == "box" for p in desc.primitives)
        # the segment each joint drives directly (through a zero-length knuckle link where there is one)
        child_segment = []
        for link in desc.joint_child:
            while link not in SEGMENT_NAMES:
                link = next(c for c, p in desc.parent.items() if p == link)
            child_segment.append(SEGMENT_NAMES.index(link))
        buf("joint_segment", child_segment, torch.long)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_urdf(cls, path_or_text: str | os.PathLike, dtype: torch.dtype = torch.float32) -> HandModel:
        """Load a hand from a URDF file path or URDF text."""
        text = str(path_or_text)
        if not text.lstrip().startswith("<"):
            try:
                text = Path(path_or_text).read_text()
            except (OSError, UnicodeDecodeError) as e:
                raise ModelError(f"URDF file {str(path_or_text)!r} cannot be read: {e}") from e
        return cls(text, dtype=dtype)

    @classmethod
    def from_shape(cls, shape: HandShape, side: str = "right", dtype: torch.dtype = torch.float32) -> HandModel:
        """The hand of a :class:`HandShape` (right, or its mirror image with ``side="left"``)."""
        return cls(shape.to_urdf(side), side=side, dtype=dtype)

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
        self._principal_axes()
        return self

    def _principal_axes(self) -> None:
        """The fixed shape of each segment: ``segment_variances (16, 3)`` ascending and the local principal axes
        ``segment_axes_local (16, 3, 3)`` (columns, a proper rotation), ``Sigma_local = U diag(lambda) U^T``.

        Decomposed in float64 from the covariances as the model's dtype holds them, then cast to that dtype.
        """
        cov = self.segment_covariances_local
        variances, U = torch.linalg.eigh(cov.double().cpu())
        U[:, :, 2] *= torch.linalg.det(U).sign()[:, None]
        self.segment_variances = variances.to(cov.device, cov.dtype)
        self.segment_axes_local = U.to(cov.device, cov.dtype)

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
            pose: ``(..., 27)`` in the model's dtype and on its device.
            jacobians: ``"none"``; ``"keypoints"`` (``J_keypoints``); ``"segments"`` (``J_means`` and
                ``J_rotations``, no covariances: what the estimator needs); ``"all"``.
            check: check the pose (shape, dtype, device and finiteness; the finiteness check syncs with a GPU).
                The estimator's loops pass ``False``: their poses come from checked inputs.
            analytical_grad: pytorch-kinematics' analytic backward (``False``: autograd through its forward,
                which supports double backward).

        Returns:
            A :class:`HandState` whose fields keep the poses' leading dims.
        """
        if jacobians not in _JACOBIANS:
            raise TorchhandError(f"jacobians: expected one of {_JACOBIANS}, got {jacobians!r}")
        if check:
            self._check_pose(pose)
        lead = pose.shape[:-1]
        st = self._flat_state(pose.reshape(-1, NUM_PARAMS), jacobians, analytical_grad)
        return st if len(lead) == 1 else st.reshape(*lead)

    def _flat_state(self, pose: torch.Tensor, jacobians: str, analytical_grad: bool) -> HandState:
        K, J = NUM_SEGMENTS, NUM_KEYPOINTS
        T_chain = self.chain.forward(pose[:, JOINTS], analytical_grad=analytical_grad)  # (B, F, 4, 4)
        T_palm = palm_transform(pose)[:, None]
        T_all = T_palm @ T_chain[:, self._frames]
        T_seg, T_kp, T_j = T_all[:, :K], T_all[:, K : K + J], T_all[:, K + J :]
        R = T_seg[..., :3, :3]
        means = (R @ self.segment_means_local[..., None]).squeeze(-1) + T_seg[..., :3, 3]
        covs = None if jacobians == "segments" else R @ self.segment_covariances_local @ R.transpose(-1, -2)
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
