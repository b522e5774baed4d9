"""Shape from silhouette: visual-hull carving with kornia on a voxel :class:`~torchhand.observe.grid.Grid`,
and voxel <-> point-set conversions.

:func:`carve` keeps a voxel when its centre projects inside the silhouette in enough cameras. The camera geometry
runs through kornia (:func:`kornia.geometry.camera.perspective.project_points`, then
:func:`kornia.geometry.conversions.normalize_pixel_coordinates`) once per rig and grid (:func:`project_grid`;
hold the result or a :class:`ProjectionCache` to reuse it); the silhouettes are then read with
``torch.nn.functional.grid_sample`` (nearest, ``align_corners=True``, kornia's pixel convention) for all cameras
of a frame at once.

Seen and unseen voxels: a camera *sees* a voxel when its centre is in front of the camera (``z > 0``) and its
nearest pixel centre is a pixel of the image. With ``unseen="carve"`` (the default) a camera that does not see a
voxel votes "empty" for it, as if the voxel were outside that camera's silhouette: the hull is confined to the
region every counted camera sees. With ``unseen="ignore"`` such a camera abstains and counts towards
``min_cameras`` as if it agreed; a voxel still needs at least one camera that sees it inside its silhouette.

Shapes: ``B`` frames, ``C`` cameras, ``H``/``W`` image, ``X``/``Y``/``Z`` grid, ``N`` points (padded).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from kornia.geometry.camera.perspective import project_points
from kornia.geometry.conversions import normalize_pixel_coordinates

from torchhand.errors import (
    DTypeError,
    ObservationError,
    ShapeError,
    TorchhandError,
    check_shape,
    check_tensor,
)
from torchhand.observe.cameras import Cameras
from torchhand.observe.grid import Grid, binary_silhouettes, check_min_cameras
from torchhand.observe.morphology import dilate as dilate_silhouettes

__all__ = [
    "GridProjection",
    "ProjectionCache",
    "project_grid",
    "carve",
    "occupancy_to_points",
    "points_to_occupancy",
]

_OUTSIDE = -4.0  # normalised coordinate of unseen voxels: outside [-1, 1], so grid_sample reads zero there


# ------------------------------------------------------------------------------------------------ projection
@dataclass
class GridProjection:
    """Where a grid's voxel centres fall in each camera of a rig (what :func:`carve` samples the images at).

    Attributes:
        coords: ``(C, 1, X*Y*Z, 2)`` normalised pixel coordinates (``align_corners=True``) for ``grid_sample``;
            unseen voxels sit outside ``[-1, 1]``.
        seen: ``(C, X*Y*Z)`` bool, whether each camera sees each voxel (in front and on a pixel).
        seen_count: ``(X*Y*Z,)`` number of cameras that see each voxel.
        grid_shape: the grid's ``(X, Y, Z)``.
        image_size: the rig's ``(H, W)``.
        blind: indices of the cameras that see no voxel.
        max_seen: the largest ``seen_count``.
    """

    coords: torch.Tensor
    seen: torch.Tensor
    seen_count: torch.Tensor
    grid_shape: tuple[int, int, int]
    image_size: tuple[int, int]
    blind: list[int]
    max_seen: int


def _rig_key(cameras: Cameras) -> tuple:
    """A hashable description of a rig's values, dtype and device."""
    return (
        tuple(cameras.K.detach().flatten().tolist()),
        tuple(cameras.T_cam_world.detach().flatten().tolist()),
        cameras.image_size,
        cameras.dtype,
        str(cameras.device),
    )


class ProjectionCache:
    """The projections of the last ``size`` rig/grid pairs, keyed by their values: hold one where the same rig
    and grid are carved again and again (a fixed rig, frame after frame), and pass it to :func:`carve`.

    It lives with its owner (no module-global state): two trackers never share or evict each other's entries.
    """

    def __init__(self, size: int = 4):
        if int(size) != size or size < 1:
            raise TorchhandError(f"ProjectionCache: size must be an int >= 1, got {size!r}")
        self.size = int(size)
        self._entries: OrderedDict[tuple, GridProjection] = OrderedDict()

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, cameras: Cameras, grid: Grid) -> GridProjection:
        """The projection of ``grid`` into ``cameras``: from the cache, or computed and stored."""
        key = (_rig_key(cameras), grid.key())
        proj = self._entries.get(key)
        if proj is None:
            proj = project_grid(cameras, grid)
            self._entries[key] = proj
            while len(self._entries) > self.size:
                self._entries.popitem(last=False)
        else:
            self._entries.move_to_end(key)
        return proj

    def clear(self) -> None:
        """Forget every stored projection."""
        self._entries.clear()


