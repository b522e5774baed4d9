"""A realistic test hand that is not the model: a smooth signed-distance surface posed by the model's skeleton.

The hand model is a set of flat-capped cylinders; real hands are not. This module builds a different solid from
the same 27 pose parameters, for tests and benchmarks of model mismatch:

- each of the 15 digit segments is a *tapered capsule* (a round cone) around its bone, from the segment's joint
  keypoint to the next keypoint of the posed skeleton (:meth:`HandModel.keypoints`), its radius running linearly
  from ``TAPER_START`` times the model's cylinder radius at the proximal joint to ``TAPER_END`` times it at the
  distal one (the thumb's metacarpal starts at ``THUMB_BASE`` times its radius: the thenar bulk); the
  fingertip capsule's axis stops one end radius short of the tip keypoint, so the surface ends at the tip;
- the palm is a *rounded box* in the palm frame, wider (``PALM_WIDTH`` palm radii beyond the outer metacarpals
  instead of one), thicker (``PALM_THICKNESS`` palm radii each side instead of one) and with rounded edges, from
  just below the wrist keypoint to just short of the finger bases;
- within a digit the segments are joined by a polynomial smooth minimum of width ``KNUCKLE_BLEND`` (knuckles),
  each finger joins the palm with ``FINGER_BLEND`` and the thumb with the wider ``THUMB_WEB`` (a web between
  thumb and palm); the digits are joined to each other by a plain minimum (touching fingers do not fuse).

Differences from the model (:class:`~torchhand.hand.shape.HandShape` radii and the palm cylinders, documented
here and measured by the tests): fingers 8% thicker at their base and 12% thinner at their end, rounded
joints instead of flat caps, a 30% thicker and a few mm wider palm with rounded edges and the blends. The
skeleton is the model's own: the realistic hand's joint centres are the model's keypoints of the same pose
(:func:`realistic_keypoints`), so a fit's keypoint error measures the surface mismatch alone. Give a model
built from another :class:`~torchhand.hand.shape.HandShape` to get a skeleton of other proportions as well.

The signed distance (:func:`hand_sdf`) is exact for the palm box and a close lower bound elsewhere (the round
cone is approximated by the distance to the axis minus the interpolated radius, whose slope error is below
0.5% for these tapers; the smooth minimum only lowers the value); inside is negative.

- :func:`realistic_voxels`: the voxel centres of the world lattice ``voxel_size * (i, j, k)`` inside the
  surface, evaluated per frame on its bounding box in chunks of points (bounded memory);
- :func:`render_realistic`: silhouettes by sphere tracing every pixel ray that meets the hand's bounding box
  (rays outside it are culled), ``MARCH_STEPS`` steps of ``0.9`` times the distance, a hit below
  ``HIT_EPS``; pixels are exact to well below a pixel at the rig's scale (a hit is declared within 0.1 mm of
  the surface; tests compare with the voxel interior's projection).

Shapes: ``T`` frames, ``N`` points, ``C`` cameras. Autograd is not supported on purpose (the outputs are
observations: boolean masks and lattice points).
"""

from __future__ import annotations

import torch

from torchhand.errors import TorchhandError, check_shape
from torchhand.hand.model import HandModel
from torchhand.layout import NUM_PARAMS
from torchhand.observe import voxels as _voxels
from torchhand.observe.cameras import Cameras
from torchhand.observe.grid import check_voxel_size

__all__ = [
    "TAPER_START",
    "TAPER_END",
    "THUMB_BASE",
    "PALM_WIDTH",
    "PALM_THICKNESS",
    "KNUCKLE_BLEND",
    "FINGER_BLEND",
    "THUMB_WEB",
    "RealisticHand",
    "realistic_hand",
    "hand_sdf",
    "realistic_keypoints",
    "realistic_voxels",
    "render_realistic",
]

#: radius of a segment at its proximal joint, over the model's cylinder radius
TAPER_START = 1.08
#: radius of a segment at its distal joint (or tip), over the model's cylinder radius
TAPER_END = 0.88
#: radius of the thumb's metacarpal at the CMC joint, over the model's radius (the thenar bulk)
THUMB_BASE = 1.35
#: palm half-width beyond the outer metacarpal axes, in palm radii (the model: 1)
PALM_WIDTH = 1.2
#: palm half-thickness in palm radii (the model: 1)
PALM_THICKNESS = 1.3
#: rounding radius of the palm box's edges, in palm radii
PALM_ROUNDING = 0.9
#: smooth-minimum widths (m): between segments of a digit, finger to palm, thumb to palm
KNUCKLE_BLEND, FINGER_BLEND, THUMB_WEB = 0.003, 0.006, 0.014
#: sphere tracing: steps per ray, step factor and the hit distance (m)
MARCH_STEPS, MARCH_FACTOR, HIT_EPS = 96, 0.9, 1e-4
# points per chunk of an SDF evaluation (bounds the (points, 15) distance table)
_CHUNK = 1 << 17


