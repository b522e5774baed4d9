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
from torchhand.observe import morphology, render, voxels
from torchhand.observe.cameras import Cameras
from torchhand.observe.simulate import SimulationConfig, render_sequence, simulate_voxels

#: metres around a sample's voxels in which its visual hull is carved first (widened where the hull reaches it)
HULL_MARGIN = 0.02

__all__ = [
    "hand_centred_origin",
    "occupancy_grid",
    "project_keypoints",
    "per_sample_noise",
    "per_sample_silhouette_noise",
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


def per_sample_silhouette_noise(
    sil: torch.Tensor,
    erode: torch.Tensor | None = None,
    dilate: torch.Tensor | None = None,
    flip: torch.Tensor | None = None,
    missing_camera: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Silhouette noise with its own size per sample on bool silhouettes ``(B, C, H, W)``, in this order: erosion
    by ``erode (B,)`` pixels, dilation by ``dilate (B,)`` pixels (integer tensors), pixels flipped with
    probability ``flip (B,)``, and camera ``missing_camera (B,)`` blanked (-1: none). Seeded by ``generator``."""
    sizes = check_shape(sil, "B C H W", "silhouettes")
    B, C = sizes["B"], sizes["C"]
    if sil.dtype != torch.bool:
        raise DTypeError(f"silhouettes: expected a bool tensor, got {sil.dtype}")
    for name, v in (("erode", erode), ("dilate", dilate), ("flip", flip), ("missing_camera", missing_camera)):
        if v is not None:
            check_shape(v, (B,), name)
    for name, v, op in (("erode", erode, morphology.erode), ("dilate", dilate, morphology.dilate)):
        if v is None:
            continue
        if v.is_floating_point() or bool((v < 0).any()):
            raise TorchhandError(f"{name}: expected integer pixel counts >= 0, got {v.tolist()}")
        out = sil.clone()
        for r in sorted(set(v.tolist()) - {0}):  # one filter per distinct radius
            rows = torch.nonzero(v == r).flatten().to(sil.device)
            out[rows] = op(sil[rows], int(r))
        sil = out
    if flip is not None:
        sil = render.flip_pixels(sil, flip, generator)
    if missing_camera is not None:
        if bool(((missing_camera < -1) | (missing_camera >= C)).any()):
            raise TorchhandError(f"missing_camera: expected -1 or a camera in [0, {C}), got {missing_camera.tolist()}")
        blank = torch.arange(C, device=sil.device)[None] == missing_camera.to(sil.device)[:, None]  # (B, C)
        sil = sil & ~blank[:, :, None, None]
    return sil


def multiview_samples(
    model: HandModel,
    poses: torch.Tensor,
    cameras: Cameras,
    voxel_size: float = 0.003,
    grid_size: int = 64,
    config: SimulationConfig | None = None,
    erode: torch.Tensor | None = None,
    dilate: torch.Tensor | None = None,
    flip: torch.Tensor | None = None,
    missing_camera: torch.Tensor | None = None,
    hull_margin: float = HULL_MARGIN,
    **noise,
) -> dict[str, torch.Tensor]:
    """The ``multiview`` labels of a batch of poses ``(B, 27)`` of one hand seen by one rig.

    Everything of :func:`voxel_samples` (``noise``: its per-sample noise arguments, on the voxels only), plus
    ``K (B, C, 3, 3)``, ``T_cam_world (B, C, 4, 4)``, ``silhouettes (B, C, H, W)`` (with the per-sample noise of
    :func:`per_sample_silhouette_noise`: ``erode``, ``dilate``, ``flip``, ``missing_camera``, seeded by ``noise``'s
    ``generator``), ``keypoints_2d (B, C, 21, 2)`` with ``in_image (B, C, 21)``, and the visual hull carved from
    the silhouettes (1-pixel dilation; all cameras, all but one for a sample with a missing camera) on the
    voxels' lattice (:func:`torchhand.observe.octree.carve_lattice`, in the voxels' box widened by
    ``hull_margin`` metres, widened again for a sample whose hull reaches the box) as ``hull_points (B, M, 3)``,
    ``hull_mask`` and ``hull_grid`` (in the same cube as ``grid``, cell for voxel); ``hull_outside (B,)`` counts
    the hull voxels the cube missed. The hand should lie wholly inside every image (see
    :func:`torchhand.observe.rigs.place_in_view`): a camera that does not see part of it carves that part away.
    """
    from torchhand.observe.octree import carve_lattice

    out = voxel_samples(model, poses, voxel_size, grid_size, config, **noise)
    cams = cameras.to(device=poses.device, dtype=poses.dtype)
    sil = render_sequence(model, poses, cams, config)
    sil = per_sample_silhouette_noise(sil, erode, dilate, flip, missing_camera, noise.get("generator"))
    B, C = poses.shape[0], cams.num_cameras
    K = cams.K.expand(B, -1, -1, -1)
    T = cams.T_cam_world.expand(B, -1, -1, -1)
    need = torch.full((B,), C, dtype=torch.long, device=poses.device)
    if missing_camera is not None:
        need = need - (missing_camera.to(poses.device) >= 0).long()
    solid = out["mask"] & (out["labels"] >= 0)  # the hand's own voxels, not clutter
    lo, hi = voxels.masked_bounds(out["points"], solid)
    hull, hull_mask, on_box = carve_lattice(sil, K, T, voxel_size, lo - hull_margin, hi + hull_margin, need, dilate=1)
    for _ in range(2):  # a hull that reaches its box: carve those samples again in a box twice as wide
        redo = torch.nonzero(on_box > 0).flatten()
        if redo.numel() == 0:
            break
        hull_margin *= 2
        p, m, ob = carve_lattice(
            sil[redo], K[redo], T[redo], voxel_size, lo[redo] - hull_margin, hi[redo] + hull_margin, need[redo], 1
        )
        hull, hull_mask = _replace_rows(hull, hull_mask, redo, p, m)
        on_box[redo] = ob
    hull_grid, hull_outside = occupancy_grid(hull, hull_mask, out["grid_origin"], voxel_size, grid_size)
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


def _replace_rows(points, mask, rows, new_points, new_mask):
    """Padded point sets with the frames ``rows`` replaced (padding widened to the larger of the two)."""
    N = max(points.shape[1], new_points.shape[1])
    points = torch.nn.functional.pad(points, (0, 0, 0, N - points.shape[1]))
    mask = torch.nn.functional.pad(mask, (0, N - mask.shape[1]))
    points[rows] = torch.nn.functional.pad(new_points, (0, 0, 0, N - new_points.shape[1]))
    mask[rows] = torch.nn.functional.pad(new_mask, (0, N - new_mask.shape[1]))
    n = int(mask.sum(1).max()) if mask.numel() else 0
    return points[:, :n], mask[:, :n]
