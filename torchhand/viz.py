"""Figures of tracking results, written as PNG files with matplotlib's Agg renderer (headless).

No ``pyplot``: every figure is a ``matplotlib.figure.Figure`` on its own Agg canvas, so importing this module
never changes the backend of an interactive session. Each function takes tensors (or numpy arrays) and an output
path, writes the PNG atomically (a temporary file beside the target, renamed onto it) and returns the path.

- :func:`plot_ellipsoids`: the paper's figure 4, voxels as light dots with the estimated segment ellipsoids.
- :func:`plot_joint_angles`: the paper's figure 5, true (dotted) and estimated (solid) joint angles over time.
- :func:`plot_error_over_time`, :func:`plot_curve` (the worst-keypoint curve), :func:`plot_success`
  (success rate against the size of a perturbation of the start, a convergence basin).
- :func:`log_frame`, :func:`log_result`: the same quantities logged to a rerun recording (the optional extra
  ``torchhand[view]``; rerun is imported inside these functions only, so this module imports without it), for
  training loops, notebooks and ``torchhand view`` (:mod:`torchhand.view`).

Positions are drawn in millimetres and angles in degrees; inputs are in metres and radians.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from torchhand.atomic import atomic_path
from torchhand.errors import ShapeError, TorchhandError, check_shape
from torchhand.layout import JOINT_NAMES, JOINTS, NUM_JOINTS, NUM_KEYPOINTS, NUM_PARAMS, NUM_SEGMENTS, SEGMENT_NAMES

__all__ = [
    "MIDDLE_RING_JOINTS",
    "plot_ellipsoids",
    "plot_joint_angles",
    "plot_error_over_time",
    "plot_curve",
    "plot_success",
    "new_figure",
    "save_figure",
    "SKELETON",
    "ViewUnavailable",
    "import_rerun",
    "log_frame",
    "log_result",
]

#: indices (into the 21 joints) of the middle and ring fingers' joints: the joints of the paper's figure 5
MIDDLE_RING_JOINTS = tuple(i for i, n in enumerate(JOINT_NAMES) if n.startswith(("middle_", "ring_")))


def _np(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        x = x.double() if x.is_floating_point() else x
        return x.numpy()
    try:
        return np.asarray(x)
    except (TypeError, ValueError) as e:
        raise TorchhandError(f"{name}: expected a tensor or an array, got {type(x).__name__}") from e


def new_figure(width: float, height: float) -> Figure:
    """A matplotlib ``Figure`` of ``width x height`` inches on its own Agg canvas: no pyplot, no global backend."""
    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | os.PathLike) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically (temporary file, then rename); returns the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def _finish(fig: Figure, ax, path, xlabel: str, ylabel: str, title: str | None, legend_loc: str = "best") -> Path:
    """Labels, grid, title and legend of a one-axes line plot, then save it."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8, loc=legend_loc)
    fig.tight_layout()
    return save_figure(fig, path)


def _per_frame(x, name: str, spec: str) -> list[np.ndarray]:
    """A list of per-frame arrays of shape ``spec`` (e.g. ``"N 3"``) from a list, one frame or a stack ``(T spec)``."""
    if isinstance(x, (list, tuple)):
        out = [_np(v, f"{name}[{i}]") for i, v in enumerate(x)]
        for i, a in enumerate(out):
            check_shape(a, spec, f"{name}[{i}]")
        return out
    a = _np(x, name)
    frame = spec.split()
    if a.ndim == len(frame) + 1:
        check_shape(a, ["T", *frame], name)
        return list(a)
    check_shape(a, frame, f"{name} (one frame, or T frames)")
    return [a]


