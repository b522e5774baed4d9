"""A network head that predicts hand poses: always a hand within its joint limits, one or several hypotheses.

Per hypothesis the head emits ``HEAD_OUTPUTS = 30`` numbers: a palm rotation in the 6D representation
(:func:`torchhand.nn.rotation_6d_to_matrix`), a palm centre (scaled by ``translation_scale``, metres) and 21 joint
logits mapped into ``[lower, upper]`` by a sigmoid (:func:`bounded_joints`). Predicting the pose rather than
keypoints means a refiner starts from the output without inverse kinematics and one head serves a keypoint loss
and the self-supervised :func:`torchhand.nn.mixture_nll` alike (:mod:`torchhand.nn.hypotheses`).

:func:`decode_pose` is the pure function; :class:`PoseHead` holds a linear layer and the model's joint limits as
buffers and calls it; both return :class:`PoseHypotheses` (rotation, centre, joints of each hypothesis in the
frame the network works in, e.g. the cloud's canonical frame, :mod:`torchhand.nn.frames`).

Shapes: ``...`` leading dims (B samples), H hypotheses, F features, D = 27 pose parameters, 21 joint angles.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from torchhand import so3
from torchhand.errors import ShapeError, TorchhandError, check_shape, check_tensor
from torchhand.hand.model import HandModel
from torchhand.layout import JOINTS, NUM_JOINTS, NUM_PALM
from torchhand.nn.rotations import matrix_to_rotation_6d, rotation_6d_to_matrix

__all__ = ["HEAD_OUTPUTS", "PoseHypotheses", "bounded_joints", "bounded_logits", "decode_pose", "PoseHead"]

#: outputs per hypothesis: 6 (rotation, 6D), 3 (palm centre), 21 (joint logits)
HEAD_OUTPUTS = 6 + 3 + NUM_JOINTS


@dataclass
class PoseHypotheses:
    """Poses of a network's hypotheses in its working frame, with the palm split off.

    Attributes:
        R: ``(..., 3, 3)`` palm rotations (the pose's palm axis-angle is ``so3.log(R)`` in that frame).
        t: ``(..., 3)`` palm centres (m).
        joints: ``(..., 21)`` joint angles (rad).

    The leading dims are those of the head's output, ``(..., H)``, or ``(...)`` after :meth:`select`.
    """

    R: torch.Tensor
    t: torch.Tensor
    joints: torch.Tensor

    def __post_init__(self):
        check_shape(self.R, "... 3 3", "R")
        check_shape(self.t, "... 3", "t")
        check_shape(self.joints, f"... {NUM_JOINTS}", "joints")
        lead = self.t.shape[:-1]
        if self.R.shape[:-2] != lead or self.joints.shape[:-1] != lead:
            raise ShapeError(
                f"R, t, joints: expected the same leading dims, got {tuple(self.R.shape[:-2])}, {tuple(lead)}, "
                f"{tuple(self.joints.shape[:-1])}"
            )

    def local_pose(self) -> torch.Tensor:
        """Poses ``(..., 27)`` with the palm at the origin, unrotated, and these joint angles."""
        return torch.cat([self.joints.new_zeros(*self.joints.shape[:-1], NUM_PALM), self.joints], -1)

    def world_pose(self, mu: torch.Tensor | None = None, A: torch.Tensor | None = None) -> torch.Tensor:
        """Poses ``(..., 27)`` in the world, for a working frame ``p = A q + mu`` (``mu (..., 3)``,
        ``A (..., 3, 3)``, e.g. from :func:`torchhand.nn.canonical_frame`; leading dims broadcast against the
        hypotheses'; None: the identity): palm centre ``mu + A t``, palm rotation ``so3.log(A R)``, the joints.

        For ``(B, H)`` hypotheses pass ``mu[:, None]`` and ``A[:, None]``, or :meth:`select` one first.
        """
        R, t = self.R, self.t
        if A is not None:
            check_tensor(A, "... 3 3", "A", finite=False)
            R, t = A @ R, (A @ t[..., None])[..., 0]
        if mu is not None:
            check_tensor(mu, "... 3", "mu", finite=False)
            t = mu + t
        parts = (t, so3.log(R), self.joints)
        lead = torch.broadcast_shapes(*(p.shape[:-1] for p in parts))
        return torch.cat([p.expand(*lead, p.shape[-1]) for p in parts], -1)

    def select(self, index: torch.Tensor) -> PoseHypotheses:
        """One hypothesis per sample: ``index (...)`` (long) into the last leading dim of ``(..., H)``
        hypotheses; returns hypotheses with leading dims ``(...)``. Differentiable in the picked values."""
        lead = self.t.shape[:-2]
        if not isinstance(index, torch.Tensor) or index.shape != lead or index.dtype != torch.long:
            got = (tuple(index.shape), index.dtype) if isinstance(index, torch.Tensor) else type(index).__name__
            raise ShapeError(f"index: expected a long tensor of shape {tuple(lead)}, got {got}")
        i = index[..., None, None]

        def pick(x: torch.Tensor) -> torch.Tensor:
            tail = x.shape[len(lead) + 1 :]
            j = i.reshape(*i.shape[: len(lead) + 1], *(1,) * len(tail)).expand(*lead, 1, *tail)
            return torch.gather(x, len(lead), j).squeeze(len(lead))

        return PoseHypotheses(pick(self.R), pick(self.t), pick(self.joints))


def bounded_joints(logits: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """Joint angles ``lower + (upper - lower) * sigmoid(logits)``, ``(..., 21)``, always within
    ``[lower, upper]`` (``(21,)`` each, ``lower < upper``; clamped against rounding where the sigmoid saturates,
    which leaves every other value as it is). The gradient is finite everywhere (zero where saturated)."""
    check_tensor(logits, f"... {NUM_JOINTS}", "logits", finite=False)
    joints = lower + (upper - lower) * torch.sigmoid(logits)
    return joints.clamp(lower, upper)


def bounded_logits(
    joints: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, margin: float = 0.02
) -> torch.Tensor:
    """The logits ``(..., 21)`` of joint angles ``joints (..., 21)``: the inverse of :func:`bounded_joints`, with the
    joints' relative position in the range clamped to ``[margin, 1 - margin]`` (a start the sigmoid can leave)."""
    check_tensor(joints, f"... {NUM_JOINTS}", "joints", finite=False)
    u = ((joints - lower) / (upper - lower)).clamp(margin, 1 - margin)
    return torch.log(u / (1 - u))


def decode_pose(
    raw: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, translation_scale: float = 0.05
) -> PoseHypotheses:
    """:class:`PoseHypotheses` with leading dims ``(...)`` from raw outputs ``raw (..., 30)`` (rotation 6D, palm
    centre / ``translation_scale``, joint logits) and the joint limits ``lower``, ``upper`` ``(21,)``.

    Raises:
        ShapeError, DTypeError: unless ``raw`` is a floating-point tensor of shape ``(..., 30)``.
    """
    check_tensor(raw, f"... {HEAD_OUTPUTS}", "raw", finite=False)
    joints = bounded_joints(raw[..., 9:], lower, upper)
    return PoseHypotheses(rotation_6d_to_matrix(raw[..., :6]), raw[..., 6:9] * translation_scale, joints)


class PoseHead(nn.Module):
    """A linear layer from features ``(..., F)`` to ``hypotheses`` poses within ``model``'s joint limits.

    Args:
        model: the hand; its joint limits (``model.lower``, ``model.upper`` of the 21 joints) become buffers.
        in_features: F.
        hypotheses: H, poses per sample.
        translation_scale: metres per unit of the palm-centre outputs.
        start_joints: ``(21,)`` or ``(H, 21)`` joint angles the untrained head predicts (e.g. the pose prior's
            mean; None: the middle of the limits).
        start_rotations: ``(3, 3)`` or ``(H, 3, 3)`` palm rotations the untrained head predicts (None: identity);
            the start palm centre is the origin.
        start_scale: the layer's default random weights are multiplied by it, so that the start is nearly the
            same for every input.
        device, dtype: of the layer and the buffers (as ``nn.Linear``'s).

    ``forward(features)`` returns :class:`PoseHypotheses` with leading dims ``(..., H)``.
    """

    def __init__(
        self,
        model: HandModel,
        in_features: int,
        hypotheses: int = 1,
        translation_scale: float = 0.05,
        start_joints: torch.Tensor | None = None,
        start_rotations: torch.Tensor | None = None,
        start_scale: float = 0.01,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ):
        super().__init__()
        if not isinstance(model, HandModel):
            raise TorchhandError(f"model: expected a HandModel, got {type(model).__name__}")
        for name, v in (("in_features", in_features), ("hypotheses", hypotheses)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise TorchhandError(f"{name}: expected a positive int, got {v!r}")
        self.in_features, self.hypotheses, self.translation_scale = in_features, hypotheses, float(translation_scale)
        self.linear = nn.Linear(in_features, hypotheses * HEAD_OUTPUTS, device=device, dtype=dtype)
        like = self.linear.weight
        lower = model.lower[JOINTS].detach().to(like.device, like.dtype).clone()
        upper = model.upper[JOINTS].detach().to(like.device, like.dtype).clone()
        self.register_buffer("lower", lower)
        self.register_buffer("upper", upper)
        if start_joints is None:
            q0 = (lower + upper) / 2
        else:
            check_tensor(start_joints, f"... {NUM_JOINTS}", "start_joints")
            q0 = start_joints.detach().to(like.device, like.dtype)
        if start_rotations is None:
            R0 = torch.eye(3, device=like.device, dtype=like.dtype)
        else:
            check_tensor(start_rotations, "... 3 3", "start_rotations")
            R0 = start_rotations.detach().to(like.device, like.dtype)
        for name, x, k in (("start_joints", q0, 1), ("start_rotations", R0, 2)):
            if x.dim() > k + 1 or (x.dim() == k + 1 and x.shape[0] != hypotheses):
                raise ShapeError(
                    f"{name}: expected one for all or one per hypothesis ({hypotheses}), got {tuple(x.shape)}"
                )
        q0, R0 = q0.expand(hypotheses, NUM_JOINTS), R0.expand(hypotheses, 3, 3)
        logits = bounded_logits(q0, lower, upper)
        bias = [torch.cat([matrix_to_rotation_6d(R0[h]), like.new_zeros(3), logits[h]]) for h in range(hypotheses)]
        with torch.no_grad():
            self.linear.weight.mul_(start_scale)
            self.linear.bias.copy_(torch.cat(bias))

    def forward(self, features: torch.Tensor) -> PoseHypotheses:
        """``features (..., F)`` -> :class:`PoseHypotheses` with leading dims ``(..., H)``."""
        check_tensor(features, f"... {self.in_features}", "features", finite=False)
        raw = self.linear(features).reshape(*features.shape[:-1], self.hypotheses, HEAD_OUTPUTS)
        return decode_pose(raw, self.lower, self.upper, self.translation_scale)

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, hypotheses={self.hypotheses}, translation_scale={self.translation_scale}"
        )
