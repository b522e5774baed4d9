"""Inverse kinematics: poses from keypoints, as plain functions of a :class:`~torchhand.hand.model.HandModel`.

:func:`fit_keypoints` (damped Gauss-Newton with joint limits), :func:`place_palm` (the rigid palm alignment it
starts from) and :func:`keypoint_scale_and_side` (how a keypoint set compares with the model's hand: the unit and
side checks of :func:`fit_keypoints`). ``HandModel.fit_keypoints``, ``place_palm`` and
``keypoint_scale_and_side`` are these functions as methods.

Shapes: B keypoint sets (any leading dims ``...`` where stated), J = 21 keypoints, D = 27 pose parameters.
"""

from __future__ import annotations

import os
import sys
import warnings

import torch
from torch import nn

from torchhand import so3
from torchhand.errors import (
    DTypeError,
    ModelError,
    TorchhandWarning,
    check_same_device,
    check_tensor,
    value_checks_enabled,
)
from torchhand.hand.state import retract_pose
from torchhand.layout import JOINTS, NUM_KEYPOINTS, NUM_PARAMS, PALM, PALM_KEYPOINTS, PALM_R, PALM_T
from torchhand.solver import SolverInfo, gauss_newton

__all__ = [
    "IK_COMPACT_FRACTION",
    "KEYPOINT_SCALE_RANGE",
    "check_keypoint_sets",
    "fit_keypoints",
    "keypoint_scale_and_side",
    "place_palm",
]

#: :func:`fit_keypoints` compacts its batch once fewer than this fraction of it is still iterating
IK_COMPACT_FRACTION = 0.5

#: the bone-length ratios (keypoints over model) :func:`fit_keypoints` accepts
KEYPOINT_SCALE_RANGE = (0.5, 2.0)

#: this folder: a warning of a check points at the first caller outside it (the user's line)
_HAND_DIR = os.path.dirname(os.path.abspath(__file__))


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


def _caller_stacklevel() -> int:
    """The ``warnings.warn`` stacklevel, counted from the function that calls this one, of the first frame
    outside ``torchhand/hand/``: the user's call, whether it came through ``HandModel.fit_keypoints`` or
    :func:`fit_keypoints` (Python 3.12's ``skip_file_prefixes``, by hand)."""
    frame, level = sys._getframe(1), 1
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(_HAND_DIR + os.sep):
        frame, level = frame.f_back, level + 1
    return level


def _report(n: int, total: int, message: str) -> None:
    """A failed input check on ``n`` of ``total`` sets: an error when it is most of them, else a warning."""
    if 2 * n > total:
        raise ModelError(message)
    warnings.warn(f"{message}; all sets are fitted", TorchhandWarning, stacklevel=_caller_stacklevel())


def place_palm(model: nn.Module, keypoints: torch.Tensor, pose: torch.Tensor | None = None) -> torch.Tensor:
    """Pose ``(B, 27)`` of ``model`` whose palm is rigidly aligned (Kabsch) to the palm keypoints of
    ``keypoints (B, 21, 3)``.

    Joint angles come from ``pose (B, 27)`` (default: the rest pose) and are kept.
    """
    B = keypoints.shape[0]
    pose = model.rest_pose(B) if pose is None else pose.clone()
    zero_palm = torch.cat([torch.zeros_like(pose[:, PALM]), pose[:, JOINTS]], -1)
    src = model.state(zero_palm, check=False).keypoints[:, PALM_KEYPOINTS]
    R, t = so3.kabsch(src, keypoints[:, PALM_KEYPOINTS])
    pose[:, PALM_T] = t
    pose[:, PALM_R] = so3.log(R)
    return pose


