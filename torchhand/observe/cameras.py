"""Calibrated pinhole camera rigs: projection, camera centres, JSON files and a default rig around the hand.

Conventions (OpenCV, the same as kornia's :class:`~kornia.geometry.camera.PinholeCamera`):

- ``T_cam_world`` maps world points into the camera frame, ``x_cam = R x_world + t``; the camera looks along its
  ``+z`` axis, ``x`` points right in the image and ``y`` down.
- A camera-frame point projects to the pixel ``(u, v) = (K x_cam)[:2] / z``: ``u`` runs along the image width
  (columns), ``v`` along the height (rows), and pixel centres are integers, so a centred principal point is
  ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2``.
- Lengths are metres. Shapes use ``C`` cameras, ``N`` points, ``H``/``W`` image height and width.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from torchhand.atomic import atomic_write_text
from torchhand.errors import (
    DeviceError,
    FileFormatError,
    ObservationError,
    ShapeError,
    TorchhandError,
    check_same_device,
    check_tensor,
)

__all__ = ["Cameras", "default_rig", "look_at", "check_visibility"]

_FORMAT = "torchhand.cameras"
_VERSION = 1
_ROTATION_TOL = 1e-4
# Half-width (m) of the hand-sized region that the default rig frames: a 0.25 m wide region around the centre.
_HAND_HALF_WIDTH = 0.125
# Fraction of the image (half-width) that this region's bounding sphere fills in the default rig.
_FILL = 0.9


def _check_image_size(image_size: Any) -> tuple[int, int]:
    try:
        h, w = (int(s) for s in image_size)
        ok = all(float(s) == int(s) for s in image_size)
    except (TypeError, ValueError):
        raise ShapeError(f"image_size: expected a pair of positive ints (H, W), got {image_size!r}") from None
    if not ok or h < 1 or w < 1:
        raise ShapeError(f"image_size: expected a pair of positive ints (H, W), got {image_size!r}")
    return h, w


@dataclass
class Cameras:
    """A rig of ``C`` calibrated pinhole cameras that share one image size.

    Attributes:
        K: intrinsics ``(C, 3, 3)``, ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with ``fx, fy > 0``.
        T_cam_world: extrinsics ``(C, 4, 4)``, world-to-camera rigid transforms ``[[R, t], [0, 1]]``.
        image_size: ``(H, W)`` in pixels.

    Both tensors must be floating point, finite, of one dtype and on one device; ``R`` must be a rotation
    (orthonormal, ``det R = +1``, to within ``1e-4``). Bad input raises :class:`~torchhand.errors.ShapeError`,
    :class:`~torchhand.errors.DTypeError`, :class:`~torchhand.errors.NonFiniteError`,
    :class:`~torchhand.errors.DeviceError` or :class:`~torchhand.errors.TorchhandError` (not a rotation,
    non-positive focal length), each naming what was expected and what came.
    """

    K: torch.Tensor
    T_cam_world: torch.Tensor
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        self.image_size = _check_image_size(self.image_size)
        sizes = check_tensor(self.K, "C 3 3", "K")
        check_tensor(self.T_cam_world, "C 4 4", "T_cam_world")
        if self.T_cam_world.shape[0] != sizes["C"]:
            raise ShapeError(
                f"T_cam_world: expected shape ({sizes['C']}, 4, 4) to match K's {sizes['C']} cameras, "
                f"got {tuple(self.T_cam_world.shape)}"
            )
        if sizes["C"] < 1:
            raise ShapeError("K: expected at least one camera, got shape (0, 3, 3)")
        check_same_device(self.K, self.T_cam_world, names=("K", "T_cam_world"))
        if self.K.dtype != self.T_cam_world.dtype:
            raise TorchhandError(
                f"K and T_cam_world: expected one dtype, got K {self.K.dtype} and T_cam_world {self.T_cam_world.dtype}"
            )
        K = self.K.detach().to(torch.float64)
        T = self.T_cam_world.detach().to(torch.float64)
        fx, fy = K[:, 0, 0], K[:, 1, 1]
        bad = torch.nonzero((fx <= 0) | (fy <= 0)).flatten().tolist()
        if bad:
            raise TorchhandError(
                f"K: expected positive focal lengths fx, fy; camera(s) {bad} have "
                f"fx={fx[bad].tolist()}, fy={fy[bad].tolist()}"
            )
        last = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64, device=K.device)
        err = (K[:, 2, :] - last).abs().amax(-1)
        bad = torch.nonzero(err > 1e-6).flatten().tolist()
        if bad:
            raise TorchhandError(
                f"K: expected last row [0, 0, 1] and K[1, 0] = 0; camera(s) {bad} have last row {K[bad, 2, :].tolist()}"
            )
        if bool((K[:, 1, 0].abs() > 1e-6).any()):
            raise TorchhandError(f"K: expected K[1, 0] = 0 (upper-triangular), got {K[:, 1, 0].tolist()}")
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=T.device)
        err = (T[:, 3, :] - bottom).abs().amax(-1)
        bad = torch.nonzero(err > 1e-6).flatten().tolist()
        if bad:
            raise TorchhandError(
                f"T_cam_world: expected bottom row [0, 0, 0, 1]; camera(s) {bad} have {T[bad, 3, :].tolist()}"
            )
        R = T[:, :3, :3]
        eye = torch.eye(3, dtype=torch.float64, device=R.device)
        ortho = (R @ R.transpose(-1, -2) - eye).abs().flatten(1).amax(-1)
        det = torch.linalg.det(R)
        bad = torch.nonzero((ortho > _ROTATION_TOL) | ((det - 1).abs() > _ROTATION_TOL)).flatten().tolist()
        if bad:
            raise TorchhandError(
                f"T_cam_world: expected a rotation block (R R^T = I, det R = +1 within {_ROTATION_TOL}); "
                f"camera(s) {bad} have max |R R^T - I| = {ortho[bad].tolist()} and det R = {det[bad].tolist()}"
            )

    # ----------------------------------------------------------------------------------------------- basics
    @property
    def num_cameras(self) -> int:
        """Number of cameras ``C``."""
        return int(self.K.shape[0])

    @property
    def dtype(self) -> torch.dtype:
        return self.K.dtype

    @property
    def device(self) -> torch.device:
        return self.K.device

    @property
    def R(self) -> torch.Tensor:
        """World-to-camera rotations ``(C, 3, 3)``."""
        return self.T_cam_world[:, :3, :3]

    @property
    def t(self) -> torch.Tensor:
        """World-to-camera translations ``(C, 3)``."""
        return self.T_cam_world[:, :3, 3]

    def __len__(self) -> int:
        return self.num_cameras

    def __getitem__(self, index: int | slice | Sequence[int] | torch.Tensor) -> Cameras:
        """A sub-rig: ``cameras[2]``, ``cameras[:4]`` or ``cameras[[0, 3]]`` (always a rig, never one matrix)."""
        if isinstance(index, int):
            index = [index]
        return Cameras(self.K[index], self.T_cam_world[index], self.image_size)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Cameras:
        """A copy on ``device`` and/or in floating ``dtype`` (``None`` keeps the current one)."""
        return Cameras(
            self.K.to(device=device, dtype=dtype), self.T_cam_world.to(device=device, dtype=dtype), self.image_size
        )

    # ------------------------------------------------------------------------------------------- geometry
    def world_to_camera(self, points: torch.Tensor) -> torch.Tensor:
        """Camera-frame coordinates of world points ``(..., N, 3)`` in every camera: ``(..., C, N, 3)``.

        Computed in the rig's dtype, on its device (the points must be there too).
        """
        check_tensor(points, "... N 3", "points", finite=False)
        if points.device != self.device:
            raise DeviceError(f"points on {points.device}, cameras on {self.device}: move one with .to(...)")
        pts = points.to(self.dtype).unsqueeze(-3)  # (..., 1, N, 3)
        return pts @ self.R.transpose(-1, -2) + self.t[:, None, :]

    def project(self, points: torch.Tensor, eps: float = 1e-12) -> tuple[torch.Tensor, torch.Tensor]:
        """Project world points ``(..., N, 3)`` into every camera.

        Returns:
            uv: pixel coordinates ``(..., C, N, 2)``, ``(u, v)`` = (column, row) with integer pixel centres.
            depth: camera-frame ``z`` ``(..., C, N)``. Only points with ``depth > 0`` are in front of the
            camera; for the others ``uv`` is meaningless (computed with ``|z|`` clamped to ``eps`` so that it
            stays finite).
        """
        x_cam = self.world_to_camera(points)
        z = x_cam[..., 2]
        z_safe = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
        p = x_cam @ self.K.transpose(-1, -2)
        uv = p[..., :2] / z_safe[..., None]
        return uv, z

    def centers(self) -> torch.Tensor:
        """Camera centres in the world frame ``(C, 3)``: ``-R^T t``."""
        return -(self.R.transpose(-1, -2) @ self.t[..., None])[..., 0]

    def view_directions(self) -> torch.Tensor:
        """Unit optical axes (the camera ``+z`` axis) in the world frame ``(C, 3)``."""
        return self.R[:, 2, :]

    def in_image(self, uv: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Whether projected points fall on a pixel of the image and in front of the camera.

        Args:
            uv: ``(..., 2)`` pixel coordinates, as :meth:`project` returns them.
            depth: ``(...)`` camera-frame depths.

        Returns:
            ``(...)`` bool: ``depth > 0`` and ``-0.5 <= u < W - 0.5``, ``-0.5 <= v < H - 0.5`` (the point's
            nearest pixel centre is a pixel of the image).
        """
        h, w = self.image_size
        u, v = uv[..., 0], uv[..., 1]
        return (depth > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)

    def pinhole(self):
        """The rig as a kornia :class:`~kornia.geometry.camera.PinholeCamera` batch of ``C`` cameras.

        Intrinsics are embedded as ``(C, 4, 4)``; extrinsics are ``T_cam_world`` (kornia's convention too).
        """
        from kornia.geometry.camera import PinholeCamera

        c = self.num_cameras
        intrinsics = torch.zeros(c, 4, 4, dtype=self.dtype, device=self.device)
        intrinsics[:, :3, :3] = self.K
        intrinsics[:, 3, 3] = 1.0
        h, w = self.image_size
        height = torch.full((c,), float(h), dtype=self.dtype, device=self.device)
        width = torch.full((c,), float(w), dtype=self.dtype, device=self.device)
        return PinholeCamera(intrinsics, self.T_cam_world.clone(), height, width)

    # -------------------------------------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready description (float64 values, so a round trip through JSON is exact)."""
        return {
            "format": _FORMAT,
            "version": _VERSION,
            "image_size": list(self.image_size),
            "K": self.K.detach().to("cpu", torch.float64).tolist(),
            "T_cam_world": self.T_cam_world.detach().to("cpu", torch.float64).tolist(),
        }

    @classmethod
    def from_dict(
        cls,
        data: Any,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        source: str = "camera description",
    ) -> Cameras:
        """Build a rig from :meth:`to_dict` output; a malformed description raises ``FileFormatError``."""
        if not isinstance(data, dict):
            raise FileFormatError(f"{source}: expected a JSON object, got {type(data).__name__}")
        if data.get("format") != _FORMAT:
            raise FileFormatError(f'{source}: expected "format": "{_FORMAT}", got {data.get("format")!r}')
        if data.get("version") != _VERSION:
            raise FileFormatError(f'{source}: expected "version": {_VERSION}, got {data.get("version")!r}')
        missing = [k for k in ("image_size", "K", "T_cam_world") if k not in data]
        if missing:
            raise FileFormatError(f"{source}: missing key(s) {missing}")
        try:
            K = torch.tensor(data["K"], dtype=torch.float64)
            T = torch.tensor(data["T_cam_world"], dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise FileFormatError(f'{source}: "K" and "T_cam_world" must be nested lists of numbers ({exc})') from None
        try:
            cams = cls(K, T, data["image_size"])
        except TorchhandError as exc:
            raise FileFormatError(f"{source}: invalid cameras: {exc}") from exc
        return cams.to(device=device, dtype=dtype)

    def to_json(self) -> str:
        """The rig as JSON text."""
        return json.dumps(self.to_dict(), indent=1)

    @classmethod
    def from_json(
        cls, text: str, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
    ) -> Cameras:
        """Parse :meth:`to_json` text; malformed text raises :class:`~torchhand.errors.FileFormatError`."""
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, TypeError) as exc:
            raise FileFormatError(f"camera file: not valid JSON ({exc})") from None
        return cls.from_dict(data, dtype=dtype, device=device, source="camera file")

    def save(self, path: str | os.PathLike) -> None:
        """Write the rig as JSON, atomically (a temporary file in the same folder, then ``os.replace``)."""
        atomic_write_text(path, self.to_json())

    @classmethod
    def load(
        cls, path: str | os.PathLike, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
    ) -> Cameras:
        """Read a rig written by :meth:`save`; a malformed file raises :class:`~torchhand.errors.FileFormatError`
        naming the file (a missing file raises ``FileNotFoundError``)."""
        text = Path(path).read_text()
        try:
            return cls.from_json(text, dtype=dtype, device=device)
        except FileFormatError as exc:
            raise FileFormatError(f"{path}: {exc}") from None


