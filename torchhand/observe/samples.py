"""Labels of synthetic training samples, batched over samples: occupancy grids in hand-centred cubes, projected
keypoints with their in-image flags, and the ``voxels`` sample of a batch of poses.

These are the tensor stages of label generation; the shard files live in :mod:`torchhand.data.labels`.

Shapes: B samples, N voxels (padded), G grid cells per side, C cameras, J = 21 keypoints.
"""

from __future__ import annotations

import torch

from torchhand.errors import DTypeError, ShapeError, TorchhandError, check_shape, check_tensor
from torchhand.hand.model import HandModel
from torchhand.layout import NUM_KEYPOINTS
from torchhand.observe import voxels
from torchhand.observe.cameras import Cameras
from torchhand.observe.simulate import (
    SimulationConfig,
    render_sequence,
    simulate_voxels,
    visual_hull,
)

__all__ = [
    "hand_centred_origin",
    "occupancy_grid",
    "project_keypoints",
    "per_sample_noise",
    "voxel_samples",
    "multiview_samples",
]


def hand_centred_origin(points: torch.Tensor, mask: torch.Tensor, grid_size: int, voxel_size: float) -> torch.Tensor:
    """Centres of cell ``(0, 0, 0)`` ``(B, 3)`` of ``grid_size^3`` cubes of ``voxel_size`` cells centred on each
    sample's voxel bounding box, on the voxel lattice's phase when the voxels lie on one (so a voxel centre is a
    cell centre). A sample without voxels gets a cube centred at the origin."""
    check_tensor(points, "B N 3", "points")
    check_shape(mask, tuple(points.shape[:-1]), "mask")
    lo, hi = voxels.masked_bounds(points, mask)
    centre = torch.where(mask.any(1, keepdim=True), 0.5 * (lo + hi), torch.zeros_like(lo))
    anchor = torch.where(mask.any(1, keepdim=True), lo, torch.zeros_like(lo))  # a voxel centre, when there is one
    half = (grid_size - 1) / 2
    steps = torch.round((centre - anchor) / voxel_size - half)  # whole cells from the anchor to cell 0
    return anchor + steps * voxel_size


