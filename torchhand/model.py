"""HandModel: the 16-segment articulated hand as an ``nn.Module`` holding its constants as buffers.

Pose layout ``(..., 27)``: palm centre ``c`` (3, metres, world), palm orientation ``omega`` (3, axis-angle,
world), then the 21 joint angles (radians) in URDF order (:data:`torchhand.shape.JOINT_NAMES`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from . import so3
from .errors import DTypeError, ModelError, check_same_device, check_tensor
from .kinematics import HandDescription, moving_joint_table, palm_transform, parse_urdf, point_jacobian
from .shape import JOINT_NAMES, KEYPOINT_FRAMES, KEYPOINT_NAMES, SEGMENT_NAMES, HandShape
from .solver import SolverInfo, gauss_newton

__all__ = ["HandModel", "HandState", "PARAM_NAMES", "retract_pose"]

PARAM_NAMES = ("palm_x", "palm_y", "palm_z", "palm_rx", "palm_ry", "palm_rz") + JOINT_NAMES
#: Keypoints fixed in the palm (wrist, thumb CMC, the four MCPs): used to place the palm rigidly.
PALM_KEYPOINTS = (0, 1, 5, 9, 13, 17)


def retract_pose(pose: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Apply an increment ``delta (..., 27)`` to ``pose (..., 27)``; the palm rotation on the manifold.

    ``R <- R exp(delta[3:6])`` (a local increment), translation and joints add.
    """
    out = pose + delta
    out = torch.cat([out[..., :3], so3.compose_local(pose[..., 3:6], delta[..., 3:6]), out[..., 6:]], -1)
    return out


