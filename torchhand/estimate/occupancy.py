"""The occupancy data term of the shape calibration: voxels read as the occupied cells of a grid, the hand's solid
cylinders predicting each cell's occupancy from its signed distance.

:func:`occupancy_cells` labels the grid cells around the voxels occupied or empty, :func:`cylinder_sdf` is the
exact signed distance to flat-capped cylinders (:func:`union_sdf` to the union of each cell's nearest ones,
:func:`nearest_cylinders`), and :func:`occupancy_cross_entropy` the cells' robust binary cross-entropy;
:func:`torchhand.estimate.calibrate.calibrate_shape` minimises it over the shape and the poses.
"""

from __future__ import annotations

import math

import torch

from torchhand.errors import ObservationError, check_mask, check_tensor

__all__ = ["occupancy_cells", "cylinder_sdf", "occupancy_cross_entropy", "nearest_cylinders", "union_sdf"]


def occupancy_cells(
    points: torch.Tensor, mask: torch.Tensor, voxel_size: float, band: int = 2
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The grid cells around voxels, each labelled occupied or empty.

    The voxels ``points (T, N, 3)`` (``mask (T, N)``) are taken as centres of one regular axis-aligned grid of
    spacing ``voxel_size`` (its offset from the origin: the circular mean of the voxels' offsets, so any grid
    phase works); a cell is occupied when a voxel rounds to it. The empty cells are those within ``band`` cells
    (Chebyshev distance) of an occupied one.

    Returns:
        ``(cells, occupied, valid)``: ``(T, Q, 3)`` cell centres (the points' dtype and device; each frame's
        occupied cells first, then its empty ones, padded with zeros), ``(T, Q)`` bool occupied, ``(T, Q)`` bool
        real cells (not padding).

    Raises:
        ObservationError: no voxels at all. ValueError: a voxel size or band out of range.
    """
    check_tensor(points, "T N 3", "points")
    check_mask(mask, points, "mask")
    if not (math.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"occupancy_cells: voxel_size must be a positive number, got {voxel_size!r}")
    if int(band) != band or band < 1:
        raise ValueError(f"occupancy_cells: band must be an int >= 1, got {band!r}")
    T, dev = points.shape[0], points.device
    mask = mask.bool()
    r = points.double() / voxel_size
    frame = torch.nonzero(mask)[:, 0]
    if frame.numel() == 0:
        raise ObservationError("occupancy_cells: no voxels")
    angle = 2 * math.pi * r[mask]
    phase = torch.atan2(angle.sin().mean(0), angle.cos().mean(0)) / (2 * math.pi)  # (3,) in cells
    idx = (r[mask] - phase).round().long()
    lo = idx.amin(0) - band
    idx = idx - lo
    M = int(idx.max()) + band + 1
    radix = torch.tensor([M * M * M, M * M, M, 1], device=dev)

    def encode(b, ijk):
        return b * radix[0] + (ijk * radix[1:]).sum(-1)

    occupied = torch.unique(encode(frame, idx))
    step = torch.arange(-1, 2, device=dev)
    offsets = torch.stack(torch.meshgrid(step, step, step, indexing="ij"), -1).reshape(-1, 3)
    offsets = (offsets * radix[1:]).sum(-1)  # the 27 neighbours' key offsets (a frame never wraps: margins)
    around = occupied
    for _ in range(int(band)):
        around = torch.unique((around[:, None] + offsets[None]).flatten())
    empty = around[~torch.isin(around, occupied)]
    keys = torch.cat([occupied, empty])
    label = torch.cat([torch.ones_like(occupied, dtype=torch.bool), torch.zeros_like(empty, dtype=torch.bool)])
    b = keys // radix[0]
    order = torch.sort(b * 2 + (~label).long(), stable=True).indices  # by frame, occupied first
    keys, label, b = keys[order], label[order], b[order]
    ijk = torch.stack([(keys // radix[1]) % M, (keys // radix[2]) % M, keys % M], -1) + lo
    counts = torch.bincount(b, minlength=T)
    first = torch.cumsum(counts, 0) - counts
    slot = torch.arange(len(keys), device=dev) - first[b]
    Q = int(counts.max())
    cells = points.new_zeros(T, Q, 3)
    cells[b, slot] = ((ijk.double() + phase) * voxel_size).to(points.dtype)
    occ = torch.zeros(T, Q, dtype=torch.bool, device=dev)
    occ[b, slot] = label
    valid = torch.zeros(T, Q, dtype=torch.bool, device=dev)
    valid[b, slot] = True
    return cells, occ, valid


def cylinder_sdf(x: torch.Tensor, start: torch.Tensor, end: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """Signed distances of points to flat-capped solid cylinders (negative inside).

    Args:
        x: ``(..., 3)`` points. start, end: ``(..., 3)`` the cylinders' cap centres; radius: ``(...)``; all
            broadcast together.

    Returns:
        ``(...)`` the signed distance to each cylinder's surface (the exact Euclidean one: inside, minus the
        distance to the nearest of side and caps; outside, the distance to the solid). Differentiable in all
        inputs (a point on the axis or on a rim edge gets a finite gradient).
    """
    axis = end - start
    length = axis.norm(dim=-1).clamp(min=1e-12)
    rel = x - start
    t = (rel * axis).sum(-1) / length
    rad = ((rel * rel).sum(-1) - t * t).clamp(min=1e-18).sqrt()
    dr = rad - radius
    dz = (t - length / 2).abs() - length / 2
    outside = (dr.clamp(min=0).square() + dz.clamp(min=0).square()).clamp(min=1e-18).sqrt()
    return torch.maximum(dr, dz).clamp(max=0) + torch.where((dr > 0) | (dz > 0), outside, torch.zeros_like(outside))


def occupancy_cross_entropy(logits: torch.Tensor, occupied: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
    """Per-cell binary cross-entropy of occupancy labels under a robust soft occupancy.

    A cell of logit ``z`` is predicted occupied with probability ``p = eps + (1 - 2 eps) sigmoid(z)``: a fraction
    ``eps`` of labels may be wrong either way (clutter voxels, holes), so that no cell costs more than
    ``-log(eps)`` (without that floor a clutter voxel centimetres away pulls the cylinders linearly in its distance).

    Args:
        logits: ``(...)`` (e.g. ``-d / softness``, ``d`` the signed distance). occupied: ``(...)`` bool labels.
        eps: the label-noise floor, in ``[0, 0.5)``; 0 is the plain logistic cross-entropy.

    Returns:
        ``(...)`` ``-log p`` for occupied cells, ``-log(1 - p)`` for empty ones; differentiable in ``logits``.
    """
    if not (0 <= eps < 0.5):
        raise ValueError(f"occupancy_cross_entropy: eps must be in [0, 0.5), got {eps!r}")
    z = torch.where(occupied, logits, -logits)
    log_p = torch.nn.functional.logsigmoid(z)
    if eps > 0:
        log_p = torch.logaddexp(log_p + math.log1p(-2 * eps), torch.full_like(log_p, math.log(eps)))
    return -log_p


def nearest_cylinders(cells, start, end, radius, k: int) -> torch.Tensor:
    """``(T, Q, k)`` indices of each cell's ``k`` nearest cylinders (by signed distance), one frame at a time."""
    out = []
    for b in range(cells.shape[0]):
        d = cylinder_sdf(cells[b][:, None], start[b][None], end[b][None], radius)  # (Q, P)
        out.append(d.topk(min(k, d.shape[-1]), dim=-1, largest=False).indices)
    return torch.stack(out)


def union_sdf(cells, start, end, radius, near) -> torch.Tensor:
    """``(T, Q)`` signed distance of the cells to the union of their ``near (T, Q, k)`` cylinders."""
    b = torch.arange(cells.shape[0], device=cells.device)[:, None, None]
    d = cylinder_sdf(cells[:, :, None], start[b, near], end[b, near], radius[near])
    return d.amin(-1)