class RealisticHand:
    """The posed surface of ``T`` frames: capsules ``a, b (T, 15, 3)`` with radii ``ra, rb (15,)``, palm frames
    ``R (T, 3, 3)``, ``t (T, 3)`` and the palm box ``centre (3,)``, ``half (3,)`` (inner box, palm frame), ``round``.

    Build it with :func:`realistic_hand`; :meth:`take` selects frames (for per-ray evaluation).
    """

    def __init__(self, a, b, ra, rb, R, t, centre, half, rounding):
        self.a, self.b, self.ra, self.rb = a, b, ra, rb
        self.R, self.t, self.centre, self.half, self.rounding = R, t, centre, half, rounding

    def take(self, index: torch.Tensor) -> RealisticHand:
        """The hand of frames ``index (M,)`` (frames may repeat)."""
        return RealisticHand(
            self.a[index], self.b[index], self.ra, self.rb, self.R[index], self.t[index], self.centre, self.half,
            self.rounding,
        )  # fmt: skip

    def bounds(self, margin: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-frame axis-aligned boxes ``lo, hi (T, 3)`` holding the surface, widened by ``margin`` (m)."""
        r = float(torch.maximum(self.ra, self.rb).max())
        ends = torch.cat([self.a, self.b], 1)
        lo, hi = ends.amin(1) - r, ends.amax(1) + r
        signs = torch.tensor(
            [[(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], dtype=self.a.dtype, device=self.a.device
        )
        corners = self.centre + (signs * 2 - 1) * (self.half + self.rounding)  # (8, 3) palm frame
        world = torch.einsum("tij,kj->tki", self.R, corners) + self.t[:, None]
        lo = torch.minimum(lo, world.amin(1)) - margin
        hi = torch.maximum(hi, world.amax(1)) + margin
        return lo, hi


def realistic_hand(model: HandModel, poses: torch.Tensor) -> RealisticHand:
    """The realistic hand's primitives for ``poses (T, 27)`` posed by ``model``'s skeleton."""
    check_shape(poses, (None, NUM_PARAMS), "poses")
    if poses.ndim != 2:
        raise TorchhandError(f"poses: expected (T, {NUM_PARAMS}), got shape {tuple(poses.shape)}")
    with torch.no_grad():
        kp = model.keypoints(poses)  # (T, 21, 3)
        frames = model.segment_frames(poses)[:, 0]  # palm (T, 4, 4)
        rest = model.keypoints(model.rest_pose(1).to(poses))[0]
        rest_frame = model.segment_frames(model.rest_pose(1).to(poses))[0, 0]
    dtype, device = poses.dtype, poses.device
    seg = model.cylinder_segment.to(device)
    rad = model.cylinder_radius.to(device=device, dtype=dtype)
    seg_r = torch.zeros(16, dtype=dtype, device=device).scatter_reduce(0, seg, rad, "amax", include_self=True)
    palm_r = float(seg_r[0])
    digit_r = seg_r[1:]  # (15,) thumb first, proximal first
    start = torch.tensor([1 + 4 * d + p for d in range(5) for p in range(3)], device=device)
    a, b = kp[:, start], kp[:, start + 1]
    ra = digit_r * TAPER_START
    ra[0] = digit_r[0] * THUMB_BASE
    rb = digit_r * TAPER_END
    tip = torch.arange(2, 15, 3, device=device)
    axis = b[:, tip] - a[:, tip]
    length = axis.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    b = b.clone()
    b[:, tip] = b[:, tip] - axis / length * torch.minimum(rb[tip, None], 0.5 * length)
    # palm box from the rest skeleton in the palm frame
    local = (rest - rest_frame[:3, 3]) @ rest_frame[:3, :3]
    mcp = local[[5, 9, 13, 17]]
    x0, x1 = float(mcp[:, 0].min()), float(mcp[:, 0].max())
    y0, y1 = float(local[0, 1]) - 0.2 * palm_r, float(mcp[:, 1].mean()) - 0.3 * palm_r
    rounding = PALM_ROUNDING * palm_r
    outer = torch.tensor([(x1 - x0) / 2 + PALM_WIDTH * palm_r, (y1 - y0) / 2, PALM_THICKNESS * palm_r])
    centre = torch.tensor([(x0 + x1) / 2, (y0 + y1) / 2, float(mcp[:, 2].mean())], dtype=dtype, device=device)
    half = (outer - rounding).clamp_min(0).to(dtype=dtype, device=device)
    return RealisticHand(a, b, ra, rb, frames[:, :3, :3], frames[:, :3, 3], centre, half, rounding)


def _smin(d1: torch.Tensor, d2: torch.Tensor, k: float) -> torch.Tensor:
    """Polynomial smooth minimum of width ``k`` (m): ``min`` where the two differ by more than ``k``."""
    h = (0.5 + 0.5 * (d2 - d1) / k).clamp(0, 1)
    return d2 + (d1 - d2) * h - k * h * (1 - h)


def hand_sdf(hand: RealisticHand, points: torch.Tensor) -> torch.Tensor:
    """Signed distance (m, negative inside) of ``points (T, N, 3)`` to the surface of each frame of ``hand``.

    Returns ``(T, N)``.
    """
    check_shape(points, (hand.a.shape[0], None, 3), "points")
    p = points[:, :, None]  # (T, N, 1, 3)
    a, b = hand.a[:, None], hand.b[:, None]  # (T, 1, 15, 3)
    ab = b - a
    s = (((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-18)).clamp(0, 1)  # (T, N, 15)
    r = hand.ra + (hand.rb - hand.ra) * s
    caps = (p - a - s[..., None] * ab).norm(dim=-1) - r  # (T, N, 15)
    local = torch.einsum("tnj,tji->tni", points - hand.t[:, None], hand.R) - hand.centre
    q = local.abs() - hand.half
    palm = q.clamp_min(0).norm(dim=-1) + q.amax(-1).clamp_max(0) - hand.rounding  # (T, N)
    out = None
    for d in range(5):
        c = caps[..., 3 * d : 3 * d + 3]
        digit = _smin(_smin(c[..., 0], c[..., 1], KNUCKLE_BLEND), c[..., 2], KNUCKLE_BLEND)
        joined = _smin(digit, palm, THUMB_WEB if d == 0 else FINGER_BLEND)
        out = joined if out is None else torch.minimum(out, joined)
    return out


def realistic_keypoints(model: HandModel, poses: torch.Tensor) -> torch.Tensor:
    """The realistic hand's joint centres ``(T, 21, 3)``: the posed skeleton's keypoints (the model's)."""
    return model.keypoints(poses)


def realistic_voxels(
    model: HandModel, poses: torch.Tensor, voxel_size: float = 0.003, chunk: int = _CHUNK
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Voxel centres of the lattice ``voxel_size * (i, j, k)`` inside the realistic hand of ``poses (T, 27)``.

    Each frame's SDF is evaluated on the lattice points of its bounding box, ``chunk`` points at a time; the
    voxels of a frame are in lattice index order (x, then y, then z), as :func:`fill_cylinders` orders them.

    Returns ``points (T, N, 3)``, ``mask (T, N)`` and ``labels (T, N)``: the segment (0 palm, 1-15 the digits'
    segments) whose own distance is the least at the voxel.
    """
    vs = check_voxel_size(voxel_size)
    hand = realistic_hand(model, poses)
    lo, hi = hand.bounds(vs)
    T, device = poses.shape[0], poses.device
    sub = torch.stack(torch.meshgrid(*[torch.arange(_BLOCK, device=device)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts_out, lab_out = [], []
    for f in range(T):
        one = hand.take(torch.tensor([f], device=device))
        i0 = torch.floor(lo[f] / vs).long()
        n = ((torch.ceil(hi[f] / vs).long() - i0) // _BLOCK + 1).tolist()
        # blocks of _BLOCK^3 lattice points whose centre is within the points' half-diagonal of the surface
        # (the SDF's slope is at most about 1: _LIPSCHITZ bounds it with a margin) may hold inside points
        corner = _lattice(n, device) * _BLOCK + i0
        centre = (corner.to(poses.dtype) + (_BLOCK - 1) / 2) * vs
        reach = _LIPSCHITZ * (_BLOCK - 1) / 2 * 3**0.5 * vs
        near = torch.cat([_sdf_chunked(one, centre[k : k + chunk]) for k in range(0, len(centre), chunk)]) < reach
        idx = (corner[near][:, None] + sub).reshape(-1, 3)
        idx = idx[torch.argsort(((idx[:, 0] * 65536) + idx[:, 1]) * 65536 + idx[:, 2])]  # lattice order
        keep_p, keep_l = [], []
        for c0 in range(0, len(idx), chunk):
            x = idx[c0 : c0 + chunk].to(poses.dtype) * vs
            inside = _sdf_chunked(one, x) < 0
            keep_p.append(x[inside])
            keep_l.append(_labels(one, x[inside][None])[0])
        pts_out.append(torch.cat(keep_p) if keep_p else poses.new_zeros(0, 3))
        lab_out.append(torch.cat(keep_l) if keep_l else torch.zeros(0, dtype=torch.long, device=device))
    points = _voxels.pad_stack(pts_out, 0.0)
    mask = _voxels.pad_stack([torch.ones(len(p), dtype=torch.bool, device=device) for p in pts_out], False)
    labels = _voxels.pad_stack(lab_out, -1)
    return points, mask, labels


#: lattice points per block edge of the coarse cull, and the SDF slope bound it assumes (with a margin)
_BLOCK, _LIPSCHITZ = 4, 1.1


def _lattice(n: list[int], device) -> torch.Tensor:
    """Integer points ``(n0 * n1 * n2, 3)`` of the box ``[0, n)``, in index order."""
    return torch.stack(torch.meshgrid(*[torch.arange(k, device=device) for k in n], indexing="ij"), -1).reshape(-1, 3)


def _sdf_chunked(hand: RealisticHand, x: torch.Tensor) -> torch.Tensor:
    """SDF of one frame's ``hand`` at ``x (N, 3)`` -> ``(N,)``."""
    return hand_sdf(hand, x[None])[0]


def _labels(hand: RealisticHand, points: torch.Tensor) -> torch.Tensor:
    """Segment of the nearest primitive (0 palm, 1-15 digits) of ``points (T, N, 3)`` -> ``(T, N)`` long."""
    p = points[:, :, None]
    a, b = hand.a[:, None], hand.b[:, None]
    ab = b - a
    s = (((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-18)).clamp(0, 1)
    caps = (p - a - s[..., None] * ab).norm(dim=-1) - (hand.ra + (hand.rb - hand.ra) * s)
    local = torch.einsum("tnj,tji->tni", points - hand.t[:, None], hand.R) - hand.centre
    q = local.abs() - hand.half
    palm = q.clamp_min(0).norm(dim=-1) + q.amax(-1).clamp_max(0) - hand.rounding
    return torch.cat([palm[..., None], caps], -1).argmin(-1)


def render_realistic(
    model: HandModel, poses: torch.Tensor, cameras: Cameras, rays_per_chunk: int = 1 << 16
) -> torch.Tensor:
    """Silhouettes ``(T, C, H, W)`` bool of the realistic hand of ``poses (T, 27)`` seen by ``cameras``.

    Pixel ``(u, v)`` is on when the ray through its centre reaches the surface (sphere tracing, see the module
    docstring); only rays that cross the frame's bounding box are traced, from where they enter it.
    """
    hand = realistic_hand(model, poses)
    dtype, device = poses.dtype, poses.device
    cams = cameras.to(device=device, dtype=dtype)
    T, C = poses.shape[0], cams.num_cameras
    H, W = cams.image_size
    out = torch.zeros(T, C, H, W, dtype=torch.bool, device=device)
    lo, hi = hand.bounds(2 * HIT_EPS)
    R, tc, K = cams.R, cams.t, cams.K
    centres = -torch.einsum("cji,cj->ci", R, tc)  # camera centres in the world (C, 3)
    vv, uu = torch.meshgrid(
        torch.arange(H, device=device, dtype=dtype), torch.arange(W, device=device, dtype=dtype), indexing="ij"
    )
    pix = torch.stack([uu.reshape(-1), vv.reshape(-1), torch.ones(H * W, dtype=dtype, device=device)], -1)
    d_cam = pix @ torch.linalg.inv(K).transpose(-1, -2)  # (C, HW, 3) camera-frame directions
    dirs = torch.einsum("cni,cij->cnj", d_cam, R)  # world directions R^T d
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    step = _RAY_BLOCK
    for f in range(T):
        one = hand.take(torch.tensor([f], device=device))
        # coarse cull: cells of edge `step` whose centre lies within reach of the surface; their projected
        # discs (widened by a pixel) hold every pixel whose ray can meet the surface, and each ray is traced
        # only over the depths of the cells whose discs hold its pixel
        n = (torch.ceil((hi[f] - lo[f]) / step).long() + 1).tolist()
        centre = lo[f] + _lattice(n, device).to(dtype) * step
        reach = _LIPSCHITZ * step / 2 * 3**0.5
        sd = torch.cat([_sdf_chunked(one, centre[k : k + _CHUNK]) for k in range(0, len(centre), _CHUNK)])
        centre = centre[sd < reach]
        if centre.numel() == 0:
            continue
        for c in range(C):
            xc = centre @ R[c].T + tc[c]
            z = xc[:, 2].clamp_min(1e-6)
            u = K[c, 0, 0] * xc[:, 0] / z + K[c, 0, 1] * xc[:, 1] / z + K[c, 0, 2]
            v = K[c, 1, 1] * xc[:, 1] / z + K[c, 1, 2]
            rad = reach * torch.maximum(K[c, 0, 0], K[c, 1, 1]) / z + 1.0
            w = int(torch.ceil(rad.max()))
            size = (H + 2 * w + 2) * (W + 2 * w + 2)
            near = torch.full((size,), float("inf"), dtype=dtype, device=device)
            far = torch.full((size,), -float("inf"), dtype=dtype, device=device)
            dist = (centre - centres[c]).norm(dim=-1)
            ui, vi = torch.round(u).long() + w + 1, torch.round(v).long() + w + 1
            ok = (xc[:, 2] > 0) & (ui >= 0) & (ui < W + 2 * w + 2) & (vi >= 0) & (vi < H + 2 * w + 2)
            ui, vi, rad, dist = ui[ok], vi[ok], rad[ok], dist[ok]
            for dv in range(-w, w + 1):
                for du in range(-w, w + 1):
                    inr = du * du + dv * dv <= (rad + 0.5) ** 2
                    uu_, vv_ = (ui[inr] + du).clamp(0, W + 2 * w + 1), (vi[inr] + dv).clamp(0, H + 2 * w + 1)
                    flat = vv_ * (W + 2 * w + 2) + uu_
                    near.scatter_reduce_(0, flat, dist[inr] - reach, "amin")
                    far.scatter_reduce_(0, flat, dist[inr] + reach, "amax")
            # a ray meeting a cell's reach ball does so at a distance within `reach` of the cell centre's
            near = near.view(H + 2 * w + 2, W + 2 * w + 2)[w + 1 : w + 1 + H, w + 1 : w + 1 + W].reshape(-1)
            far = far.view(H + 2 * w + 2, W + 2 * w + 2)[w + 1 : w + 1 + H, w + 1 : w + 1 + W].reshape(-1)
            d, o = dirs[c], centres[c]
            inv = 1.0 / torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
            t0, t1 = (lo[f] - o) * inv, (hi[f] - o) * inv
            tnear = torch.maximum(torch.minimum(t0, t1).amax(-1).clamp_min(0), near)
            tfar = torch.minimum(torch.maximum(t0, t1).amin(-1), far)
            live = torch.nonzero(tnear < tfar).squeeze(-1)
            hit = torch.zeros(H * W, dtype=torch.bool, device=device)
            for r0 in range(0, live.numel(), rays_per_chunk):
                idx = live[r0 : r0 + rays_per_chunk]
                hit[idx] = _march(one, o, d[idx], tnear[idx], tfar[idx])
            out[f, c] = hit.view(H, W)
    return out


#: cell edge (m) of the renderer's coarse ray cull
_RAY_BLOCK = 0.006


def _march(hand: RealisticHand, o: torch.Tensor, d: torch.Tensor, t: torch.Tensor, tfar: torch.Tensor):
    """Sphere-trace rays ``o + t d`` (``d (M, 3)``) from ``t`` to ``tfar`` (M,); True where they hit."""
    hit = torch.zeros_like(t, dtype=torch.bool)
    active = torch.arange(t.numel(), device=t.device)
    t = t.clone()
    for _ in range(MARCH_STEPS):
        if active.numel() == 0:
            break
        x = o + t[active, None] * d[active]
        s = hand_sdf(hand, x[None])[0]
        now = s < HIT_EPS
        hit[active[now]] = True
        t[active] = t[active] + MARCH_FACTOR * s.clamp_min(HIT_EPS)
        keep = ~now & (t[active] < tfar[active])
        active = active[keep]
    return hit