def project_grid(cameras: Cameras, grid: Grid) -> GridProjection:
    """Project the voxel centres of ``grid`` into every camera, with kornia, in the rig's dtype and device.

    The camera-frame centres are built from the grid's three axes (no ``(C, X*Y*Z, 3)`` matmul), projected with
    :func:`kornia.geometry.camera.perspective.project_points` and normalised with
    :func:`kornia.geometry.conversions.normalize_pixel_coordinates`. Computed on every call: keep the result, or a
    :class:`ProjectionCache`, to carve many frames of one rig and grid.
    """
    dtype, device = cameras.dtype, cameras.device
    C = cameras.num_cameras
    H, W = cameras.image_size
    R = cameras.R.to(torch.float64)
    t = cameras.t.to(torch.float64)
    org = grid.origin.to(device=device, dtype=torch.float64)
    base = (R @ org[:, None])[..., 0] + t  # (C, 3), camera-frame centre of voxel (0, 0, 0)
    steps = [grid.voxel_size * torch.arange(n, device=device, dtype=torch.float64) for n in grid.shape]
    ex = (steps[0][None, :, None] * R[:, None, :, 0]).to(dtype)  # (C, X, 3)
    ey = (steps[1][None, :, None] * R[:, None, :, 1]).to(dtype)
    ez = (steps[2][None, :, None] * R[:, None, :, 2]).to(dtype)
    x_cam = (
        base.to(dtype)[:, None, None, None, :]
        + ex[:, :, None, None, :]
        + ey[:, None, :, None, :]
        + ez[:, None, None, :, :]
    ).reshape(C, -1, 3)
    uv = project_points(x_cam, cameras.K[:, None])  # (C, N, 2)
    seen = cameras.in_image(uv, x_cam[..., 2])
    coords = normalize_pixel_coordinates(uv, H, W)
    coords = torch.where(seen[..., None], coords, torch.full_like(coords, _OUTSIDE))
    seen_count = seen.sum(0)
    proj = GridProjection(
        coords=coords[:, None].contiguous(),
        seen=seen,
        seen_count=seen_count,
        grid_shape=grid.shape,
        image_size=(H, W),
        blind=torch.nonzero(~seen.any(1)).flatten().tolist(),
        max_seen=int(seen_count.max()),
    )
    return proj


# ---------------------------------------------------------------------------------------------------- carving
def carve(
    silhouettes: torch.Tensor,
    cameras: Cameras,
    grid: Grid,
    min_cameras: int | None = None,
    dilate: int = 0,
    unseen: str = "carve",
    allow_empty: bool = False,
    projection: GridProjection | ProjectionCache | None = None,
) -> torch.Tensor:
    """Visual hull of silhouettes on a voxel grid.

    Args:
        silhouettes: ``(B, C, H, W)`` bool, uint8 (non-zero is on) or float (``> 0.5`` is on), on the rig's device.
        cameras: the rig (``C`` cameras, image size ``(H, W)``).
        grid: the voxel grid ``(X, Y, Z)``.
        min_cameras: a voxel is occupied when its centre's nearest pixel is on in at least this many cameras
            (default all ``C``; ``C - 1`` tolerates one failed camera).
        dilate: dilate the silhouettes by this many pixels first (a conservative hull: nearest sampling of voxel
            centres otherwise loses some rim voxels).
        unseen: ``"carve"`` (default): a camera that does not see a voxel counts as "outside"; ``"ignore"``: it
            abstains and counts as agreeing, but a voxel needs at least one camera that sees it inside.
        allow_empty: return empty frames instead of raising.
        projection: a precomputed :func:`project_grid`, or a :class:`ProjectionCache` to take it from
            (default: computed for this call).

    Returns:
        occupancy ``(B, X, Y, Z)`` bool on the rig's device.

    Raises:
        ShapeError / DTypeError: silhouettes that do not match the rig.
        ObservationError: a camera that sees no voxel of the grid; a grid that no ``min_cameras`` cameras see
            together (``unseen="carve"``); an empty hull for some frames (naming them) unless ``allow_empty``.
    """
    sil = binary_silhouettes(silhouettes, cameras)
    B = sil.shape[0]
    C = cameras.num_cameras
    m = check_min_cameras(min_cameras, C)
    if unseen not in ("carve", "ignore"):
        raise TorchhandError(f"unseen: expected 'carve' or 'ignore', got {unseen!r}")
    if int(dilate) != dilate or dilate < 0:
        raise TorchhandError(f"dilate: expected an int >= 0, got {dilate!r}")
    if projection is None:
        proj = project_grid(cameras, grid)
    elif isinstance(projection, ProjectionCache):
        proj = projection.get(cameras, grid)
    else:
        proj = projection
    if proj.grid_shape != grid.shape or proj.coords.shape[0] != C or proj.image_size != cameras.image_size:
        raise ShapeError(
            f"projection: made for {proj.coords.shape[0]} cameras of {proj.image_size} and grid {proj.grid_shape}, "
            f"got {C} cameras of {cameras.image_size} and grid {grid.shape}"
        )
    if proj.blind:
        raise ObservationError(f"camera(s) {proj.blind} see no voxel of the grid (grid bounds {_fmt_bounds(grid)})")
    if unseen == "carve":
        best = proj.max_seen
        if best < m:
            raise ObservationError(
                f"the cameras do not cover the grid: no voxel is seen by {m} cameras together (at most {best}); "
                f"lower min_cameras, move the grid (bounds {_fmt_bounds(grid)}) or use unseen='ignore'"
            )
    if dilate:
        sil = dilate_silhouettes(sil, int(dilate))
    dtype = proj.coords.dtype
    N = grid.num_voxels
    occ = torch.empty(B, N, dtype=torch.bool, device=sil.device)
    abstain = (C - proj.seen_count).to(dtype) if unseen == "ignore" else None
    for b in range(B):
        inside = F.grid_sample(
            sil[b, :, None].to(dtype), proj.coords, mode="nearest", padding_mode="zeros", align_corners=True
        ).view(C, N)
        votes = inside.sum(0)
        if abstain is None:
            occ[b] = votes >= m - 0.5
        else:
            occ[b] = (votes + abstain >= m - 0.5) & (votes >= 0.5)
    occ = occ.view(B, *grid.shape)
    if not allow_empty and B:
        empty = torch.nonzero(~occ.flatten(1).any(1)).flatten().tolist()
        if empty:
            raise ObservationError(
                f"empty visual hull for frame(s) {empty} of {B} (min_cameras={m}, grid bounds {_fmt_bounds(grid)})"
            )
    return occ