# ------------------------------------------------------------------------------------------ ellipsoids
def _ellipsoid(mean: np.ndarray, cov: np.ndarray, sigma: float, n: int = 14):
    """Surface grid ``(n, n//2+1)`` x 3 of the ``sigma`` ellipsoid of a Gaussian."""
    lam, U = np.linalg.eigh(0.5 * (cov + cov.T))
    A = U * (sigma * np.sqrt(np.clip(lam, 0.0, None)))[None, :]
    u = np.linspace(0.0, 2.0 * math.pi, n)
    v = np.linspace(0.0, math.pi, n // 2 + 1)
    sphere = np.stack(
        [np.outer(np.cos(u), np.sin(v)), np.outer(np.sin(u), np.sin(v)), np.outer(np.ones_like(u), np.cos(v))]
    )
    pts = np.einsum("ij,jab->iab", A, sphere) + mean[:, None, None]
    return pts[0], pts[1], pts[2]


def plot_ellipsoids(
    points,
    mask,
    means,
    covariances,
    path: str | os.PathLike,
    frames: Sequence[int] | None = None,
    titles: Sequence[str] | None = None,
    sigma: float = 2.0,
    max_points: int = 4000,
    columns: int = 3,
) -> Path:
    """The paper's figure 4: for several frames, the voxels as light dots and the segment ellipsoids.

    Args:
        points: ``(N, 3)`` one frame, ``(T, N, 3)`` or a list of ``(N_t, 3)``, metres.
        mask: ``(N,)``, ``(T, N)``, a list of ``(N_t,)`` bool, or None (every point is real).
        means: ``(K, 3)`` or ``(T, K, 3)`` or a list; covariances ``(K, 3, 3)`` or ``(T, K, 3, 3)`` or a list:
            the estimated segment Gaussians (for example :meth:`HandModel.gaussians` of the estimates).
        path: the PNG to write.
        frames: which frames to draw (default all); titles: one per drawn frame (default ``"frame t"``).
        sigma: the ellipsoids are the ``sigma``-standard-deviation surfaces (wireframes).
        max_points: at most this many voxels are drawn per frame (an even subsample).
        columns: subplots per row.

    Returns:
        ``path``.
    """
    pts = _per_frame(points, "points", "N 3")
    mus = _per_frame(means, "means", "K 3")
    sig = _per_frame(covariances, "covariances", "K 3 3")
    if mask is None:
        msk = [np.ones(len(p), dtype=bool) for p in pts]
    else:
        msk = [m.astype(bool) for m in _per_frame(mask, "mask", "N")]
    T = len(pts)
    if not (len(msk) == len(mus) == len(sig) == T):
        raise ShapeError(
            f"expected as many frames of mask, means and covariances as of points ({T}), "
            f"got {len(msk)}, {len(mus)} and {len(sig)}"
        )
    for t in range(T):
        if msk[t].shape != pts[t].shape[:1]:
            raise ShapeError(f"mask[{t}]: expected shape {pts[t].shape[:1]} like points, got {msk[t].shape}")
        if mus[t].shape[0] != sig[t].shape[0]:
            raise ShapeError(f"covariances[{t}]: expected {mus[t].shape[0]} like means, got {sig[t].shape[0]}")
    frames = list(range(T)) if frames is None else [int(f) for f in frames]
    if not frames or any(not 0 <= f < T for f in frames):
        raise TorchhandError(f"frames: expected indices in [0, {T}), got {frames}")
    if titles is not None and len(titles) != len(frames):
        raise TorchhandError(f"titles: expected {len(frames)} titles, one per frame, got {len(titles)}")
    cols = max(1, min(columns, len(frames)))
    rows = math.ceil(len(frames) / cols)
    fig = new_figure(4.0 * cols, 4.0 * rows)
    K = max(m.shape[0] for m in mus)
    colours = [_colour(k) for k in range(K)]
    for i, t in enumerate(frames):
        ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
        p = pts[t][msk[t]] * 1e3
        if len(p) > max_points:
            p = p[np.linspace(0, len(p) - 1, max_points).astype(int)]
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=2.0, c="0.45", alpha=0.35, linewidths=0, depthshade=False)
        lo, hi = [], []
        for k in range(mus[t].shape[0]):
            x, y, z = _ellipsoid(mus[t][k] * 1e3, sig[t][k] * 1e6, sigma)
            ax.plot_wireframe(x, y, z, color=colours[k], linewidth=0.4, alpha=0.8, rstride=1, cstride=1)
            lo.append([x.min(), y.min(), z.min()])
            hi.append([x.max(), y.max(), z.max()])
        if len(p):
            lo.append(p.min(0))
            hi.append(p.max(0))
        lo, hi = np.min(lo, 0), np.max(hi, 0)
        centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1.0)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.set_xlabel("x (mm)", fontsize=7)
        ax.set_ylabel("y (mm)", fontsize=7)
        ax.set_zlabel("z (mm)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_title(titles[i] if titles is not None else f"frame {t}", fontsize=9, pad=0)
    fig.subplots_adjust(left=0.02, right=0.95, bottom=0.04, top=0.93, wspace=0.1, hspace=0.15)
    return save_figure(fig, path)


def _colour(k: int):
    """A distinct colour for segment ``k`` (tab20)."""
    import matplotlib

    return matplotlib.colormaps["tab20"](k % 20)


# ------------------------------------------------------------------------------------------ joint angles
def plot_joint_angles(
    true_pose,
    est_pose,
    path: str | os.PathLike,
    joint_indices: Sequence[int] = MIDDLE_RING_JOINTS,
    joint_names: Sequence[str] = JOINT_NAMES,
    columns: int = 4,
) -> Path:
    """The paper's figure 5: joint angles over time, true dotted and estimated solid, one subplot per joint.

    Args:
        true_pose: ``(T, 27)`` ground-truth poses (radians for the joints).
        est_pose: ``(T, 27)`` estimates, or a dict ``{label: (T, 27)}`` of several methods.
        path: the PNG to write.
        joint_indices: which joints, as indices into the 21 joints (default the middle and ring fingers').
        joint_names: the 21 joint names used as subplot titles.
        columns: subplots per row.

    Returns:
        ``path``.
    """
    truth = _np(true_pose, "true_pose")
    check_shape(truth, f"T {NUM_PARAMS}", "true_pose")
    est = dict(est_pose) if isinstance(est_pose, Mapping) else {"estimated": est_pose}
    if not est:
        raise TorchhandError("est_pose: expected at least one set of poses")
    est = {str(k): _np(v, f"est_pose[{k!r}]") for k, v in est.items()}
    for k, v in est.items():
        if v.shape != truth.shape:
            raise ShapeError(f"est_pose[{k!r}]: expected shape {truth.shape} like true_pose, got {v.shape}")
    idx = [int(j) for j in joint_indices]
    if not idx or any(not 0 <= j < NUM_JOINTS for j in idx):
        raise TorchhandError(f"joint_indices: expected indices into the {NUM_JOINTS} joints, got {idx}")
    if len(joint_names) != NUM_JOINTS:
        raise TorchhandError(f"joint_names: expected {NUM_JOINTS} names, got {len(joint_names)}")
    cols = max(1, min(columns, len(idx)))
    rows = math.ceil(len(idx) / cols)
    fig = new_figure(3.2 * cols, 2.4 * rows + 0.6)
    t = np.arange(truth.shape[0])
    for i, j in enumerate(idx):
        ax = fig.add_subplot(rows, cols, i + 1)
        ax.plot(t, np.degrees(truth[:, JOINTS][:, j]), "k:", linewidth=1.5, label="true")
        for n, (label, v) in enumerate(est.items()):
            ax.plot(t, np.degrees(v[:, JOINTS][:, j]), "-", color=f"C{n}", linewidth=1.2, label=label)
        ax.set_title(joint_names[j], fontsize=9)
        ax.tick_params(labelsize=7)
        if i % cols == 0:
            ax.set_ylabel("angle (deg)", fontsize=8)
        if i >= len(idx) - cols:
            ax.set_xlabel("frame", fontsize=8)
    handles, labels = fig.axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=len(labels), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.5 / fig.get_figheight()))
    return save_figure(fig, path)


