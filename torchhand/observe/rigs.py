"""Random camera rigs, and placing hands so that a rig sees them whole (synthetic training labels).

:func:`random_rig` draws ``C`` pinhole cameras around a target: azimuths spread evenly with jitter, elevations,
distances and focal lengths uniform within given ranges, a jittered principal point, an optional roll about the
optical axis; every camera looks straight at the target (it projects onto the principal point).
:func:`place_in_view` moves batched hand poses so that each hand lies fully inside at least ``k`` images,
redrawing the placements that fail, and reports how many draws were rejected.

Conventions as in :mod:`torchhand.observe.cameras` (OpenCV; metres; ``C`` cameras, ``B`` samples, ``H``/``W``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from torchhand.errors import ShapeError, TorchhandError, check_tensor
from torchhand.hand.model import HandModel
from torchhand.layout import PALM_T
from torchhand.observe.cameras import Cameras, look_at

__all__ = ["Placement", "random_rig", "place_in_view", "hand_points", "views_containing"]


def _range(value, label: str, lo_ok: float | None = None, hi_ok: float | None = None) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in value)
    except (TypeError, ValueError):
        raise TorchhandError(f"{label}: expected a pair (lo, hi) of numbers, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise TorchhandError(f"{label}: expected finite lo <= hi, got {value!r}")
    if (lo_ok is not None and lo <= lo_ok) or (hi_ok is not None and hi >= hi_ok):
        raise TorchhandError(f"{label}: expected values in ({lo_ok}, {hi_ok}), got {value!r}")
    return lo, hi


def random_rig(
    n_cameras: int,
    resolution: Sequence[int] = (256, 256),
    generator: torch.Generator | None = None,
    distance: Sequence[float] = (0.35, 0.6),
    elevation: Sequence[float] = (-30.0, 60.0),
    focal: Sequence[float] | None = None,
    fov: Sequence[float] | None = (45.0, 65.0),
    principal_jitter: float = 0.0,
    roll: float = 0.0,
    target: Sequence[float] | torch.Tensor = (0.0, 0.0, 0.0),
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Cameras:
    """``n_cameras`` random pinhole cameras around ``target``, each looking at it.

    Args:
        n_cameras: ``C >= 1``.
        resolution: image size ``(H, W)`` in pixels.
        generator: a seeded CPU ``torch.Generator`` (draws are made in float64 on the CPU).
        distance: range (metres) of the distance from each camera centre to the target (uniform).
        elevation: range (degrees, in ``(-90, 90)``) of the angle above the world ``x-y`` plane (uniform in
            degrees). Azimuths are spread evenly: camera ``i`` at ``a0 + 360 (i + u_i) / C`` degrees, ``a0`` and
            ``u_i`` uniform in ``[0, 360)`` and ``[0, 1)``.
        focal: range of the focal length ``fx = fy`` in pixels (uniform); overrides ``fov``.
        fov: range of the full horizontal field of view in degrees (uniform), used when ``focal`` is ``None``.
        principal_jitter: the principal point is the image centre ``((W - 1) / 2, (H - 1) / 2)`` plus a uniform
            offset in ``[-principal_jitter, principal_jitter]`` pixels along each axis.
        roll: maximum roll (degrees) about the optical axis, uniform in ``[-roll, roll]``; 0 keeps the world's
            ``+z`` up in every image (the :func:`~torchhand.observe.cameras.look_at` convention).
        target: the point ``(3,)`` every optical axis passes through.

    Returns:
        :class:`Cameras` with ``K (C, 3, 3)``, ``T_cam_world (C, 4, 4)`` in ``dtype`` on ``device``.
    """
    if int(n_cameras) != n_cameras or n_cameras < 1:
        raise TorchhandError(f"n_cameras: expected an int >= 1, got {n_cameras!r}")
    try:
        h, w = (int(x) for x in resolution)
    except (TypeError, ValueError):
        raise ShapeError(f"resolution: expected (H, W), got {resolution!r}") from None
    if h < 1 or w < 1:
        raise ShapeError(f"resolution: expected positive (H, W), got {resolution!r}")
    d_lo, d_hi = _range(distance, "distance", lo_ok=0.0)
    e_lo, e_hi = _range(elevation, "elevation", lo_ok=-90.0, hi_ok=90.0)
    if focal is not None:
        f_lo, f_hi = _range(focal, "focal", lo_ok=0.0)
    elif fov is not None:
        v_lo, v_hi = _range(fov, "fov", lo_ok=0.0, hi_ok=180.0)
    else:
        raise TorchhandError("random_rig: give a focal range (pixels) or a fov range (degrees)")
    if not (math.isfinite(principal_jitter) and principal_jitter >= 0):
        raise TorchhandError(f"principal_jitter: expected a number >= 0, got {principal_jitter!r}")
    if not (math.isfinite(roll) and 0 <= roll <= 180):
        raise TorchhandError(f"roll: expected degrees in [0, 180], got {roll!r}")
    c = torch.as_tensor(target, dtype=torch.float64).detach().cpu().reshape(-1)
    if c.shape != (3,):
        raise ShapeError(f"target: expected shape (3,), got {tuple(c.shape)}")
    n, f64 = int(n_cameras), torch.float64

    def uniform(lo: float, hi: float, size: int = n) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(size, generator=generator, dtype=f64)

    # draws in a fixed order: azimuth offset and jitter, elevation, distance, focal, principal point, roll
    a0 = uniform(0.0, 2 * math.pi, 1)
    azimuth = a0 + 2 * math.pi * (torch.arange(n, dtype=f64) + uniform(0.0, 1.0)) / n
    elev = torch.deg2rad(uniform(e_lo, e_hi))
    dist = uniform(d_lo, d_hi)
    if focal is not None:
        f = uniform(f_lo, f_hi)
    else:
        f = (w / 2.0) / torch.tan(torch.deg2rad(uniform(v_lo, v_hi)) / 2)
    pp = uniform(-principal_jitter, principal_jitter, 2 * n).reshape(n, 2)
    rolls = torch.deg2rad(uniform(-roll, roll))

    dirs = torch.stack([elev.cos() * azimuth.cos(), elev.cos() * azimuth.sin(), elev.sin()], -1)
    eye = c + dist[:, None] * dirs
    T = look_at(eye, c.expand(n, 3))
    cr, sr = rolls.cos(), rolls.sin()
    Rz = torch.zeros(n, 4, 4, dtype=f64)
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = cr, -sr, sr, cr
    Rz[:, 2, 2] = Rz[:, 3, 3] = 1.0
    T = Rz @ T  # roll about the camera's own z (the optical axis): the target stays on it
    K = torch.zeros(n, 3, 3, dtype=f64)
    K[:, 0, 0] = K[:, 1, 1] = f
    K[:, 0, 2] = (w - 1) / 2.0 + pp[:, 0]
    K[:, 1, 2] = (h - 1) / 2.0 + pp[:, 1]
    K[:, 2, 2] = 1.0
    return Cameras(K, T, (h, w)).to(device=device, dtype=dtype)


# ------------------------------------------------------------------------------------------------ placement
def hand_points(model: HandModel, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The points that bound a posed hand: the 21 keypoints and both ends of every solid cylinder.

    Returns:
        points: ``(B, 21 + 2 P, 3)``. radius: ``(21 + 2 P,)``: 0 for keypoints, the cylinder's radius for its
        ends (a cylinder lies inside the union of the two end spheres' convex hull, so a rig that sees both
        end spheres whole sees the cylinder whole).
    """
    keypoints = model.keypoints(poses)
    start, end, radius, _ = model.cylinders(poses)
    points = torch.cat([keypoints, start, end], -2)
    r = torch.cat([torch.zeros(keypoints.shape[-2], dtype=radius.dtype, device=radius.device), radius, radius])
    return points, r