# ------------------------------------------------------------------------------------------------ builders
def look_at(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor | None = None) -> torch.Tensor:
    """World-to-camera transforms ``(C, 4, 4)`` of cameras at ``eye (C, 3)`` looking at ``target (C, 3)``.

    The image's up direction (``-y`` of the camera) follows the projection of ``up`` (default world ``+z``);
    where the view direction is (nearly) parallel to ``up``, world ``+y`` is used instead.
    """
    check_tensor(eye, "C 3", "eye")
    check_tensor(target, "C 3", "target")
    if up is None:
        up = torch.tensor([0.0, 0.0, 1.0], dtype=eye.dtype, device=eye.device)
    forward = target - eye
    dist = forward.norm(dim=-1, keepdim=True)
    if bool((dist < 1e-9).any()):
        raise TorchhandError("look_at: eye and target coincide for some camera")
    z = forward / dist
    up = up.to(eye).expand_as(z)
    alt = torch.tensor([0.0, 1.0, 0.0], dtype=eye.dtype, device=eye.device).expand_as(z)
    parallel = torch.linalg.cross(z, up).norm(dim=-1, keepdim=True) < 1e-6
    up = torch.where(parallel, alt, up)
    x = torch.linalg.cross(z, up)
    x = x / x.norm(dim=-1, keepdim=True)
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z], dim=-2)  # rows: camera axes in world coordinates
    T = torch.zeros(eye.shape[0], 4, 4, dtype=eye.dtype, device=eye.device)
    T[:, :3, :3] = R
    T[:, :3, 3] = -(R @ eye[..., None])[..., 0]
    T[:, 3, 3] = 1.0
    return T


