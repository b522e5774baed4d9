"""Shape from silhouette: voxel grids, visual-hull carving with kornia, and voxel <-> point-set conversions.

A :class:`Grid` is a regular lattice of voxel centres ``origin + voxel_size * (i, j, k)``. :func:`carve` keeps a
voxel when its centre projects inside the silhouette in enough cameras. The camera geometry runs through kornia
(:func:`kornia.geometry.camera.perspective.project_points`, then
:func:`kornia.geometry.conversions.normalize_pixel_coordinates`) once per rig and grid (cached, see
:func:`project_grid`); the silhouettes are then read with ``torch.nn.functional.grid_sample`` (nearest,
``align_corners=True``, kornia's pixel convention) for all cameras of a frame at once.

Seen and unseen voxels: a camera *sees* a voxel when its centre is in front of the camera (``z > 0``) and its
nearest pixel centre is a pixel of the image. With ``unseen="carve"`` (the default) a camera that does not see a
voxel votes "empty" for it, as if the voxel were outside that camera's silhouette: the hull is confined to the
region every counted camera sees. With ``unseen="ignore"`` such a camera abstains and counts towards
``min_cameras`` as if it agreed; a voxel still needs at least one camera that sees it inside its silhouette.

Shapes: ``B`` frames, ``C`` cameras, ``H``/``W`` image, ``X``/``Y``/``Z`` grid, ``N`` points (padded).
"""

from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from collections.abc import Sequence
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
from torchhand.observe.render import dilate as _dilate

__all__ = [
    "Grid",
    "GridProjection",
    "project_grid",
    "clear_projection_cache",
    "carve",
    "occupancy_to_points",
    "points_to_occupancy",
]

_OUTSIDE = -4.0  # normalised coordinate of unseen voxels: outside [-1, 1], so grid_sample reads zero there


