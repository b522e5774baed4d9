"""Accuracy metrics of estimated hand poses against ground truth: pure functions on tensors.

Units: inputs in metres and radians, like the rest of the package; :func:`summarize` reports millimetres and
degrees. Shapes: F frames (any leading dims flattened), J = 21 keypoints, D = 27 pose parameters, M thresholds.

- :func:`keypoint_errors`: Euclidean error of every keypoint ``(..., 21)``.
- :func:`mean_keypoint_error`: the per-frame mean over the 21 keypoints ``(...)``.
- :func:`joint_angle_errors`: absolute differences of the 21 joint angles ``(..., 21)``.
- :func:`worst_keypoint_curve`: the field's curve, the fraction of frames whose *worst* keypoint error is at most
  each threshold, and its normalised area (AUC).
- :func:`failure_rate`: the fraction of frames whose mean keypoint error exceeds a threshold.
- :func:`summarize`: all of the above as a JSON-ready dict; frames without voxels (``empty``) are left out and
  counted, frames with too few (``sparse``) counted.

:func:`mean_keypoint_error` is the package's one mean keypoint error: the CLI, the demo, the evaluation and the
benchmarks all call it. :data:`PAPER_SECONDS_PER_FRAME` is the paper's speed, the reference of every speed-up.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from torchhand.errors import ShapeError, TorchhandError, check_tensor
from torchhand.layout import JOINT_NAMES, JOINTS, KEYPOINT_NAMES, NUM_JOINTS, NUM_KEYPOINTS, NUM_PARAMS

__all__ = [
    "Curve",
    "DEFAULT_THRESHOLDS",
    "keypoint_errors",
    "mean_keypoint_error",
    "joint_angle_errors",
    "worst_keypoint_curve",
    "failure_rate",
    "joint_angle_summary",
    "summarize",
    "PAPER_SECONDS_PER_FRAME",
]

#: the paper's tracking time per frame (s; Matlab on a Pentium 4), the reference of every "x paper speed"
PAPER_SECONDS_PER_FRAME = 6.46

#: thresholds of the worst-keypoint curve: 0 to 50 mm in 1 mm steps (metres)
DEFAULT_THRESHOLDS = tuple(i * 1e-3 for i in range(51))


class Curve(NamedTuple):
    """The worst-keypoint curve: ``thresholds (M,)`` metres, ``fractions (M,)`` in [0, 1], ``auc`` in [0, 1]."""

    thresholds: torch.Tensor
    fractions: torch.Tensor
    auc: float


def _pair(pred: torch.Tensor, true: torch.Tensor, spec: str, names: tuple[str, str]) -> None:
    check_tensor(pred, spec, names[0])
    check_tensor(true, spec, names[1])
    if pred.shape != true.shape:
        raise ShapeError(f"{names[1]}: expected shape {tuple(pred.shape)} like {names[0]}, got {tuple(true.shape)}")


def _common(pred: torch.Tensor, true: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Both on ``pred``'s device, in the wider of the two dtypes."""
    dt = torch.promote_types(pred.dtype, true.dtype)
    return pred.to(dt), true.to(pred.device, dt)