def keypoint_scale_and_side(model: nn.Module, keypoints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """How keypoints ``(..., 21, 3)`` compare with the hand of ``model``: their ``scale (...)`` and ``side (...)``.

    ``scale``: the median over the 20 bones that no pose changes (wrist to each digit's base, then along
    each digit) of the bone's length over the model's (1 for this hand, about 1000 for keypoints in
    millimetres). ``side``: the signed distance of the thumb's CMC and MCP keypoints from the palm plane
    (wrist, index and little MCP, oriented by the cross product of the two palm edges), over the model's
    own at rest: about +2 (from +0.5 to +3) for a hand of the model's side, the negative for its mirror
    image (NaN for degenerate sets).
    """
    check_tensor(keypoints, f"... {NUM_KEYPOINTS} 3", "keypoints")
    check_same_device(keypoints, model.lower, names=("keypoints", "model"))
    rest = model.state(model.rest_pose(), check=False).keypoints.to(keypoints.dtype)
    a, b = _BONES
    length = (keypoints[..., b, :] - keypoints[..., a, :]).norm(dim=-1)
    scale = (length / (rest[b] - rest[a]).norm(dim=-1)).median(-1).values
    return scale, _thumb_offset(keypoints) / _thumb_offset(rest)


def check_keypoint_sets(model: nn.Module, keypoints: torch.Tensor) -> None:
    """The scale and side checks of :func:`fit_keypoints` on ``keypoints (B, 21, 3)``. They read the data (a
    host sync on a GPU): :func:`fit_keypoints` runs them while :func:`~torchhand.errors.value_checks_enabled`.

    Raises:
        ModelError: more than half of the sets fail a check. Fewer: a :class:`~torchhand.errors.TorchhandWarning`
        with their count.
    """
    scale, side = keypoint_scale_and_side(model, keypoints)
    bad_scale = ~((scale >= KEYPOINT_SCALE_RANGE[0]) & (scale <= KEYPOINT_SCALE_RANGE[1]))  # NaN too
    mirrored = ~bad_scale & (side < -0.5)
    B = keypoints.shape[0]
    other = "left" if model.side == "right" else "right"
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
            f"keypoints: {n} of {B} sets are the mirror image of the model's {model.side} hand (the thumb lies on "
            f"the other side of the palm): keypoints of a {other} hand? (HandModel(side={other!r}))",
        )


def fit_keypoints(
    model: nn.Module,
    keypoints: torch.Tensor,
    init: torch.Tensor | None = None,
    weights: torch.Tensor | None = None,
    max_iters: int = 100,
    tolerance: float = 1e-5,
    return_info: bool = False,
    rtol: float = 1e-4,
    step_tol: float = 1e-6,
) -> torch.Tensor | tuple[torch.Tensor, SolverInfo]:
    """Batched inverse kinematics: the in-limit pose of ``model`` whose keypoints best match ``keypoints
    (..., 21, 3)``.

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
    :func:`keypoint_scale_and_side`: a set whose bones are not 0.5x to 2x the model's (keypoints in
    millimetres are 1000x) or that is the mirror image of the model's hand (the other side's keypoints).
    When more than half of the sets fail a check, that is a :class:`~torchhand.errors.ModelError` (the whole
    input is of the wrong unit or side); when fewer do, a :class:`~torchhand.errors.TorchhandWarning` with
    their count, and all are fitted.

    Returns ``pose (..., 27)`` (and a :class:`~torchhand.solver.SolverInfo` with ``return_info``).
    """
    check_tensor(keypoints, f"... {NUM_KEYPOINTS} 3", "keypoints")
    lead = keypoints.shape[:-2]
    target = keypoints.reshape(-1, NUM_KEYPOINTS, 3)
    if target.dtype != model.dtype:
        raise DTypeError(f"keypoints: expected {model.dtype} like the model, got {target.dtype}")
    check_same_device(target, model.lower, names=("keypoints", "model"))
    B = target.shape[0]
    if B and value_checks_enabled():
        check_keypoint_sets(model, target)
    # near the origin: an exact shift (zero within half a metre of it), added back to the palm at the end
    offset = target.mean(1).round()  # (B, 3)
    target = target - offset[:, None]
    if init is None:
        x0 = place_palm(model, target)
    else:
        model._check_pose(init)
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
        st = model.state(x, "keypoints", check=False)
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
        model.lower,
        model.upper,
        max_iters=max_iters,
        cost_tol=cost_tol,
        rtol=rtol,
        step_tol=step_tol,
        compact_fraction=IK_COMPACT_FRACTION,
    )
    pose[:, PALM_T] = pose[:, PALM_T] + offset
    pose = pose.reshape(*lead, NUM_PARAMS)
    return (pose, info) if return_info else pose