@dataclass
class Grid:
    """A regular voxel grid.

    Attributes:
        origin: world position ``(3,)`` of the centre of voxel ``(0, 0, 0)`` (metres); a sequence becomes a
            float64 tensor.
        voxel_size: edge length of a voxel (metres, ``> 0``).
        shape: number of voxels ``(X, Y, Z)`` along the world ``x``, ``y``, ``z`` axes.

    Voxel ``(i, j, k)`` is centred at ``origin + voxel_size * (i, j, k)`` and spans half a voxel on each side.
    """

    origin: torch.Tensor
    voxel_size: float
    shape: tuple[int, int, int]

    def __post_init__(self) -> None:
        if not isinstance(self.origin, torch.Tensor):
            self.origin = torch.as_tensor(self.origin, dtype=torch.float64)
        self.origin = self.origin.detach()
        check_tensor(self.origin, "3", "origin")
        try:
            vs = float(self.voxel_size)
        except (TypeError, ValueError):
            raise TorchhandError(f"voxel_size: expected a positive float, got {self.voxel_size!r}") from None
        if not (vs > 0 and math.isfinite(vs)):
            raise TorchhandError(f"voxel_size: expected a positive finite float, got {self.voxel_size!r}")
        self.voxel_size = vs
        try:
            shape = tuple(int(s) for s in self.shape)
        except (TypeError, ValueError):
            raise ShapeError(f"shape: expected three positive ints (X, Y, Z), got {self.shape!r}") from None
        if len(shape) != 3 or any(s < 1 for s in shape):
            raise ShapeError(f"shape: expected three positive ints (X, Y, Z), got {self.shape!r}")
        self.shape = shape

    @property
    def num_voxels(self) -> int:
        """``X * Y * Z``."""
        return self.shape[0] * self.shape[1] * self.shape[2]

    def key(self) -> tuple:
        """A hashable description of the grid (for caches)."""
        return (tuple(float(v) for v in self.origin.tolist()), self.voxel_size, self.shape)

    def centers(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> torch.Tensor:
        """Voxel centres ``(X, Y, Z, 3)`` in the world (default dtype/device: the origin's)."""
        dtype = dtype or self.origin.dtype
        device = device if device is not None else self.origin.device
        org = self.origin.to(device=device, dtype=torch.float64)
        axes = [
            org[d] + self.voxel_size * torch.arange(n, device=device, dtype=torch.float64)
            for d, n in enumerate(self.shape)
        ]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).to(dtype)

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The outer faces of the grid: ``(lo (3,), hi (3,))`` with ``lo = origin - voxel_size / 2``."""
        n = torch.tensor(self.shape, dtype=self.origin.dtype, device=self.origin.device)
        lo = self.origin - self.voxel_size / 2
        return lo, lo + n * self.voxel_size

    def to_index(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Integer voxel indices ``(..., 3)`` of world points ``(..., 3)`` and whether each is inside ``(...)``."""
        org = self.origin.to(device=points.device, dtype=torch.float64)
        idx = torch.round((points.to(torch.float64) - org) / self.voxel_size).long()
        size = torch.tensor(self.shape, device=points.device)
        inside = ((idx >= 0) & (idx < size)).all(-1)
        return idx, inside

    # ------------------------------------------------------------------------------------------ builders
    @classmethod
    def from_box(
        cls,
        lo: torch.Tensor | Sequence[float],
        hi: torch.Tensor | Sequence[float],
        voxel_size: float,
        shape: Sequence[int] | None = None,
        dtype: torch.dtype | None = None,
    ) -> Grid:
        """The grid of ``voxel_size`` voxels centred on the box ``[lo, hi]`` that covers it.

        With ``shape`` given, the grid has that shape (centred on the box) whether or not it covers the box. The
        origin (on the CPU) takes ``dtype``, by default ``lo``'s if it is a floating tensor, else float64.
        """
        if dtype is None:
            floating = isinstance(lo, torch.Tensor) and torch.is_floating_point(lo)
            dtype = lo.dtype if floating else torch.float64
        lo = torch.as_tensor(lo, dtype=torch.float64).detach().cpu().reshape(-1)
        hi = torch.as_tensor(hi, dtype=torch.float64).detach().cpu().reshape(-1)
        check_tensor(lo, "3", "lo")
        check_tensor(hi, "3", "hi")
        if bool((hi < lo).any()):
            raise TorchhandError(f"box: expected lo <= hi, got lo={lo.tolist()} hi={hi.tolist()}")
        if not (float(voxel_size) > 0):
            raise TorchhandError(f"voxel_size: expected > 0, got {voxel_size!r}")
        vs = float(voxel_size)
        if shape is None:
            n = torch.clamp(torch.ceil((hi - lo) / vs - 1e-9), min=1).long()
        else:
            n = torch.tensor([int(s) for s in shape])
            if n.shape != (3,) or bool((n < 1).any()):
                raise ShapeError(f"shape: expected three positive ints (X, Y, Z), got {shape!r}")
        center = (lo + hi) / 2
        origin = center - (n.to(torch.float64) - 1) / 2 * vs
        return cls(origin.to(dtype), vs, tuple(int(s) for s in n.tolist()))

    @classmethod
    def around_points(
        cls,
        points: torch.Tensor,
        voxel_size: float,
        margin: float = 0.02,
        mask: torch.Tensor | None = None,
        shape: Sequence[int] | None = None,
    ) -> Grid:
        """A grid around points (e.g. a pose estimate's keypoints) that follows the hand.

        Args:
            points: ``(N, 3)`` or ``(B, N, 3)`` world points; the grid covers all valid points of all frames.
            voxel_size: voxel edge (metres).
            margin: added on every side of the points' bounding box (metres, ``>= 0``).
            mask: optional ``(N,)`` or ``(B, N)`` bool, the valid points.
            shape: optional fixed ``(X, Y, Z)`` (centred on the box; covers it only if large enough).

        Raises:
            ObservationError: no valid point.
        """
        check_tensor(points, "... N 3", "points")
        if points.dim() not in (2, 3):
            raise ShapeError(f"points: expected shape (N, 3) or (B, N, 3), got {tuple(points.shape)}")
        if mask is not None:
            if mask.shape != points.shape[:-1]:
                raise ShapeError(f"mask: expected shape {tuple(points.shape[:-1])}, got {tuple(mask.shape)}")
            if mask.dtype != torch.bool:
                raise DTypeError(f"mask: expected a bool tensor, got {mask.dtype}")
            pts = points[mask]
        else:
            pts = points.reshape(-1, 3)
        if pts.shape[0] == 0:
            raise ObservationError("around_points: no valid point to build a grid around")
        if margin < 0:
            raise TorchhandError(f"margin: expected >= 0, got {margin!r}")
        lo = pts.amin(0).detach().to("cpu", torch.float64) - margin
        hi = pts.amax(0).detach().to("cpu", torch.float64) + margin
        return cls.from_box(lo, hi, voxel_size, shape=shape, dtype=points.dtype)

    @classmethod
    def from_silhouettes(
        cls,
        silhouettes: torch.Tensor,
        cameras: Cameras,
        voxel_size: float,
        coarse: int = 32,
        margin: float | None = None,
        box: tuple[torch.Tensor, torch.Tensor] | None = None,
        min_cameras: int | None = None,
    ) -> Grid:
        """A grid around the intersection of the silhouettes' viewing cones (the visual hull's bounding box).

        Two coarse passes of ``coarse^3`` voxels, each keeping a voxel whose projected box (the bounding
        rectangle of its 8 projected corners) touches a silhouette pixel in at least ``min_cameras`` cameras
        (default all): the first over ``box``, the second over the first pass's kept voxels. This test is
        conservative, so the box found contains the hull that :func:`carve` finds with its defaults
        (``dilate=0``, ``unseen="carve"``, the same ``min_cameras``); ``margin`` (default two voxels, which also
        absorbs a small ``dilate``) is then added on every side.

        Args:
            silhouettes: ``(C, H, W)`` bool/uint8/float silhouettes of one frame.
            cameras: the rig (``C`` cameras, image size ``(H, W)``).
            voxel_size: voxel edge of the returned grid (metres).
            coarse: voxels per axis of the coarse passes.
            margin: metres added around the hull's box (default ``2 * voxel_size``).
            box: ``(lo (3,), hi (3,))`` to search in. Default: a cube centred on the point nearest to all optical
                axes, of half-side the largest camera distance to it; it is doubled (twice at most) while the
                kept voxels touch its boundary.
            min_cameras: cameras that must agree (default all ``C``).

        Raises:
            ObservationError: empty hull, or a single camera without ``box`` (its cone is unbounded).
        """
        C = cameras.num_cameras
        sil = _binary_silhouettes(silhouettes[None] if silhouettes.dim() == 3 else silhouettes, cameras)
        if sil.shape[0] != 1:
            raise ShapeError(f"silhouettes: expected shape (C, H, W) of one frame, got {tuple(silhouettes.shape)}")
        sil = sil[0]
        m = _check_min_cameras(min_cameras, C)
        coarse = int(coarse)
        if coarse < 2:
            raise TorchhandError(f"coarse: expected an int >= 2, got {coarse!r}")
        margin = 2 * float(voxel_size) if margin is None else float(margin)
        cams = cameras.to(dtype=torch.float64)
        integral = F.pad(sil.to(torch.int32).cumsum(-1).cumsum(-2), (1, 0, 1, 0))  # (C, H+1, W+1)
        if box is None:
            if C < 2:
                raise ObservationError("from_silhouettes: one camera's viewing cone is unbounded; pass box=(lo, hi)")
            center = _nearest_point_to_axes(cams)
            half = float((cams.centers() - center).norm(dim=-1).max())
            lo, hi = center - half, center + half
            grow = 2
        else:
            lo = torch.as_tensor(box[0], dtype=torch.float64, device=cams.device).reshape(3)
            hi = torch.as_tensor(box[1], dtype=torch.float64, device=cams.device).reshape(3)
            grow = 0
        while True:
            keep = _conservative_keep(integral, cams, lo, hi, coarse, m)
            if not bool(keep.any()):
                raise ObservationError(
                    f"from_silhouettes: empty hull (no region projects into the silhouettes of {m} of {C} cameras)"
                )
            touches = bool(
                keep[0].any()
                | keep[-1].any()
                | keep[:, 0].any()
                | keep[:, -1].any()
                | keep[:, :, 0].any()
                | keep[:, :, -1].any()
            )
            if not touches:
                break
            if grow == 0:
                if box is None:
                    warnings.warn("from_silhouettes: the hull reaches the search box; it may be cut off", stacklevel=2)
                break
            c, h = (lo + hi) / 2, (hi - lo)
            lo, hi = c - h, c + h
            grow -= 1
        lo, hi = _kept_bounds(keep, lo, hi)
        keep = _conservative_keep(integral, cams, lo, hi, coarse, m)
        if bool(keep.any()):
            lo, hi = _kept_bounds(keep, lo, hi)
        return cls.from_box(lo.cpu() - margin, hi.cpu() + margin, voxel_size, dtype=cameras.dtype)


