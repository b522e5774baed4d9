"""Figures of tracking results, written as PNG files with matplotlib's Agg renderer (headless).

No ``pyplot``: every figure is a ``matplotlib.figure.Figure`` on its own Agg canvas, so importing this module
never changes the backend of an interactive session. Each function takes tensors (or numpy arrays) and an output
path, writes the PNG atomically (a temporary file beside the target, renamed onto it) and returns the path.

- :func:`plot_ellipsoids`: the paper's figure 4, voxels as light dots with the estimated segment ellipsoids.
- :func:`plot_joint_angles`: the paper's figure 5, true (dotted) and estimated (solid) joint angles over time.
- :func:`plot_error_over_time`, :func:`plot_curve` (the worst-keypoint curve), :func:`plot_success`
  (success rate against the size of a perturbation of the start, a convergence basin).

Positions are drawn in millimetres and angles in degrees; inputs are in metres and radians. The rerun
recordings of the same quantities are :mod:`torchhand.viz`'s.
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
from torchhand.layout import JOINT_NAMES, JOINTS, NUM_JOINTS, NUM_PARAMS

__all__ = [
    "MIDDLE_RING_JOINTS",
    "as_numpy",
    "segment_colour",
    "plot_ellipsoids",
    "plot_joint_angles",
    "plot_error_over_time",
    "plot_curve",
    "plot_success",
    "new_figure",
    "save_figure",
]

#: indices (into the 21 joints) of the middle and ring fingers' joints: the joints of the paper's figure 5
MIDDLE_RING_JOINTS = tuple(i for i, n in enumerate(JOINT_NAMES) if n.startswith(("middle_", "ring_")))


def as_numpy(x, name: str) -> np.ndarray:
    """``x`` (a tensor, detached, on the CPU, floats as float64; or anything ``numpy.asarray`` takes) as an array;
    :class:`~torchhand.errors.TorchhandError` naming ``name`` otherwise."""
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
        out = [as_numpy(v, f"{name}[{i}]") for i, v in enumerate(x)]
        for i, a in enumerate(out):
            check_shape(a, spec, f"{name}[{i}]")
        return out
    a = as_numpy(x, name)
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
    colours = [segment_colour(k) for k in range(K)]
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


def segment_colour(k: int):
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
    truth = as_numpy(true_pose, "true_pose")
    check_shape(truth, f"T {NUM_PARAMS}", "true_pose")
    est = dict(est_pose) if isinstance(est_pose, Mapping) else {"estimated": est_pose}
    if not est:
        raise TorchhandError("est_pose: expected at least one set of poses")
    est = {str(k): as_numpy(v, f"est_pose[{k!r}]") for k, v in est.items()}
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
    return {str(k): as_numpy(v, f"{name}[{k!r}]") for k, v in data.items()}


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
        x, y = as_numpy(x, f"curves[{label!r}][0]"), as_numpy(y, f"curves[{label!r}][1]")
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
    x = as_numpy(perturbations, "perturbations")
    sizes = check_shape(x, "P", "perturbations")
    series = _series(success, "success")
    fig = new_figure(5.0, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    for n, (label, y) in enumerate(series.items()):
        check_shape(y, "P", f"success[{label!r}] (one per perturbation)", sizes=dict(sizes))
        ax.plot(x, y, "o-", color=f"C{n}", linewidth=1.2, markersize=4, label=label)
    ax.set_ylim(-0.02, 1.02)
    return _finish(fig, ax, path, xlabel, ylabel, title)
