"""Hull-aware fitting: a visual hull's phantom volume predicted from the pose and left out of the fit.

A visual hull holds more than the hand: every point whose projection falls inside all silhouettes, so the space
between curled fingers, or between a finger and the palm, is carved as solid (the *phantom* volume). Fitted to
such voxels, the segments are pulled into that space (the paper-faithful fit does so by design).

Given the camera centres the hull was carved from, the hand model predicts its own phantom volume: a voxel lies
in the model's visual hull when the ray from every camera through it meets one of the model's cylinders (the
pixel it falls on is in every rendered silhouette), and a voxel in the model's hull but outside its solid is a
phantom the model itself would produce. :func:`hull_phantoms` flags those voxels; :func:`fit_hull` leaves them
out of an ECM fit, the phantom set computed at the starting pose (and, with more passes, again at each pass's
fit). The observed voxels outside the model's hull stay in the fit: they are where the model does not explain the
silhouettes, and they pull it there.

This is an alternation, not a joint optimum: a pose that is wrong where a finger is hidden on all sides (a
fingertip curled under the thumb) predicts phantoms that cover the true finger's voxels, and more passes then drift
from the truth rather than towards it (measured in ``torchhand bench --suite mismatch``), so the default is one
pass from the starting pose, which in tracking is the motion prediction.

Shapes: ``B`` frames, ``N`` voxels, ``C`` cameras, ``P`` cylinders. Autograd: none (the phantom set is a boolean
mask and :func:`~torchhand.estimate.em.ecm` records no graph).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchhand.errors import ShapeError, check_mask, check_same_device, check_tensor
from torchhand.estimate.em import ECMConfig, ECMInfo, check_model_dtype, ecm
from torchhand.estimate.likelihood import estimate_voxel_size
from torchhand.hand.model import HandModel
from torchhand.hand.rays import ray_cylinder_hit
from torchhand.layout import NUM_PARAMS

__all__ = ["HullConfig", "hull_phantoms", "predicted_phantoms", "fit_hull", "camera_centers_for"]


@dataclass
class HullConfig:
    """Settings of the hull-aware fit (:func:`fit_hull`).

    Attributes:
        passes: ECM fits per frame; the phantom set of the first is computed at the starting pose, each later one
            at the previous fit (1: the start alone, the tracker's default: see the module's note on drift).
        hull_margin: the model's cylinders are grown by this (metres, radius and both ends) for the model-hull
            test: the carving's one-pixel dilation and the voxel's half-width, so that the model's hull covers the
            hull it would have carved (about 1 mm at the default rig's 1.1 mm pixels).
        solid_margin: a voxel within this distance of a cylinder is in the model's solid and never a phantom
            (metres; ``None``: one voxel edge, ``ECMConfig.voxel_size`` or the voxels' own spacing).
        chunk: voxels per block of the tests (bounds memory at ``chunk * P`` entries).
    """

    passes: int = 1
    hull_margin: float = 1e-3
    solid_margin: float | None = None
    chunk: int = 1 << 15

    def __post_init__(self):
        if int(self.passes) != self.passes or self.passes < 1:
            raise ValueError(f"HullConfig.passes: expected an int >= 1, got {self.passes!r}")
        if not math.isfinite(self.hull_margin):
            raise ValueError(f"HullConfig.hull_margin: expected a finite number (metres), got {self.hull_margin!r}")
        if self.solid_margin is not None and not (math.isfinite(self.solid_margin) and self.solid_margin >= 0):
            raise ValueError(f"HullConfig.solid_margin: expected None or a number >= 0, got {self.solid_margin!r}")
        if int(self.chunk) != self.chunk or self.chunk < 1:
            raise ValueError(f"HullConfig.chunk: expected an int >= 1, got {self.chunk!r}")


def camera_centers_for(camera_centers: torch.Tensor, batch: int, model: HandModel) -> torch.Tensor:
    """``camera_centers`` ``(C, 3)`` or ``(B, C, 3)`` checked and expanded to ``(batch, C, 3)`` in the model's
    dtype (a :class:`~torchhand.errors.ShapeError` for other shapes, at least one camera)."""
    if not isinstance(camera_centers, torch.Tensor) or camera_centers.dim() not in (2, 3):
        got = tuple(camera_centers.shape) if isinstance(camera_centers, torch.Tensor) else type(camera_centers).__name__
        raise ShapeError(f"camera_centers: expected shape (C, 3) or ({batch}, C, 3), got {got}")
    if camera_centers.dim() == 2:
        camera_centers = camera_centers[None].expand(batch, -1, -1)
    check_tensor(camera_centers, f"{batch} C 3", "camera_centers")
    if camera_centers.shape[1] == 0:
        raise ShapeError("camera_centers: expected at least one camera, got shape (..., 0, 3)")
    check_same_device(camera_centers, model.lower, names=("camera_centers", "model"))
    return camera_centers.to(model.dtype)


@torch.no_grad()
def hull_phantoms(
    model: HandModel,
    pose: torch.Tensor,
    points: torch.Tensor,
    mask: torch.Tensor,
    camera_centers: torch.Tensor,
    hull_margin: float = 1e-3,
    solid_margin: float | torch.Tensor = 3e-3,
    chunk: int = 1 << 15,
) -> torch.Tensor:
    """The voxels that the posed model's own visual hull holds outside its solid: ``(B, N)`` bool.

    Args:
        pose: ``(B, 27)``; points ``(B, N, 3)``, mask ``(B, N)`` bool (padding is never a phantom).
        camera_centers: ``(C, 3)`` or ``(B, C, 3)``, the centres of the cameras the hull was carved from, in the
            points' frame (:meth:`torchhand.observe.cameras.Cameras.centers`).
        hull_margin: growth of the cylinders (metres) in the model-hull test.
        solid_margin: a number or per frame ``(B,)``: voxels this close to a cylinder are in the solid.

    A voxel is a phantom when it is farther than ``solid_margin`` from every cylinder and, for every camera, the
    ray from the camera's centre through the voxel meets a cylinder grown by ``hull_margin`` (anywhere in front of
    the camera: the pixel is in the model's silhouette). The cameras are tested in turn on the voxels still in
    the running, so a voxel leaves at its first camera that sees past the model (the candidate lists are
    data-dependent sizes: one host sync per camera).
    """
    check_tensor(pose, f"B {NUM_PARAMS}", "pose")
    check_tensor(points, "B N 3", "points")
    check_mask(mask, points)
    B, N = mask.shape
    if pose.shape[0] != B:
        raise ShapeError(f"pose: expected {B} poses like points, got {pose.shape[0]}")
    check_model_dtype(model, pose=pose, points=points)
    centers = camera_centers_for(camera_centers, B, model)
    start, end, radius, _ = model.cylinders(pose)  # (B, P, 3), radius (P,)
    axis = end - start
    length = axis.norm(dim=-1)  # (B, P)
    unit = axis / length.clamp_min(1e-12)[..., None]
    margin = torch.as_tensor(solid_margin, dtype=points.dtype, device=points.device).reshape(-1, 1, 1).expand(B, 1, 1)
    phantom = torch.zeros(B, N, dtype=torch.bool, device=points.device)
    # 1) candidates: valid voxels outside the solid grown by the margin
    candidates = mask.bool().clone()
    for n0 in range(0, N, chunk):
        x = points[:, n0 : n0 + chunk, None]  # (B, n, 1, 3)
        rel = x - start[:, None]  # (B, n, P, 3)
        along = (rel * unit[:, None]).sum(-1)  # (B, n, P)
        perp = (rel - along[..., None] * unit[:, None]).norm(dim=-1)
        inside = (perp <= radius + margin) & (along >= -margin) & (along <= length[:, None] + margin)
        candidates[:, n0 : n0 + chunk] &= ~inside.any(-1)
    b_idx, n_idx = candidates.nonzero(as_tuple=True)
    # 2) in the model's hull: every camera's ray through the voxel meets a grown cylinder
    grown_start = start - hull_margin * unit
    grown_end = end + hull_margin * unit
    grown_radius = radius + hull_margin
    for c in range(centers.shape[1]):
        keep = []
        for m0 in range(0, b_idx.numel(), chunk):
            b = b_idx[m0 : m0 + chunk]
            o = centers[b, c]  # (m, 3)
            d = points[b, n_idx[m0 : m0 + chunk]] - o
            hit = ray_cylinder_hit(d[:, None], grown_start[b] - o[:, None], grown_end[b] - o[:, None], grown_radius)
            keep.append(hit.any(-1))
        if not keep:
            break
        alive = torch.cat(keep)
        b_idx, n_idx = b_idx[alive], n_idx[alive]
    phantom[b_idx, n_idx] = True
    return phantom


def predicted_phantoms(
    model: HandModel,
    pose: torch.Tensor,
    points: torch.Tensor,
    mask: torch.Tensor,
    camera_centers: torch.Tensor,
    config: ECMConfig,
    hull: HullConfig,
) -> torch.Tensor:
    """:func:`hull_phantoms` with the margins and chunk of ``hull``; its ``solid_margin=None`` is the voxel edge
    (``config.voxel_size``, else the voxels' own spacing,
    :func:`~torchhand.estimate.likelihood.estimate_voxel_size`)."""
    margin = hull.solid_margin
    if margin is None:
        margin = config.voxel_size if config.voxel_size is not None else estimate_voxel_size(points, mask)
    return hull_phantoms(model, pose, points, mask, camera_centers, hull.hull_margin, margin, hull.chunk)


def fit_hull(
    model: HandModel,
    points: torch.Tensor,
    mask: torch.Tensor,
    init: torch.Tensor,
    camera_centers: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    config: ECMConfig | None = None,
    hull: HullConfig | None = None,
) -> tuple[torch.Tensor, torch.Tensor, ECMInfo, torch.Tensor]:
    """:func:`~torchhand.estimate.em.ecm` on visual-hull voxels with the model's predicted phantoms left out.

    Args:
        points, mask, init, log_weights, config: as for :func:`~torchhand.estimate.em.ecm`.
        camera_centers: ``(C, 3)`` or ``(B, C, 3)``, the centres of the cameras the hull was carved from, in the
            points' frame.
        hull: the :class:`HullConfig` (default one pass, phantoms at ``init``).

    Returns:
        ``pose (B, 27)``, ``log_weights (B, K)``, the last pass's :class:`~torchhand.estimate.em.ECMInfo` (its
        ``iterations`` those of all passes) and the phantom mask ``(B, N)`` it was fitted without. Each pass's
        joint prior pulls towards that pass's start.
    """
    config = config or ECMConfig()
    hull = hull or HullConfig()
    check_tensor(points, "B N 3", "points")
    check_mask(mask, points)
    check_model_dtype(model, points=points)
    pose = init
    mask = mask.bool()
    iterations = 0
    for _ in range(hull.passes):
        phantom = predicted_phantoms(model, pose, points, mask, camera_centers, config, hull)
        pose, log_weights, info = ecm(model, points, mask & ~phantom, pose, log_weights, config)
        iterations = iterations + info.iterations
    info.iterations = iterations
    return pose, log_weights, info, phantom