def views_containing(cameras: Cameras, points: torch.Tensor, radius: torch.Tensor | None = None) -> torch.Tensor:
    """Which cameras see every sphere of a point set whole: ``(B, C)`` bool for ``points (B, N, 3)``.

    A sphere (centre, ``radius (N,)``, default 0) is inside an image when its whole image lies on pixels of it
    (the :meth:`Cameras.in_image` rule, ``-0.5 <= u < W - 0.5``) and it is in front of the camera. The sphere's
    image extent along ``u`` (``v``) is computed exactly from its tangent planes through the camera's ``y``
    (``x``) axis; a skew term in ``K`` is ignored for the radius margin.
    """
    check_tensor(points, "B N 3", "points", finite=False)
    x = cameras.world_to_camera(points)  # (B, C, N, 3)
    r = torch.zeros(points.shape[-2], dtype=x.dtype, device=x.device) if radius is None else radius.to(x)
    X, Y, Z = x.unbind(-1)
    K = cameras.K.to(x)
    fx, fy, s = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 1, None]
    cx, cy = K[:, 0, 2, None], K[:, 1, 2, None]
    h, w = cameras.image_size

    def extent(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        rho = torch.sqrt(a * a + Z * Z)
        ok = (Z > 0) & (rho > r)
        alpha = torch.asin((r / rho.clamp_min(1e-12)).clamp(max=1.0))
        theta = torch.atan2(a, Z)
        lo, hi = theta - alpha, theta + alpha
        ok = ok & (lo > -math.pi / 2) & (hi < math.pi / 2)
        return torch.tan(lo.clamp(-1.5, 1.5)), torch.tan(hi.clamp(-1.5, 1.5)), ok

    ulo, uhi, oku = extent(X)
    vlo, vhi, okv = extent(Y)
    Zs = Z.clamp_min(1e-12)
    skew = s * Y / Zs
    u_lo, u_hi = cx + fx * ulo + skew, cx + fx * uhi + skew
    v_lo, v_hi = cy + fy * vlo, cy + fy * vhi
    inside = oku & okv & (u_lo >= -0.5) & (u_hi < w - 0.5) & (v_lo >= -0.5) & (v_hi < h - 0.5)
    return inside.all(-1)


@dataclass
class Placement:
    """What :func:`place_in_view` returns.

    Attributes:
        poses: ``(B, 27)`` the poses with their palm translation moved (orientation and joints kept); a sample
            never accepted keeps its last draw.
        accepted: ``(B,)`` bool, the hand lies fully inside at least ``min_views`` images.
        views: ``(B, C)`` bool, which cameras see the hand whole at the returned placement.
        rejection_rate: rejected draws over all draws (a float in ``[0, 1]``).
        draws: ``(B,)`` int64, how many placements each sample drew.
    """

    poses: torch.Tensor
    accepted: torch.Tensor
    views: torch.Tensor
    rejection_rate: float
    draws: torch.Tensor


def place_in_view(
    model: HandModel,
    poses: torch.Tensor,
    cameras: Cameras,
    min_views: int = 1,
    generator: torch.Generator | None = None,
    max_tries: int = 50,
    region: float | None = None,
    center: Sequence[float] | torch.Tensor | None = None,
) -> Placement:
    """Move each hand to a random place where at least ``min_views`` cameras see it whole; batched.

    Each round draws, for every sample not yet accepted, a centre uniformly in the cube of half-width ``region``
    around ``center`` and translates the hand so that the centre of its bounding points (:func:`hand_points`,
    the mean of the keypoints and cylinder ends) lands there; a draw is accepted when :func:`views_containing`
    finds at least ``min_views`` cameras that see every keypoint and every cylinder-end sphere whole. Rounds
    repeat (a Python loop over rounds, none over samples) until all are accepted or ``max_tries`` rounds ran.

    Args:
        model: the hand (its dtype and device are used).
        poses: ``(B, 27)``.
        cameras: the rig; ``min_views <= C``.
        generator: a seeded CPU generator for the draws.
        region: half-width (m) of the cube of centres; default: the half-width ``h`` that the narrowest camera
            sees at the depth of ``center`` (the smallest of ``depth * min(cx, W - cx, cy, H - cy) / f``) less the
            largest hand's bounding radius ``e`` (about its points' centre, radii included), at least ``h / 4``:
            ``max(h - e, h / 4)``.
        center: the cube's centre ``(3,)``; default the point nearest to all optical axes (least squares), which
            is the target of a :func:`random_rig`.

    Returns:
        :class:`Placement`.
    """
    sizes = check_tensor(poses, "B 27", "poses")
    if int(min_views) != min_views or not 1 <= min_views <= cameras.num_cameras:
        raise TorchhandError(f"min_views: expected an int in [1, {cameras.num_cameras}], got {min_views!r}")
    if int(max_tries) != max_tries or max_tries < 1:
        raise TorchhandError(f"max_tries: expected an int >= 1, got {max_tries!r}")
    B, dev, dt = sizes["B"], model.device, model.dtype
    cams = cameras.to(device=dev, dtype=torch.float64)
    if center is None:
        d = cams.view_directions()
        o = cams.centers()
        P = torch.eye(3, dtype=torch.float64, device=dev) - d[:, :, None] * d[:, None, :]
        c0 = torch.linalg.solve(P.sum(0), (P @ o[..., None]).sum(0))[:, 0]
    else:
        c0 = torch.as_tensor(center, dtype=torch.float64, device=dev).reshape(-1)
        if c0.shape != (3,):
            raise ShapeError(f"center: expected shape (3,), got {tuple(c0.shape)}")
    if region is None:
        depth = cams.world_to_camera(c0[None])[:, 0, 2]  # (C,)
        K = cams.K
        h, w = cams.image_size
        half = torch.stack([K[:, 0, 2], w - 1 - K[:, 0, 2], K[:, 1, 2], h - 1 - K[:, 1, 2]], -1) / torch.stack(
            [K[:, 0, 0], K[:, 0, 0], K[:, 1, 1], K[:, 1, 1]], -1
        )
        seen = float((depth.clamp_min(0) * half.amin(-1)).amin())
    elif not (math.isfinite(region) and region >= 0):
        raise TorchhandError(f"region: expected a number >= 0, got {region!r}")

    poses = poses.to(device=dev, dtype=dt)
    points, radius = hand_points(model, poses)
    points, radius = points.to(torch.float64), radius.to(torch.float64)
    if region is None:
        extent = float(((points - points.mean(-2, keepdim=True)).norm(dim=-1) + radius).amax()) if B else 0.0
        region = max(seen - extent, 0.25 * seen)
    offset = points.mean(-2) - poses[:, PALM_T].to(torch.float64)  # the bounding points' centre from the palm
    local = points - points.mean(-2, keepdim=True)  # (B, N, 3)
    centres = c0.expand(B, 3).clone()
    accepted = torch.zeros(B, dtype=torch.bool, device=dev)
    views = torch.zeros(B, cams.num_cameras, dtype=torch.bool, device=dev)
    draws = torch.zeros(B, dtype=torch.int64, device=dev)
    for _ in range(int(max_tries)):
        todo = torch.nonzero(~accepted).flatten()
        if todo.numel() == 0:
            break
        u = torch.rand(todo.numel(), 3, generator=generator, dtype=torch.float64).to(dev)
        c = c0 + region * (2 * u - 1)
        seen = views_containing(cams, local[todo] + c[:, None, :], radius)
        ok = seen.sum(-1) >= min_views
        centres[todo] = c
        views[todo] = seen
        accepted[todo] = ok
        draws[todo] += 1
    total = int(draws.sum())
    rejection_rate = float(total - int(accepted.sum())) / total if total else 0.0
    out = poses.clone()
    out[:, PALM_T] = (centres - offset).to(dt)
    return Placement(poses=out, accepted=accepted, views=views, rejection_rate=rejection_rate, draws=draws)