def default_rig(
    num_cameras: int = 8,
    distance: float = 0.45,
    resolution: int = 256,
    center: Sequence[float] | torch.Tensor = (0.0, 0.0, 0.0),
    fov_deg: float | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Cameras:
    """A rig of ``num_cameras`` cameras spread over a sphere around ``center``, all looking at it.

    Camera ``i`` sits on a Fibonacci sphere of radius ``distance``: height ``z_i = 1 - (2 i + 1) / C`` (times
    ``distance``) and azimuth ``i`` times the golden angle, so for ``C >= 3`` the cameras are not coplanar and
    surround the centre from above and below (a tight visual hull). Images are square, ``resolution`` pixels, with
    a centred principal point. Unless ``fov_deg`` (full horizontal field of view) is given, the focal length makes
    the bounding sphere of a 0.25 m wide hand-sized region around the centre fill 90% of the image width.

    Returns:
        :class:`Cameras` with ``K (C, 3, 3)`` and ``T_cam_world (C, 4, 4)`` in ``dtype``.
    """
    if int(num_cameras) != num_cameras or num_cameras < 1:
        raise TorchhandError(f"num_cameras: expected an int >= 1, got {num_cameras!r}")
    if not distance > 0:
        raise TorchhandError(f"distance: expected > 0, got {distance!r}")
    if int(resolution) != resolution or resolution < 1:
        raise TorchhandError(f"resolution: expected an int >= 1, got {resolution!r}")
    n = int(num_cameras)
    c = torch.as_tensor(center, dtype=torch.float64).reshape(-1).cpu()
    if c.shape != (3,):
        raise ShapeError(f"center: expected shape (3,), got {tuple(c.shape)}")
    if fov_deg is None:
        if distance <= _HAND_HALF_WIDTH:
            raise TorchhandError(
                f"distance: {distance} m puts the cameras inside the 0.25 m hand region; pass fov_deg or a "
                f"larger distance"
            )
        tan_half = math.tan(math.asin(_HAND_HALF_WIDTH / distance))
        focal = _FILL * (resolution / 2.0) / tan_half
    else:
        if not 0 < fov_deg < 180:
            raise TorchhandError(f"fov_deg: expected in (0, 180), got {fov_deg!r}")
        focal = (resolution / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    i = torch.arange(n, dtype=torch.float64)
    zs = 1.0 - (2.0 * i + 1.0) / n
    rho = (1.0 - zs**2).clamp_min(0).sqrt()
    golden = math.pi * (3.0 - math.sqrt(5.0))
    phi = i * golden
    dirs = torch.stack([rho * torch.cos(phi), rho * torch.sin(phi), zs], dim=-1)
    eye = c + distance * dirs
    T = look_at(eye, c.expand(n, 3))
    cxy = (resolution - 1) / 2.0
    K = torch.tensor([[focal, 0.0, cxy], [0.0, focal, cxy], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return Cameras(K.expand(n, 3, 3).clone(), T, (int(resolution), int(resolution))).to(device=device, dtype=dtype)


# --------------------------------------------------------------------------------------------- visibility
def _box_corners(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """The 8 corners ``(8, 3)`` of the axis-aligned box ``[lo, hi]``."""
    bits = torch.tensor(
        [[(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], dtype=lo.dtype, device=lo.device
    )
    return lo + bits * (hi - lo)


def check_visibility(
    cameras: Cameras,
    points_or_box: torch.Tensor | tuple[torch.Tensor, torch.Tensor] | Sequence[Sequence[float]],
) -> None:
    """Raise unless every camera can see the scene.

    Args:
        cameras: the rig (``C`` cameras).
        points_or_box: either world points ``(N, 3)`` (a tensor), or a box given as a pair ``(lo, hi)`` of ``(3,)``
            corners (a tuple or list of two).

    The centre of interest is the mean of the points or the centre of the box. A camera fails when that centre is
    behind it or on its image plane (``z <= 0``), or when no part of the scene projects into its image: for points,
    none of them is in front of the camera and on a pixel; for a box, the bounding rectangle of its projected
    corners misses the image (a box that straddles the camera plane counts as seen).

    Raises:
        ObservationError: naming the failing camera indices and why.
    """
    is_box = isinstance(points_or_box, (tuple, list)) and len(points_or_box) == 2
    if is_box:
        lo = torch.as_tensor(points_or_box[0], dtype=cameras.dtype, device=cameras.device)
        hi = torch.as_tensor(points_or_box[1], dtype=cameras.dtype, device=cameras.device)
        check_tensor(lo.reshape(-1), "3", "box lo")
        check_tensor(hi.reshape(-1), "3", "box hi")
        lo, hi = lo.reshape(3), hi.reshape(3)
        if bool((hi < lo).any()):
            raise TorchhandError(f"box: expected lo <= hi, got lo={lo.tolist()} hi={hi.tolist()}")
        center = (lo + hi) / 2
        pts = _box_corners(lo, hi)
    else:
        if not isinstance(points_or_box, torch.Tensor):
            raise ShapeError(
                f"points_or_box: expected a (N, 3) tensor or a (lo, hi) pair, got {type(points_or_box).__name__}"
            )
        check_tensor(points_or_box, "N 3", "points")
        if points_or_box.device != cameras.device:
            raise DeviceError(f"points on {points_or_box.device}, cameras on {cameras.device}")
        if points_or_box.shape[0] == 0:
            raise ShapeError("points: expected at least one point, got shape (0, 3)")
        pts = points_or_box.to(cameras.dtype)
        center = pts.mean(0)
    _, z_center = cameras.project(center[None])
    behind = torch.nonzero(z_center[:, 0] <= 0).flatten().tolist()
    if behind:
        raise ObservationError(
            f"camera(s) {behind}: the centre of interest {center.tolist()} is behind the camera (depth "
            f"{z_center[behind, 0].tolist()} <= 0)"
        )
    uv, z = cameras.project(pts)  # (C, N, 2), (C, N)
    if is_box:
        h, w = cameras.image_size
        front = z > 0
        inf = torch.full_like(uv[..., 0], float("inf"))
        umin = torch.where(front, uv[..., 0], inf).amin(-1)
        umax = torch.where(front, uv[..., 0], -inf).amax(-1)
        vmin = torch.where(front, uv[..., 1], inf).amin(-1)
        vmax = torch.where(front, uv[..., 1], -inf).amax(-1)
        overlap = (umax >= -0.5) & (umin < w - 0.5) & (vmax >= -0.5) & (vmin < h - 0.5)
        seen = overlap | ~front.all(-1)
    else:
        seen = cameras.in_image(uv, z).any(-1)
    blind = torch.nonzero(~seen).flatten().tolist()
    if blind:
        what = "box" if is_box else f"{pts.shape[0]} point(s)"
        raise ObservationError(f"camera(s) {blind}: no part of the {what} projects into the image")