def _nearest_point_to_axes(cams: Cameras) -> torch.Tensor:
    """Least-squares point nearest to all optical axes ``(3,)`` (the centroid of the centres if ill-posed)."""
    c = cams.centers()
    d = cams.view_directions()
    eye = torch.eye(3, dtype=c.dtype, device=c.device)
    P = eye - d[:, :, None] * d[:, None, :]  # projectors orthogonal to each axis
    A = P.sum(0)
    b = (P @ c[..., None]).sum(0)[:, 0]
    evals = torch.linalg.eigvalsh(A)
    if float(evals[0]) < 1e-3 * float(evals[-1]):
        return c.mean(0)
    return torch.linalg.solve(A, b)


def _conservative_keep(
    integral: torch.Tensor, cams: Cameras, lo: torch.Tensor, hi: torch.Tensor, n: int, m: int
) -> torch.Tensor:
    """``(n, n, n)`` bool: voxels of ``[lo, hi]`` whose projected bounding rectangle touches a silhouette pixel
    in at least ``m`` cameras (a voxel straddling a camera's plane counts as touching there)."""
    C = cams.num_cameras
    H, W = cams.image_size
    steps = torch.linspace(0, 1, n + 1, dtype=torch.float64, device=lo.device)
    axes = [lo[d] + (hi[d] - lo[d]) * steps for d in range(3)]
    verts = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    uv, z = cams.project(verts)  # (C, V, 2), (C, V)
    uv = uv.to(torch.float32).reshape(C, n + 1, n + 1, n + 1, 2)
    z = z.to(torch.float32).reshape(C, n + 1, n + 1, n + 1)

    def reduce(x: torch.Tensor, op) -> torch.Tensor:
        # over the 8 corners of each voxel, one axis at a time
        x = op(x[:, :-1], x[:, 1:])
        x = op(x[:, :, :-1], x[:, :, 1:])
        return op(x[:, :, :, :-1], x[:, :, :, 1:])

    umin, umax = reduce(uv[..., 0], torch.minimum), reduce(uv[..., 0], torch.maximum)
    vmin, vmax = reduce(uv[..., 1], torch.minimum), reduce(uv[..., 1], torch.maximum)
    zmin, zmax = reduce(z, torch.minimum), reduce(z, torch.maximum)
    straddle = (zmin <= 0) & (zmax > 0)
    front = zmin > 0
    p0 = torch.where(straddle, 0, torch.ceil(umin - 0.5)).clamp(-1, W).long()
    p1 = torch.where(straddle, W - 1, torch.floor(umax + 0.5)).clamp(-1, W).long()
    q0 = torch.where(straddle, 0, torch.ceil(vmin - 0.5)).clamp(-1, H).long()
    q1 = torch.where(straddle, H - 1, torch.floor(vmax + 0.5)).clamp(-1, H).long()
    p0c, p1c = p0.clamp(0, W - 1), p1.clamp(0, W - 1)
    q0c, q1c = q0.clamp(0, H - 1), q1.clamp(0, H - 1)
    nonempty = (p0 <= p1) & (q0 <= q1) & (p1 >= 0) & (p0 <= W - 1) & (q1 >= 0) & (q0 <= H - 1)
    flat = integral.reshape(C, -1)
    stride = W + 1

    def at(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        return torch.gather(flat, 1, (q * stride + p).reshape(C, -1)).reshape(q.shape)

    count = at(q1c + 1, p1c + 1) - at(q0c, p1c + 1) - at(q1c + 1, p0c) + at(q0c, p0c)
    hit = (count > 0) & nonempty & (front | straddle)
    return hit.sum(0) >= m


def _kept_bounds(keep: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World box ``(lo, hi)`` of the kept voxels of an ``(n, n, n)`` mask over ``[lo, hi]``."""
    n = keep.shape[0]
    step = (hi - lo) / n
    new_lo, new_hi = lo.clone(), hi.clone()
    for d in range(3):
        other = tuple(e for e in range(3) if e != d)
        idx = torch.nonzero(keep.any(dim=other)).flatten()
        new_lo[d] = lo[d] + step[d] * int(idx.min())
        new_hi[d] = lo[d] + step[d] * (int(idx.max()) + 1)
    return new_lo, new_hi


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


_CACHE: OrderedDict[tuple, GridProjection] = OrderedDict()
_CACHE_SIZE = 4


def clear_projection_cache() -> None:
    """Forget the cached grid projections of :func:`project_grid`."""
    _CACHE.clear()


def _rig_key(cameras: Cameras) -> tuple:
    return (
        tuple(cameras.K.detach().flatten().tolist()),
        tuple(cameras.T_cam_world.detach().flatten().tolist()),
        cameras.image_size,
        cameras.dtype,
        str(cameras.device),
    )


def project_grid(cameras: Cameras, grid: Grid, cache: bool = True) -> GridProjection:
    """Project the voxel centres of ``grid`` into every camera, with kornia, in the rig's dtype and device.

    The camera-frame centres are built from the grid's three axes (no ``(C, X*Y*Z, 3)`` matmul), projected with
    :func:`kornia.geometry.camera.perspective.project_points` and normalised with
    :func:`kornia.geometry.conversions.normalize_pixel_coordinates`. Results are cached (the last four rig/grid
    pairs, keyed by their values); pass ``cache=False`` to bypass, :func:`clear_projection_cache` to empty.
    """
    key = (_rig_key(cameras), grid.key()) if cache else None
    if key is not None and key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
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
    if key is not None:
        _CACHE[key] = proj
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return proj


# ---------------------------------------------------------------------------------------------------- carving
def _binary_silhouettes(silhouettes: torch.Tensor, cameras: Cameras) -> torch.Tensor:
    """Check ``(B, C, H, W)`` silhouettes against the rig and return them as bool."""
    C = cameras.num_cameras
    H, W = cameras.image_size
    check_shape(silhouettes, f"B {C} {H} {W}", "silhouettes")
    if silhouettes.device != cameras.device:
        raise TorchhandError(f"silhouettes on {silhouettes.device}, cameras on {cameras.device}")
    if silhouettes.dtype == torch.bool:
        return silhouettes
    if torch.is_floating_point(silhouettes):
        return silhouettes > 0.5
    if silhouettes.dtype == torch.uint8:
        return silhouettes != 0
    raise DTypeError(f"silhouettes: expected bool, uint8 or floating dtype, got {silhouettes.dtype}")


def _check_min_cameras(min_cameras: int | None, C: int) -> int:
    if min_cameras is None:
        return C
    if int(min_cameras) != min_cameras or not 1 <= min_cameras <= C:
        raise TorchhandError(f"min_cameras: expected an int in [1, {C}], got {min_cameras!r}")
    return int(min_cameras)


def carve(
    silhouettes: torch.Tensor,
    cameras: Cameras,
    grid: Grid,
    min_cameras: int | None = None,
    dilate: int = 0,
    unseen: str = "carve",
    allow_empty: bool = False,
    projection: GridProjection | None = None,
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
        projection: a precomputed :func:`project_grid` (default: computed or taken from the cache).

    Returns:
        occupancy ``(B, X, Y, Z)`` bool on the rig's device.

    Raises:
        ShapeError / DTypeError: silhouettes that do not match the rig.
        ObservationError: a camera that sees no voxel of the grid; a grid that no ``min_cameras`` cameras see
            together (``unseen="carve"``); an empty hull for some frames (naming them) unless ``allow_empty``.
    """
    sil = _binary_silhouettes(silhouettes, cameras)
    B = sil.shape[0]
    C = cameras.num_cameras
    m = _check_min_cameras(min_cameras, C)
    if unseen not in ("carve", "ignore"):
        raise TorchhandError(f"unseen: expected 'carve' or 'ignore', got {unseen!r}")
    if int(dilate) != dilate or dilate < 0:
        raise TorchhandError(f"dilate: expected an int >= 0, got {dilate!r}")
    proj = project_grid(cameras, grid) if projection is None else projection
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
        sil = _dilate(sil, int(dilate))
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