# ------------------------------------------------------------------------------------------ lines
def _series(data: Mapping, name: str) -> dict[str, np.ndarray]:
    if not isinstance(data, Mapping) or not data:
        raise TorchhandError(f"{name}: expected a non-empty dict of label -> values")
    return {str(k): _np(v, f"{name}[{k!r}]") for k, v in data.items()}


def plot_error_over_time(
    errors: Mapping[str, object],
    path: str | os.PathLike,
    ylabel: str = "mean keypoint error (mm)",
    title: str | None = None,
) -> Path:
    """Lines of a per-frame quantity: ``errors`` is ``{label: (T,)}`` (already in the unit of ``ylabel``)."""
    series = _series(errors, "errors")
    fig = new_figure(6.4, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    for n, (label, e) in enumerate(series.items()):
        check_shape(e, "T", f"errors[{label!r}]")
        ax.plot(np.arange(len(e)), e, "-", color=f"C{n}", linewidth=1.2, label=label)
    ax.set_ylim(bottom=0)
    return _finish(fig, ax, path, "frame", ylabel, title)


def plot_curve(
    curves: Mapping[str, tuple[object, object]],
    path: str | os.PathLike,
    title: str | None = None,
    xlabel: str = "worst keypoint error threshold (mm)",
    ylabel: str = "fraction of frames",
) -> Path:
    """The worst-keypoint curve of several results: ``curves`` is ``{label: (thresholds_mm (M,), fractions (M,))}``."""
    if not isinstance(curves, Mapping) or not curves:
        raise TorchhandError("curves: expected a non-empty dict of label -> (thresholds_mm, fractions)")
    fig = new_figure(5.0, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    for n, (label, xy) in enumerate(curves.items()):
        try:
            x, y = xy
        except (TypeError, ValueError) as e:
            raise TorchhandError(f"curves[{label!r}]: expected a pair (thresholds_mm, fractions)") from e
        x, y = _np(x, f"curves[{label!r}][0]"), _np(y, f"curves[{label!r}][1]")
        sizes: dict[str, int] = {}
        check_shape(x, "M", f"curves[{label!r}][0] (thresholds)", sizes=sizes)
        check_shape(y, "M", f"curves[{label!r}][1] (fractions)", sizes=sizes)
        ax.plot(x, y, "-", color=f"C{n}", linewidth=1.5, label=str(label))
    ax.set_ylim(0, 1.02)
    return _finish(fig, ax, path, xlabel, ylabel, title, legend_loc="lower right")


def plot_success(
    perturbations,
    success: Mapping[str, object],
    path: str | os.PathLike,
    xlabel: str = "perturbation of the start",
    ylabel: str = "success rate",
    title: str | None = None,
) -> Path:
    """A convergence-basin plot: success rate ``{label: (P,)}`` in [0, 1] against ``perturbations (P,)``."""
    x = _np(perturbations, "perturbations")
    sizes = check_shape(x, "P", "perturbations")
    series = _series(success, "success")
    fig = new_figure(5.0, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    for n, (label, y) in enumerate(series.items()):
        check_shape(y, "P", f"success[{label!r}] (one per perturbation)", sizes=dict(sizes))
        ax.plot(x, y, "o-", color=f"C{n}", linewidth=1.2, markersize=4, label=label)
    ax.set_ylim(-0.02, 1.02)
    return _finish(fig, ax, path, xlabel, ylabel, title)


# ------------------------------------------------------------------------------------------ rerun
#: the hand's 20 bones as keypoint index pairs ``(parent, child)``: the wrist to each digit's first keypoint, then
#: along each digit (keypoints in :data:`torchhand.layout.KEYPOINT_NAMES` order: wrist, then 4 per digit)
SKELETON = tuple(
    pair
    for first in range(1, NUM_KEYPOINTS, 4)
    for pair in zip((0, first, first + 1, first + 2), (first, first + 1, first + 2, first + 3))
)

_RERUN_HINT = "pip install 'torchhand[view]' (rerun-sdk)"


class ViewUnavailable(TorchhandError):
    """The optional extra ``torchhand[view]`` (rerun-sdk) is not installed."""


def import_rerun():
    """The ``rerun`` module, or :class:`ViewUnavailable` with the install command when it is missing."""
    try:
        import rerun
    except ImportError:
        raise ViewUnavailable(f"rerun is not installed: {_RERUN_HINT}") from None
    return rerun


def _segment_palette() -> np.ndarray:
    """``(K + 1, 3)`` uint8 colours: the 16 segments (tab20, as in :func:`plot_ellipsoids`), then grey outliers."""
    rgb = [_colour(k)[:3] for k in range(NUM_SEGMENTS)] + [(0.6, 0.6, 0.6)]
    return (np.asarray(rgb) * 255).round().astype(np.uint8)


def log_segment_annotations(recording=None, entity: str = "world") -> None:
    """Log (static) the segment names and colours as an annotation context at ``entity``: voxel ``class_ids``
    (segment labels) and the ellipsoids of every entity below it are then named and coloured per segment."""
    rr = import_rerun()
    palette = _segment_palette()
    info = [(k, SEGMENT_NAMES[k], tuple(int(c) for c in palette[k])) for k in range(NUM_SEGMENTS)]
    info.append((NUM_SEGMENTS, "outlier", tuple(int(c) for c in palette[NUM_SEGMENTS])))
    rr.log(entity, rr.AnnotationContext(info), static=True, recording=recording)


def _quaternions_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` as ``(x, y, z, w)`` of rotation matrices ``(..., 3, 3)``."""
    m = R
    w = np.sqrt(np.clip(1.0 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2], 0.0, None)) / 2
    x = np.sqrt(np.clip(1.0 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], 0.0, None)) / 2
    y = np.sqrt(np.clip(1.0 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 0.0, None)) / 2
    z = np.sqrt(np.clip(1.0 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2], 0.0, None)) / 2
    x = np.copysign(x, m[..., 2, 1] - m[..., 1, 2])
    y = np.copysign(y, m[..., 0, 2] - m[..., 2, 0])
    z = np.copysign(z, m[..., 1, 0] - m[..., 0, 1])
    q = np.stack([x, y, z, w], -1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def ellipsoid_axes(covariances, sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes ``(..., 3)`` (``sigma`` standard deviations along the principal axes) and orientations as
    quaternions ``(..., 4)`` ``(x, y, z, w)`` of Gaussians with covariances ``(..., 3, 3)``: the ellipsoid with
    these half sizes, rotated by the quaternion, is the Gaussian's ``sigma`` surface."""
    cov = _np(covariances, "covariances")
    check_shape(cov, "... 3 3", "covariances")
    lam, U = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    U = U.copy()
    U[..., :, 2] *= np.sign(np.linalg.det(U))[..., None]  # a rotation: det +1
    return sigma * np.sqrt(np.clip(lam, 0.0, None)), _quaternions_xyzw(U)


def log_frame(
    frame: int,
    points=None,
    mask=None,
    *,
    labels=None,
    responsibilities=None,
    means=None,
    covariances=None,
    keypoints=None,
    true_keypoints=None,
    loglik=None,
    name: str = "estimate",
    truth: bool = True,
    sigma: float = 2.0,
    recording=None,
    timeline: str = "frame",
) -> None:
    """Log one frame of a fit to the active rerun recording (or ``recording``), at ``timeline = frame``.

    Every argument but ``frame`` is optional; what is given is logged (positions in metres):

    - ``points (N, 3)`` with ``mask (N,)`` -> ``world/{name}/voxels``: coloured by ``labels (N,)`` (segment 0-15,
      -1 unlabelled; as class ids of the segment annotations, :func:`log_segment_annotations`) or else by
      ``responsibilities (N, K)`` (K = 16, or 17 with the outlier last: each voxel the responsibility-weighted mix
      of the segment colours), else grey.
    - ``means (16, 3)`` and ``covariances (16, 3, 3)`` -> ``world/{name}/gaussians``: each segment's Gaussian
      as its ``sigma`` ellipsoid.
    - ``keypoints (21, 3)`` -> ``world/{name}/skeleton`` (the bones of :data:`SKELETON`) and
      ``world/{name}/keypoints``.
    - ``true_keypoints (21, 3)`` -> ``world/truth/skeleton`` (when ``truth``), and with ``keypoints`` the mean
      keypoint error in mm -> ``metrics/keypoint_error_mm/{name}``.
    - ``loglik`` (a number) -> ``metrics/loglik/{name}``.

    Raises:
        ViewUnavailable: rerun is not installed.
        ShapeError: an argument of the wrong shape (nothing of the frame is logged then).
    """
    rr = import_rerun()
    if not isinstance(name, str) or not name or "/" in name:
        raise TorchhandError(f"name: expected a non-empty entity name without '/', got {name!r}")
    sizes: dict[str, int] = {}
    logs: list[tuple[str, object]] = []
    palette = _segment_palette()
    if points is not None:
        p = _np(points, "points").astype(np.float32)
        check_shape(p, "N 3", "points", sizes=sizes)
        keep = np.ones(len(p), dtype=bool) if mask is None else _np(mask, "mask").astype(bool)
        check_shape(keep, "N", "mask", sizes=sizes)
        kwargs = {}
        if labels is not None:
            lab = _np(labels, "labels").astype(np.int64)
            check_shape(lab, "N", "labels", sizes=sizes)
            lab = lab[keep]
            kwargs["class_ids"] = np.where(lab < 0, NUM_SEGMENTS, lab).astype(np.uint16)
        elif responsibilities is not None:
            r = _np(responsibilities, "responsibilities")
            check_shape(r, "N K", "responsibilities", sizes=sizes)
            if sizes["K"] not in (NUM_SEGMENTS, NUM_SEGMENTS + 1):
                raise ShapeError(
                    f"responsibilities: expected K = {NUM_SEGMENTS} or {NUM_SEGMENTS + 1} components, got {sizes['K']}"
                )
            r = r[keep]
            mix = r @ palette[: sizes["K"]].astype(np.float64) / np.clip(r.sum(-1, keepdims=True), 1e-12, None)
            kwargs["colors"] = np.clip(mix.round(), 0, 255).astype(np.uint8)
        else:
            kwargs["colors"] = np.full((int(keep.sum()), 3), 150, dtype=np.uint8)
        logs.append((f"world/{name}/voxels", rr.Points3D(p[keep], radii=0.0012, **kwargs)))
    if (means is None) != (covariances is None):
        raise TorchhandError("means and covariances: expected both or neither")
    if means is not None:
        mu = _np(means, "means")
        check_shape(mu, "K 3", "means", sizes=sizes)
        cov = _np(covariances, "covariances")
        check_shape(cov, "K 3 3", "covariances", sizes=sizes)
        half, quat = ellipsoid_axes(cov, sigma)
        ell = rr.Ellipsoids3D(
            centers=mu, half_sizes=half, quaternions=quat, class_ids=np.arange(len(mu)) % NUM_SEGMENTS,
            line_radii=0.0003,
        )  # fmt: skip
        logs.append((f"world/{name}/gaussians", ell))
    kp = tk = None
    if keypoints is not None:
        kp = _np(keypoints, "keypoints")
        check_shape(kp, f"{NUM_KEYPOINTS} 3", "keypoints")
        logs.append((f"world/{name}/skeleton", rr.LineStrips3D(kp[np.asarray(SKELETON)], radii=0.0015)))
        logs.append((f"world/{name}/keypoints", rr.Points3D(kp, radii=0.0025)))
    if true_keypoints is not None:
        tk = _np(true_keypoints, "true_keypoints")
        check_shape(tk, f"{NUM_KEYPOINTS} 3", "true_keypoints")
        if truth:
            bones = tk[np.asarray(SKELETON)]
            logs.append(("world/truth/skeleton", rr.LineStrips3D(bones, radii=0.001, colors=(40, 40, 40))))
    if kp is not None and tk is not None:
        err = float(np.linalg.norm(kp - tk, axis=-1).mean()) * 1e3
        logs.append((f"metrics/keypoint_error_mm/{name}", rr.Scalars(err)))
    if loglik is not None:
        ll = float(_np(loglik, "loglik"))
        if math.isfinite(ll):
            logs.append((f"metrics/loglik/{name}", rr.Scalars(ll)))
    rr.set_time(timeline, sequence=int(frame), recording=recording)
    for entity, archetype in logs:
        rr.log(entity, archetype, recording=recording)


def _result_fields(result) -> dict[str, np.ndarray]:
    """``pose (T, 27)``, ``keypoints (T, 21, 3)`` and ``loglik (T,)`` (and ``empty (T,)`` when present) of a
    :class:`~torchhand.estimate.TrackResult` of one sequence (``S = 1``) or a :func:`~torchhand.data.read_result`
    dict."""
    get = result.get if isinstance(result, Mapping) else (lambda k: getattr(result, k, None))
    out = {}
    for k, spec in (("pose", f"T {NUM_PARAMS}"), ("keypoints", f"T {NUM_KEYPOINTS} 3"), ("loglik", "T"),
                    ("empty", "T")):  # fmt: skip
        v = get(k)
        if v is None:
            if k == "empty":
                continue
            raise TorchhandError(f"result: expected a {k!r} field (a TrackResult or a read_result dict)")
        a = _np(v, f"result.{k}")
        if a.ndim == len(spec.split()) + 1:  # a TrackResult: the sequence axis first
            if a.shape[0] != 1:
                raise ShapeError(
                    f"result.{k}: expected one sequence (S = 1, e.g. TrackResult.sequence(s)), got {a.shape}"
                )
            a = a[0]
        out[k] = a
    sizes: dict[str, int] = {}
    for k, spec in (("pose", f"T {NUM_PARAMS}"), ("keypoints", f"T {NUM_KEYPOINTS} 3"), ("loglik", "T"),
                    ("empty", "T")):  # fmt: skip
        if k in out:
            check_shape(out[k], spec, f"result.{k}", sizes=sizes)
    return out


def log_result(
    result,
    model,
    points=None,
    mask=None,
    *,
    labels=None,
    true_keypoints=None,
    frames: Sequence[int] | None = None,
    name: str = "estimate",
    truth: bool = True,
    sigma: float = 2.0,
    recording=None,
    timeline: str = "frame",
) -> int:
    """Log every frame of one tracked sequence with :func:`log_frame`; returns the number of frames logged.

    Args:
        result: a :class:`~torchhand.estimate.TrackResult` of one sequence (``S = 1``, e.g. ``track(...).sequence(0)``)
            or a :func:`~torchhand.data.read_result` dict: ``pose (T, 27)``, ``keypoints (T, 21, 3)``, ``loglik (T,)``.
        model: the :class:`~torchhand.hand.model.HandModel` it was tracked with: the Gaussians of the estimated poses.
        points: ``(T, N, 3)`` voxels with ``mask (T, N)`` (optional): coloured by ``labels (T, N)`` when given,
            else by the responsibilities of the estimated Gaussians (an E-step with equal mixing weights and no
            outlier component: result files do not store the fitted weights).
        true_keypoints: ``(T, 21, 3)`` ground truth (optional): the truth skeleton (when ``truth``) and the error.
        frames: which frames (default all); each is logged at its own index on ``timeline``.
        name, sigma, recording, timeline: as for :func:`log_frame`.

    Frames the result marks ``empty`` (no voxels: no estimate) get no Gaussians, skeleton or metrics.
    """
    import_rerun()
    from torchhand.estimate.mixture import e_step

    f = _result_fields(result)
    T = f["pose"].shape[0]
    frames = list(range(T)) if frames is None else [int(t) for t in frames]
    if any(not 0 <= t < T for t in frames):
        raise TorchhandError(f"frames: expected indices in [0, {T}), got {frames}")
    pose = torch.as_tensor(f["pose"][frames], dtype=model.dtype, device=model.device)
    with torch.no_grad():
        means, covs = model.gaussians(pose)
    means, covs = means.double().cpu(), covs.double().cpu()
    seq = {}
    for key, value, spec in (("points", points, "T N 3"), ("mask", mask, "T N"), ("labels", labels, "T N"),
                             ("true_keypoints", true_keypoints, f"T {NUM_KEYPOINTS} 3")):  # fmt: skip
        if value is not None:
            a = _np(value, key)
            check_shape(a, spec, key, sizes={"T": T, **({"N": seq["points"].shape[1]} if "points" in seq else {})})
            seq[key] = a
    empty = f.get("empty", np.zeros(T, dtype=bool))
    for i, t in enumerate(frames):
        resp = None
        if "points" in seq and "labels" not in seq:
            p = torch.as_tensor(seq["points"][t][None], dtype=torch.float64)
            m = (
                torch.ones(p.shape[:2], dtype=torch.bool)
                if "mask" not in seq
                else torch.as_tensor(seq["mask"][t][None])
            )
            cov = covs[i][None]
            resp, _ = e_step(
                p, m, means[i][None], torch.linalg.inv(cov), torch.logdet(cov),
                torch.full((1, NUM_SEGMENTS), -math.log(NUM_SEGMENTS), dtype=torch.float64),
            )  # fmt: skip
            resp = resp[0]
        fit = not bool(empty[t])
        log_frame(
            t,
            seq["points"][t] if "points" in seq else None,
            seq["mask"][t] if "mask" in seq else None,
            labels=seq["labels"][t] if "labels" in seq else None,
            responsibilities=resp,
            means=means[i] if fit else None,
            covariances=covs[i] if fit else None,
            keypoints=f["keypoints"][t] if fit else None,
            true_keypoints=seq["true_keypoints"][t] if "true_keypoints" in seq else None,
            loglik=f["loglik"][t] if fit else None,
            name=name, truth=truth, sigma=sigma, recording=recording, timeline=timeline,
        )  # fmt: skip
    return len(frames)