def keypoint_errors(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """Euclidean distance of each keypoint: ``pred, true (..., 21, 3)`` -> ``(..., 21)`` (metres)."""
    _pair(pred, true, f"... {NUM_KEYPOINTS} 3", ("pred", "true"))
    pred, true = _common(pred, true)
    return torch.linalg.vector_norm(pred - true, dim=-1)


def mean_keypoint_error(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """Mean over the 21 keypoints of each frame: ``pred, true (..., 21, 3)`` -> ``(...)`` (metres).

    ``.mean()`` of the result is the mean keypoint error over all frames (every frame has 21 keypoints).
    """
    return keypoint_errors(pred, true).mean(-1)


def joint_angle_errors(pred_pose: torch.Tensor, true_pose: torch.Tensor) -> torch.Tensor:
    """Absolute joint-angle differences over the 21 joints: ``pred_pose, true_pose (..., 27)`` -> ``(..., 21)``.

    Radians, in :data:`torchhand.layout.JOINT_NAMES` order (pose entries ``JOINTS``, 6 to 26). Joint angles live within
    their limits (less than a turn), so the plain difference is the angle between them; the palm is left out.
    """
    _pair(pred_pose, true_pose, f"... {NUM_PARAMS}", ("pred_pose", "true_pose"))
    pred_pose, true_pose = _common(pred_pose, true_pose)
    return (pred_pose[..., JOINTS] - true_pose[..., JOINTS]).abs()


def _thresholds(thresholds, like: torch.Tensor) -> torch.Tensor:
    t = DEFAULT_THRESHOLDS if thresholds is None else thresholds
    t = t if isinstance(t, torch.Tensor) else torch.as_tensor(t, dtype=torch.float64)  # no float32 rounding
    t = t.to(like.device, torch.float64)
    if t.ndim != 1 or t.numel() < 2:
        raise ShapeError(f"thresholds: expected shape (M,) with M >= 2, got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()) or not bool((t[1:] > t[:-1]).all()):
        raise TorchhandError("thresholds: expected finite, strictly increasing values")
    return t


def worst_keypoint_curve(errors: torch.Tensor, thresholds=None) -> Curve:
    """Fraction of frames whose worst keypoint error is at most each threshold, and the curve's normalised area.

    Args:
        errors: ``(F, 21)`` keypoint errors in metres (any leading dims are flattened into frames).
        thresholds: ``(M,)`` strictly increasing, metres; default :data:`DEFAULT_THRESHOLDS` (0 to 50 mm).

    Returns:
        :class:`Curve` with ``fractions[i] = mean_f [max_j errors[f, j] <= thresholds[i]]`` and ``auc`` the
        trapezoidal area under the curve divided by ``thresholds[-1] - thresholds[0]`` (in [0, 1]; 1 = every
        frame's worst keypoint within the smallest threshold). With no frames, fractions and auc are 0.
    """
    check_tensor(errors, f"... {NUM_KEYPOINTS}", "errors")
    t = _thresholds(thresholds, errors)
    worst = errors.reshape(-1, NUM_KEYPOINTS).to(t.dtype).amax(-1)  # (F,)
    if worst.numel() == 0:
        fractions = torch.zeros_like(t)
    else:
        fractions = (worst[None, :] <= t[:, None]).to(t.dtype).mean(-1)
    area = torch.trapezoid(fractions, t) / (t[-1] - t[0])
    return Curve(t, fractions, float(area))


def failure_rate(errors: torch.Tensor, threshold: float = 0.020) -> float:
    """Fraction of frames whose mean keypoint error exceeds ``threshold`` (metres, default 20 mm).

    ``errors``: ``(F, 21)`` keypoint errors in metres (leading dims flattened). With no frames, 0.
    """
    check_tensor(errors, f"... {NUM_KEYPOINTS}", "errors")
    frame = errors.reshape(-1, NUM_KEYPOINTS).mean(-1)
    if frame.numel() == 0:
        return 0.0
    return float((frame > threshold).to(torch.float64).mean())


def joint_angle_summary(
    pred_pose: torch.Tensor, true_pose: torch.Tensor, names: tuple[str, ...] = JOINT_NAMES
) -> dict[str, object]:
    """Mean absolute joint-angle error in degrees per joint (by name) and over all joints and frames.

    ``pred_pose, true_pose (F, 27)`` (leading dims flattened). Returns
    ``{"mean_deg": float, "per_joint_deg": {name: float}}``.
    """
    err = joint_angle_errors(pred_pose, true_pose).reshape(-1, NUM_JOINTS).to(torch.float64)
    if len(names) != NUM_JOINTS:
        raise ShapeError(f"names: expected {NUM_JOINTS} joint names, got {len(names)}")
    if err.shape[0] == 0:
        return {"mean_deg": 0.0, "per_joint_deg": dict.fromkeys(names, 0.0)}
    per = torch.rad2deg(err.mean(0)).tolist()
    return {"mean_deg": float(torch.rad2deg(err.mean())), "per_joint_deg": dict(zip(names, per))}


def summarize(
    pred_keypoints: torch.Tensor,
    true_keypoints: torch.Tensor,
    pred_pose: torch.Tensor | None = None,
    true_pose: torch.Tensor | None = None,
    thresholds=None,
    failure_threshold: float = 0.020,
    empty: torch.Tensor | None = None,
    sparse: torch.Tensor | None = None,
) -> dict[str, object]:
    """Every metric of one set of frames as a JSON-ready dict (millimetres, degrees).

    Args:
        pred_keypoints, true_keypoints: ``(F, 21, 3)`` metres (leading dims flattened into frames).
        pred_pose, true_pose: ``(F, 27)``, optional (both or neither): adds the joint-angle errors.
        thresholds: of the worst-keypoint curve (metres), default 0 to 50 mm.
        failure_threshold: a frame fails when its mean keypoint error exceeds this (metres).
        empty: ``(F,)`` bool, optional: frames without voxels. They hold no estimate (the tracker kept the previous
            pose), so they are left out of every error statistic and only counted.
        sparse: ``(F,)`` bool, optional: frames with far fewer voxels than the hand predicts; counted (their pose,
            kept from the previous frame, is scored like any other).

    Returns:
        ``frames`` (F, all of them), ``scored_frames`` (those not empty), ``empty_frames``, ``sparse_frames``;
        over the scored frames: ``mean_mm`` (mean keypoint error over all keypoints and frames), ``median_mm`` and
        ``worst_frame_mm`` (median and maximum over frames of the per-frame mean), ``max_mm`` (the largest
        single keypoint error); ``per_keypoint_mm`` {keypoint name: mean}; ``curve`` {``thresholds_mm``,
        ``fractions``} and ``auc`` (:func:`worst_keypoint_curve`); ``failure_rate`` and ``failure_threshold_mm``;
        ``joint_angles`` (:func:`joint_angle_summary`) or None without poses. With no frame to score (none given,
        or all empty) every one of these numbers is None: nothing was measured.
    """
    err = keypoint_errors(pred_keypoints, true_keypoints).reshape(-1, NUM_KEYPOINTS).to(torch.float64)
    if (pred_pose is None) != (true_pose is None):
        raise TorchhandError("summarize: give both pred_pose and true_pose, or neither")
    F = err.shape[0]
    flags = {}
    for name, x in (("empty", empty), ("sparse", sparse)):
        if x is None:
            flags[name] = torch.zeros(F, dtype=torch.bool, device=err.device)
            continue
        if not isinstance(x, torch.Tensor) or x.dtype != torch.bool or x.numel() != F:
            got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ShapeError(f"{name}: expected a bool tensor of {F} frames like the keypoints, got {got}")
        flags[name] = x.reshape(F).to(err.device)
    keep = ~flags["empty"]
    n_scored = int(keep.sum())
    err = err[keep]
    frame = err.mean(-1)
    curve = worst_keypoint_curve(err, thresholds)
    mm = 1e3
    scored = n_scored > 0

    def value(stat) -> float | None:  # a statistic of the scored frames, in mm; None without any
        return float(stat()) * mm if scored else None

    out: dict[str, object] = {
        "frames": F,
        "scored_frames": n_scored,
        "empty_frames": F - n_scored,
        "sparse_frames": int(flags["sparse"].sum()),
        "mean_mm": value(err.mean),
        "median_mm": value(frame.median),
        "worst_frame_mm": value(frame.max),
        "max_mm": value(err.max),
        "per_keypoint_mm": dict(zip(KEYPOINT_NAMES, (err.mean(0) * mm).tolist() if scored else [None] * NUM_KEYPOINTS)),
        "curve": {
            "thresholds_mm": (curve.thresholds * mm).tolist(),
            "fractions": curve.fractions.tolist() if scored else [None] * curve.fractions.numel(),
        },
        "auc": curve.auc if scored else None,
        "failure_rate": failure_rate(err, failure_threshold) if scored else None,
        "failure_threshold_mm": failure_threshold * mm,
        "joint_angles": None,
    }
    if pred_pose is not None:
        n = pred_pose.numel() // NUM_PARAMS
        if n != F:
            raise ShapeError(f"pred_pose: expected {F} frames like the keypoints, got {n}")
        _pair(pred_pose, true_pose, f"... {NUM_PARAMS}", ("pred_pose", "true_pose"))
        if scored:
            pp, tp = pred_pose.reshape(F, NUM_PARAMS), true_pose.reshape(F, NUM_PARAMS)
            out["joint_angles"] = joint_angle_summary(pp[keep.to(pp.device)], tp[keep.to(tp.device)])
        else:
            out["joint_angles"] = {"mean_deg": None, "per_joint_deg": dict.fromkeys(JOINT_NAMES)}
    return out