@dataclass
class HandState:
    """Everything forward kinematics gives for a batch of poses (``B`` flattened).

    Attributes:
        T_world_segment: ``(B, 16, 4, 4)``. means: ``(B, 16, 3)``. covariances: ``(B, 16, 3, 3)`` (``None`` in
        the estimator's ``"segments"`` mode).
        keypoints: ``(B, 21, 3)``.
        J_means: ``(B, 16, 3, 27)``, J_rotations: ``(B, 16, 3, 27)`` (world angular velocity per parameter),
        J_keypoints: ``(B, 21, 3, 27)``; ``None`` unless asked for.
    """

    T_world_segment: torch.Tensor
    means: torch.Tensor
    covariances: torch.Tensor | None
    keypoints: torch.Tensor
    J_means: torch.Tensor | None = None
    J_rotations: torch.Tensor | None = None
    J_keypoints: torch.Tensor | None = None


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
        self.chain._static_offsets = chain._static_offsets_f64.to(dtype)
        idx = chain.frame_to_idx
        self._seg_frames = [idx[n] for n in SEGMENT_NAMES]
        self._kp_frames = [idx[n] for n in KEYPOINT_FRAMES]
        self._joint_frames = [idx[n] for n in desc.joint_child]

        def buf(name, value, dt=dtype):
            self.register_buffer(name, torch.as_tensor(np.asarray(value), dtype=dt), persistent=False)

        vol, mean, cov = desc.segment_moments()
        buf("axes", desc.axes)
        inf = np.full(3, np.inf)
        buf("lower", np.concatenate([-inf, -inf, desc.lower]))
        buf("upper", np.concatenate([inf, inf, desc.upper]))
        buf("segment_volumes", vol)
        buf("segment_means_local", mean)
        buf("segment_covariances_local", cov)
        seg_moved = [[float(j in desc.moving_joints(s)) for j in JOINT_NAMES] for s in SEGMENT_NAMES]
        kp_moved = [[float(j in desc.moving_joints(f)) for j in JOINT_NAMES] for f in KEYPOINT_FRAMES]
        buf("segment_moved_by", seg_moved)
        buf("keypoint_moved_by", kp_moved)
        jidx, _ = moving_joint_table(np.array(seg_moved + kp_moved))
        buf("_point_joints", jidx, torch.long)
        # one gather of every frame we need: segments, keypoints, joint child frames
        self._frames = self._seg_frames + self._kp_frames + self._joint_frames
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
        self.chain = self.chain.to(dtype=self.lower.dtype, device=self.lower.device)
        # re-derive from the float64 copy so float32 -> float64 does not keep float32 rounding
        self.chain._static_offsets = self.chain._static_offsets_f64.to(self.lower.device, self.lower.dtype)
        return self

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
        p = torch.zeros(*batch_shape, 27, dtype=self.dtype, device=self.device)
        return self.clamp(p)

    def clamp(self, pose: torch.Tensor) -> torch.Tensor:
        """Joint angles clamped into their limits; the palm is left as it is."""
        return torch.maximum(torch.minimum(pose, self.upper), self.lower)

    def _check_pose(self, pose: torch.Tensor) -> torch.Tensor:
        check_tensor(pose, "... 27", "pose")
        check_same_device(pose, self.lower, names=("pose", "model"))
        if pose.dtype != self.dtype:
            raise DTypeError(f"pose: expected {self.dtype} like the model, got {pose.dtype} (use model.to(dtype))")
        return pose.reshape(-1, 27)

    # ------------------------------------------------------------------ kinematics
    def state(self, pose: torch.Tensor, jacobians: bool = False, analytical_grad: bool = True) -> HandState:
        """Forward kinematics of poses ``(B, 27)`` (flat batch), with the Jacobians when asked: ``True`` for all,
        ``"keypoints"`` for the keypoints' only, ``"segments"`` for the segment means' and rotations' only."""
        pose = self._check_pose(pose)
        return self._state(pose, jacobians, analytical_grad)

    def _state(self, pose: torch.Tensor, jacobians: bool | str, analytical_grad: bool = True) -> HandState:
        T_chain = self.chain.forward_kinematics_tensor(pose[:, 6:], analytical_grad=analytical_grad)
        T_chain = T_chain.transpose(0, 1)  # (F, B, 4, 4) -> (B, F, 4, 4): the one layout conversion
        T_palm = palm_transform(pose)[:, None]
        T_all = T_palm @ T_chain[:, self._frames]
        T_seg, T_kp, T_j = T_all[:, :16], T_all[:, 16:37], T_all[:, 37:]
        R = T_seg[..., :3, :3]
        means = (R @ self.segment_means_local[..., None]).squeeze(-1) + T_seg[..., :3, 3]
        # the estimator builds its precisions from R itself: no covariances for it
        covs = None if jacobians == "segments" else R @ self.segment_covariances_local @ R.transpose(-1, -2)
        keypoints = T_kp[..., :3, 3]
        st = HandState(T_seg, means, covs, keypoints)
        if jacobians:
            axes = (T_j[..., :3, :3] @ self.axes[..., None]).squeeze(-1)
            origins = T_j[..., :3, 3]
            R_palm, c = T_palm[:, 0, :3, :3], pose[:, :3]
            if jacobians == "keypoints":
                st.J_keypoints = point_jacobian(keypoints, self._point_joints[16:], axes, origins, R_palm, c)
                return st
            if jacobians == "segments":  # what the estimator needs: means and rotations only
                st.J_means = point_jacobian(means, self._point_joints[:16], axes, origins, R_palm, c)
            else:
                points = torch.cat([means, keypoints], 1)
                J = point_jacobian(points, self._point_joints, axes, origins, R_palm, c)
                st.J_means, st.J_keypoints = J[:, :16], J[:, 16:]
            Jr = pose.new_zeros(pose.shape[0], 16, 3, 27)
            Jr[..., 3:6] = R_palm[:, None]
            Jr[..., 6:] = (axes[:, None] * self.segment_moved_by[None, :, :, None]).transpose(-1, -2)
            st.J_rotations = Jr
        return st

    def segment_frames(self, pose: torch.Tensor) -> torch.Tensor:
        """World transforms ``T_world_segment (..., 16, 4, 4)`` of poses ``(..., 27)``."""
        return self.state(pose).T_world_segment.reshape(*pose.shape[:-1], 16, 4, 4)

    def gaussians(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Segment means ``(..., 16, 3)`` and covariances ``(..., 16, 3, 3)``.

        Each covariance is the second moment of the segment's uniformly filled solids, rotated into the world.
        """
        st = self.state(pose)
        lead = pose.shape[:-1]
        return st.means.reshape(*lead, 16, 3), st.covariances.reshape(*lead, 16, 3, 3)

    def keypoints(self, pose: torch.Tensor) -> torch.Tensor:
        """The 21 keypoints ``(..., 21, 3)`` in :attr:`keypoint_names` order."""
        return self.state(pose).keypoints.reshape(*pose.shape[:-1], 21, 3)

    def keypoint_jacobian(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keypoints ``(..., 21, 3)`` and their Jacobian ``(..., 21, 3, 27)``."""
        st = self.state(pose, jacobians=True)
        lead = pose.shape[:-1]
        return st.keypoints.reshape(*lead, 21, 3), st.J_keypoints.reshape(*lead, 21, 3, 27)

    def segment_jacobians(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Jacobians of the segment means ``(..., 16, 3, 27)`` and orientations ``(..., 16, 3, 27)``.

        The orientation Jacobian maps a parameter change to the segment's world angular velocity ``w``, so
        ``dR = [w]_x R``; the palm rotation is a local increment ``R_palm exp(delta)``.
        """
        st = self.state(pose, jacobians=True)
        lead = pose.shape[:-1]
        return st.J_means.reshape(*lead, 16, 3, 27), st.J_rotations.reshape(*lead, 16, 3, 27)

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
        zero_palm = torch.cat([torch.zeros_like(pose[:, :6]), pose[:, 6:]], -1)
        src = self._state(zero_palm, False).keypoints[:, PALM_KEYPOINTS]
        R, t = so3.kabsch(src, keypoints[:, PALM_KEYPOINTS])
        pose[:, :3] = t
        pose[:, 3:6] = so3.log(R)
        return pose

    def fit_keypoints(
        self,
        keypoints: torch.Tensor,
        init: torch.Tensor | None = None,
        weights: torch.Tensor | None = None,
        max_iters: int = 100,
        tolerance: float = 1e-5,
        return_info: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, SolverInfo]:
        """Batched inverse kinematics: the in-limit pose whose keypoints best match ``keypoints (..., 21, 3)``.

        Damped Gauss-Newton (:func:`torchhand.solver.gauss_newton`) with joint limits. ``init (..., 27)``
        defaults to the rest pose with the palm rigidly aligned to the palm keypoints. ``weights (..., 21)``
        weigh the keypoints. An element stops once its RMS keypoint residual is below ``tolerance`` metres (or
        it stops improving). Returns ``pose (..., 27)`` (and a :class:`SolverInfo` with ``return_info``).
        """
        check_tensor(keypoints, "... 21 3", "keypoints")
        lead = keypoints.shape[:-2]
        target = keypoints.reshape(-1, 21, 3)
        if target.dtype != self.dtype:
            raise DTypeError(f"keypoints: expected {self.dtype} like the model, got {target.dtype}")
        check_same_device(target, self.lower, names=("keypoints", "model"))
        B = target.shape[0]
        if init is None:
            x0 = self.place_palm(target)
        else:
            x0 = self._check_pose(init)
            if x0.shape[0] != B:
                raise ModelError(f"init: expected {B} poses to match the keypoints, got {x0.shape[0]}")
        sw = None
        if weights is not None:
            check_tensor(weights, "... 21", "weights")
            sw = weights.reshape(B, 21, 1, 1).clamp(min=0).sqrt()

        def residual(x):
            st = self._state(x, "keypoints")
            r = st.keypoints - target
            J = st.J_keypoints
            if sw is not None:
                r, J = r * sw[..., 0], J * sw
            return r.reshape(B, 63), J.reshape(B, 63, 27)

        cost_tol = 0.5 * 63 * tolerance**2
        pose, info = gauss_newton(
            residual, x0, retract_pose, self.lower, self.upper, max_iters=max_iters, cost_tol=cost_tol
        )
        pose = pose.reshape(*lead, 27)
        return (pose, info) if return_info else pose

    def random_pose(self, *batch_shape: int, generator: torch.Generator | None = None, margin: float = 0.0):
        """Joint angles uniform within the limits (shrunk by ``margin`` rad), palm at the origin unrotated."""
        n = int(np.prod(batch_shape)) if batch_shape else 1
        u = torch.rand(n, 21, generator=generator, dtype=torch.float64).to(self.device, self.dtype)
        lo, hi = self.lower[6:] + margin, self.upper[6:] - margin
        pose = self.rest_pose(n)
        pose[:, 6:] = lo + u * (hi - lo)
        return pose.reshape(*batch_shape, 27)

    def extra_repr(self) -> str:
        return f"side={self.side!r}, name={self.description.name!r}, dtype={self.dtype}"
