"""Regular voxel grids: the lattice of voxel centres, the box around a visual hull, and silhouette checks.

A :class:`Grid` is a regular lattice of voxel centres ``origin + voxel_size * (i, j, k)``.
:meth:`Grid.from_silhouettes` finds a tight box around the visual hull of one frame's silhouettes without carving
a full grid.

Shapes: ``B`` frames, ``C`` cameras, ``H``/``W`` image, ``X``/``Y``/``Z`` grid.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from torchhand.errors import DTypeError, ObservationError, ShapeError, TorchhandError, check_shape, check_tensor
from torchhand.observe.cameras import Cameras

__all__ = ["MAX_VOXEL_SIZE", "check_voxel_size", "Grid", "binary_silhouettes", "check_min_cameras"]


#: the largest voxel edge (m) that still resolves a hand: a finger is about 0.02 m thick
MAX_VOXEL_SIZE = 0.02


def check_voxel_size(voxel_size: float, name: str = "voxel_size") -> float:
    """``voxel_size`` as a float; :class:`~torchhand.errors.TorchhandError` unless in ``(0, MAX_VOXEL_SIZE]``
    (a larger voxel makes a hand of a handful of voxels)."""
    ok = isinstance(voxel_size, int | float) and not isinstance(voxel_size, bool)
    if not ok or not 0 < voxel_size <= MAX_VOXEL_SIZE:
        raise TorchhandError(
            f"{name}: expected a voxel edge in (0, {MAX_VOXEL_SIZE}] m (a finger is about 0.02 m thick), "
            f"got {voxel_size!r}"
        )
    return float(voxel_size)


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
        sil = binary_silhouettes(silhouettes[None] if silhouettes.dim() == 3 else silhouettes, cameras)
        if sil.shape[0] != 1:
            raise ShapeError(f"silhouettes: expected shape (C, H, W) of one frame, got {tuple(silhouettes.shape)}")
        sil = sil[0]
        m = check_min_cameras(min_cameras, C)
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


def binary_silhouettes(silhouettes: torch.Tensor, cameras: Cameras) -> torch.Tensor:
    """Check silhouettes ``(B, C, H, W)`` against the rig and return them as bool (non-zero or ``> 0.5`` is on)."""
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


def check_min_cameras(min_cameras: int | None, C: int) -> int:
    """The number of cameras a voxel must be inside: ``min_cameras`` checked against ``C`` (``None``: all)."""
    if min_cameras is None:
        return C
    if int(min_cameras) != min_cameras or not 1 <= min_cameras <= C:
        raise TorchhandError(f"min_cameras: expected an int in [1, {C}], got {min_cameras!r}")
    return int(min_cameras)