def occupancy_grid(
    points: torch.Tensor, mask: torch.Tensor, origin: torch.Tensor, voxel_size: float, grid_size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The cells ``(B, G, G, G)`` bool (x-major: ``grid[b, i, j, k]`` is centred at ``origin[b] + voxel_size (i, j,
    k)``) that hold a valid point (nearest cell centre), and the number ``(B,)`` of valid points that fell outside.

    Args:
        points: ``(B, N, 3)``; mask: ``(B, N)`` bool; origin: ``(B, 3)`` centres of cell ``(0, 0, 0)``.
    """
    check_tensor(points, "B N 3", "points")
    B, N = points.shape[:2]
    check_shape(mask, (B, N), "mask")
    check_tensor(origin, f"{B} 3", "origin")
    if mask.dtype != torch.bool:
        raise DTypeError(f"mask: expected a bool tensor, got {mask.dtype}")
    if not (isinstance(grid_size, int) and grid_size >= 1) or not voxel_size > 0:
        raise TorchhandError(
            f"grid_size and voxel_size: expected an int >= 1 and a size > 0, got {grid_size}, {voxel_size}"
        )
    G = grid_size
    idx = torch.round((points.double() - origin.double()[:, None]) / voxel_size).long()  # (B, N, 3)
    inside = ((idx >= 0) & (idx < G)).all(-1) & mask
    flat = (idx[..., 0] * G + idx[..., 1]) * G + idx[..., 2]
    flat = torch.where(inside, flat + torch.arange(B, device=points.device)[:, None] * G**3, 0)
    grid = torch.zeros(B * G**3, dtype=torch.bool, device=points.device)
    grid[flat[inside]] = True
    return grid.view(B, G, G, G), (mask & ~inside).sum(1)


def project_keypoints(
    keypoints: torch.Tensor, K: torch.Tensor, T_cam_world: torch.Tensor, image_size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixels ``(B, C, 21, 2)`` (``u`` along the width, integer pixel centres) of keypoints ``(B, 21, 3)`` in
    per-sample rigs ``K (B, C, 3, 3)``, ``T_cam_world (B, C, 4, 4)``, and whether each is in front of its camera
    and inside the ``(H, W)`` image ``(B, C, 21)`` (pixels of keypoints behind a camera are NaN-free but
    meaningless: use the flag)."""
    check_tensor(keypoints, f"B {NUM_KEYPOINTS} 3", "keypoints")
    B = keypoints.shape[0]
    sizes = check_tensor(K, f"{B} C 3 3", "K")
    check_tensor(T_cam_world, f"{B} {sizes['C']} 4 4", "T_cam_world")
    H, W = (int(v) for v in image_size)
    x = (T_cam_world[:, :, None, :3, :3] @ keypoints[:, None, :, :, None]).squeeze(-1) + T_cam_world[:, :, None, :3, 3]
    z = x[..., 2]
    front = z > 1e-9
    uvw = (K[:, :, None] @ x[..., None]).squeeze(-1)
    uv = uvw[..., :2] / torch.where(front, z, torch.ones_like(z))[..., None]
    inside = (uv[..., 0] > -0.5) & (uv[..., 0] < W - 0.5) & (uv[..., 1] > -0.5) & (uv[..., 1] < H - 0.5)
    return uv, front & inside


def per_sample_noise(
    points: torch.Tensor,
    mask: torch.Tensor,
    labels: torch.Tensor,
    jitter: torch.Tensor | None = None,
    outliers: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Voxel noise with its own size per sample: Gaussian ``jitter (B,)`` (metres, std) on every voxel, then
    ``outliers (B,)`` uniform clutter points per voxel (label -1), seeded by ``generator``."""
    if jitter is not None:
        points, mask, labels = voxels.jitter(points, mask, labels, jitter, generator=generator)
    if outliers is not None:
        points, mask, labels = voxels.add_outliers(points, mask, labels, outliers, generator=generator)
    return points, mask, labels


def voxel_samples(
    model: HandModel,
    poses: torch.Tensor,
    voxel_size: float = 0.003,
    grid_size: int = 64,
    config: SimulationConfig | None = None,
    wrist: torch.Tensor | None = None,
    jitter: torch.Tensor | None = None,
    outliers: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """The ``voxels`` labels of a batch of poses ``(B, 27)`` of one hand, in one batched pass.

    Returns a dict (the names of :data:`torchhand.data.labels.LABEL_KEYS`): ``points (B, N, 3)``, ``mask``,
    ``labels`` (filled-solid voxels of ``voxel_size`` with the noise of ``config``), ``grid (B, G, G, G)`` in a
    cube centred on each sample's voxels, ``grid_origin (B, 3)``, ``voxel_size (B,)``, ``pose``, ``keypoints
    (B, 21, 3)``, ``side (B,)``, and ``grid_outside (B,)``, the number of voxels the cube missed (0 unless the
    cube is too small for the hand).

    Per-sample noise, drawn from ``generator``: ``wrist (B,)`` bool adds the forearm blob (label -1) to those
    samples, ``jitter (B,)`` and ``outliers (B,)`` as in :func:`per_sample_noise`. The grid holds the noisy voxels
    (clutter included), like the list.
    """
    check_tensor(poses, "B 27", "poses")
    if poses.shape[0] == 0:
        raise ShapeError("poses: expected at least one sample, got shape (0, 27)")
    config = config or SimulationConfig(voxel_size=voxel_size)
    if config.voxel_size != voxel_size:
        raise TorchhandError(f"config.voxel_size {config.voxel_size} differs from voxel_size {voxel_size}")
    points, mask, labels = simulate_voxels(model, poses, config, wrist)
    points, mask, labels = per_sample_noise(points, mask, labels, jitter, outliers, generator)
    origin = hand_centred_origin(points, mask, grid_size, voxel_size)
    grid, outside = occupancy_grid(points, mask, origin, voxel_size, grid_size)
    B = poses.shape[0]
    return {
        "points": points,
        "mask": mask,
        "labels": labels,
        "grid": grid,
        "grid_origin": origin,
        "voxel_size": points.new_full((B,), voxel_size),
        "pose": poses,
        "keypoints": model.keypoints(poses),
        "side": torch.full((B,), int(model.side == "left"), dtype=torch.long, device=poses.device),
        "grid_outside": outside,
    }


def multiview_samples(
    model: HandModel,
    poses: torch.Tensor,
    cameras: Cameras,
    voxel_size: float = 0.003,
    grid_size: int = 64,
    config: SimulationConfig | None = None,
    **noise,
) -> dict[str, torch.Tensor]:
    """The ``multiview`` labels of a batch of poses ``(B, 27)`` of one hand seen by one rig.

    Everything of :func:`voxel_samples` (``noise``: its per-sample noise arguments, on the voxels only), plus
    ``K (B, C, 3, 3)``, ``T_cam_world (B, C, 4, 4)``, ``silhouettes (B, C, H, W)`` (with the silhouette noise of
    ``config``), ``keypoints_2d (B, C, 21, 2)`` with ``in_image (B, C, 21)``, and the visual hull carved from the
    silhouettes (1-pixel dilation, all cameras) as ``hull_points (B, M, 3)``, ``hull_mask`` and ``hull_grid`` (in
    the same cube as ``grid``); ``hull_outside (B,)`` counts the hull voxels the cube missed. The hand should lie
    wholly inside every image (see :func:`torchhand.observe.rigs.place_in_view`): a camera that does not see part
    of it carves that part away.
    """
    out = voxel_samples(model, poses, voxel_size, grid_size, config, **noise)
    cams = cameras.to(device=poses.device, dtype=poses.dtype)
    sil = render_sequence(model, poses, cams, config)
    hull, hull_mask, _ = visual_hull(sil, cams, voxel_size, None, 1, shared_grid=False)  # samples lie apart
    hull_grid, hull_outside = occupancy_grid(hull, hull_mask, out["grid_origin"], voxel_size, grid_size)
    B = poses.shape[0]
    K = cams.K.expand(B, -1, -1, -1)
    T = cams.T_cam_world.expand(B, -1, -1, -1)
    uv, in_image = project_keypoints(out["keypoints"], K, T, cams.image_size)
    out.update(
        K=K,
        T_cam_world=T,
        silhouettes=sil,
        keypoints_2d=uv,
        in_image=in_image,
        hull_points=hull.to(poses.dtype),
        hull_mask=hull_mask,
        hull_grid=hull_grid,
        hull_outside=hull_outside,
    )
    return out