def _fmt_bounds(grid: Grid) -> str:
    lo, hi = grid.bounds()
    return f"[{', '.join(f'{v:.3f}' for v in lo.tolist())}] to [{', '.join(f'{v:.3f}' for v in hi.tolist())}]"


# ---------------------------------------------------------------------------------------- voxels <-> points
def occupancy_to_points(occupancy: torch.Tensor, grid: Grid) -> tuple[torch.Tensor, torch.Tensor]:
    """Occupied voxel centres as a padded point set.

    Args:
        occupancy: ``(B, X, Y, Z)`` bool.
        grid: the grid of ``occupancy``.

    Returns:
        points ``(B, N, 3)`` (N = the largest count over frames, padding rows are zero) in the grid origin's dtype
        on ``occupancy``'s device, in voxel index order, and mask ``(B, N)`` bool (``True`` for real points).
    """
    X, Y, Z = grid.shape
    check_shape(occupancy, f"B {X} {Y} {Z}", "occupancy")
    if occupancy.dtype != torch.bool:
        raise DTypeError(f"occupancy: expected a bool tensor, got {occupancy.dtype}")
    device = occupancy.device
    B = occupancy.shape[0]
    flat = occupancy.reshape(B, -1)
    counts = flat.sum(1)
    n = int(counts.max()) if B else 0
    b, v = torch.nonzero(flat, as_tuple=True)
    offsets = torch.cumsum(counts, 0) - counts
    slot = torch.arange(b.numel(), device=device) - offsets[b]
    i = v // (Y * Z)
    j = (v // Z) % Y
    k = v % Z
    ijk = torch.stack([i, j, k], -1).to(torch.float64)
    org = grid.origin.to(device=device, dtype=torch.float64)
    dtype = grid.origin.dtype if torch.is_floating_point(grid.origin) else torch.float32
    points = torch.zeros(B, n, 3, dtype=dtype, device=device)
    points[b, slot] = (org + grid.voxel_size * ijk).to(dtype)
    mask = torch.arange(n, device=device)[None, :] < counts[:, None]
    return points, mask


def points_to_occupancy(points: torch.Tensor, mask: torch.Tensor | None, grid: Grid) -> torch.Tensor:
    """Mark the voxels that contain points (nearest voxel centre); points outside the grid are dropped.

    Args:
        points: ``(B, N, 3)`` world points.
        mask: ``(B, N)`` bool, the valid points (``None``: all).
        grid: the target grid ``(X, Y, Z)``.

    Returns:
        occupancy ``(B, X, Y, Z)`` bool on ``points``' device.
    """
    sizes = check_tensor(points, "B N 3", "points")
    B, N = sizes["B"], sizes["N"]
    if mask is None:
        mask = torch.ones(B, N, dtype=torch.bool, device=points.device)
    check_shape(mask, f"{B} {N}", "mask")
    if mask.dtype != torch.bool:
        raise DTypeError(f"mask: expected a bool tensor, got {mask.dtype}")
    X, Y, Z = grid.shape
    idx, inside = grid.to_index(points)
    keep = inside & mask
    b = torch.arange(B, device=points.device)[:, None].expand(B, N)[keep]
    i, j, k = idx[keep].unbind(-1)
    occ = torch.zeros(B, X, Y, Z, dtype=torch.bool, device=points.device)
    occ[b, i, j, k] = True
    return occ
