"""Visual hulls on the world voxel lattice, carved coarse to fine and batched over frames with their own rigs.

:func:`carve_lattice` finds, for each frame ``b``, the lattice points ``voxel_size * (i, j, k)`` inside a box
whose nearest pixel is on in at least ``min_cameras`` of the frame's silhouettes (the test of
:func:`torchhand.observe.sfs.carve` with ``unseen="carve"``: a camera that does not see a point votes "outside").
Instead of testing every point of the box, it tests blocks of ``2^L`` points per side first: a block whose
projected bounding rectangle touches no silhouette pixel in enough cameras holds no hull point and is dropped
with all its points; the others split into eight blocks of the next level. Only the blocks near the hull reach
the points, so a 3 mm hull of a hand costs a few tens of thousands of projections per camera instead of the
box's hundreds of thousands, and all frames are carved in one batched pass (no loop per frame).

The block test is conservative (a block that holds a hull point is always kept), so the result equals the
point-by-point test over the whole box exactly; ``levels=0`` runs that exhaustive test, which the tests compare
against. The points lie on the same lattice as the filled voxels of :func:`torchhand.observe.voxels.fill_cylinders`,
so a hull voxel and a solid voxel at the same place are the same point.

Shapes: B frames, C cameras per frame, H/W image size, N hull points (padded).
"""

from __future__ import annotations

import torch

from torchhand.errors import DTypeError, ObservationError, TorchhandError, check_shape, check_tensor
from torchhand.observe.morphology import dilate as dilate_silhouettes

__all__ = ["carve_lattice", "LATTICE_LEVELS"]

#: default number of coarse levels: blocks of 2^4 = 16 points per side (48 mm at 3 mm) first
LATTICE_LEVELS = 4
# margin (pixels) around a block's projected rectangle: covers the round-off between the block test (float64)
# and the point test (the rig's dtype)
_PIXEL_MARGIN = 1e-2
# point-camera pairs tested per chunk (bounds the working memory to a few tens of MB)
_CHUNK = 1 << 21
#: blocks of this many points per side are not split further but tested point by point: below it a block test
#: (8 projected corners) costs more than it saves
POINT_BLOCK = 4


def _check_rigs(K: torch.Tensor, T_cam_world: torch.Tensor, B: int, C: int) -> None:
    check_tensor(K, f"{B} {C} 3 3", "K")
    check_tensor(T_cam_world, f"{B} {C} 4 4", "T_cam_world")
    if K.device != T_cam_world.device:
        raise TorchhandError(f"K on {K.device}, T_cam_world on {T_cam_world.device}")


def _grouped(x: torch.Tensor, frame: torch.Tensor, B: int, fill=0) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows ``x (n, ...)`` of frames ``frame (n,)`` as a padded ``(B, n_max, ...)`` tensor, and each row's slot."""
    n = torch.bincount(frame, minlength=B)
    slot = torch.arange(frame.numel(), device=frame.device) - (n.cumsum(0) - n).index_select(0, frame)
    out = x.new_full((B, int(n.max()) if frame.numel() else 0, *x.shape[1:]), fill)
    out[frame, slot] = x
    return out, slot


def _homogeneous(points: torch.Tensor, M: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """``(B, C, n, 3)`` homogeneous pixels ``M x + k`` of points ``(B, n, 3)``, ``M = K R (B, C, 3, 3)``,
    ``k = K t (B, C, 3)``: one small matrix product per frame and camera."""
    return points[:, None] @ M.transpose(-1, -2) + k[:, :, None]


def _block_keep(
    first: torch.Tensor,
    last: torch.Tensor,
    frame: torch.Tensor,
    M: torch.Tensor,
    k: torch.Tensor,
    window: tuple[torch.Tensor, torch.Tensor, torch.Tensor, int, int],
    voxel_size: float,
    m: torch.Tensor,
) -> torch.Tensor:
    """Which blocks ``(n,)`` of lattice points (first and last points ``(n, 3)``, frames ``frame (n,)``) may hold
    a hull point: their points' bounding box projects onto a silhouette pixel in at least ``m`` cameras (a box
    reaching a camera's plane counts as touching there; one wholly behind it as outside). Conservative: the
    projections of a box in front of a camera lie in the hull of its projected corners, and a pixel coordinate
    in ``[a, b]`` rounds to a pixel in ``[ceil(a - 1/2), floor(b + 1/2)]``. In float64."""
    n = first.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.bool, device=first.device)
    B, C = M.shape[:2]
    integral, row0, col0, H, W = window
    h, w = integral.shape[-2:]
    sel = torch.tensor(
        [[i, j, kk] for i in (0, 1) for j in (0, 1) for kk in (0, 1)], dtype=torch.bool, device=first.device
    )
    corners = torch.where(sel, last[:, None].double(), first[:, None].double()) * voxel_size  # (n, 8, 3)
    pad, slot = _grouped(corners, frame, B)  # (B, nb, 8, 3)
    nb = pad.shape[1]
    p = _homogeneous(pad.reshape(B, nb * 8, 3), M, k).view(B, C, nb, 8, 3)
    z = p[..., 2]
    zs = torch.where(z > 0, z, torch.ones_like(z))
    u, v = p[..., 0] / zs, p[..., 1] / zs
    zmin, zmax = z.amin(-1), z.amax(-1)  # (B, C, nb)
    straddle = (zmin <= 0) & (zmax > 0)
    p0 = torch.ceil(u.amin(-1) - _PIXEL_MARGIN - 0.5).clamp(-1, W).long()
    p1 = torch.floor(u.amax(-1) + _PIXEL_MARGIN + 0.5).clamp(-1, W).long()
    q0 = torch.ceil(v.amin(-1) - _PIXEL_MARGIN - 0.5).clamp(-1, H).long()
    q1 = torch.floor(v.amax(-1) + _PIXEL_MARGIN + 0.5).clamp(-1, H).long()
    nonempty = (p0 <= p1) & (q0 <= q1) & (p1 >= 0) & (p0 <= W - 1) & (q1 >= 0) & (q0 <= H - 1)
    # the rectangle's pixels (p0, p1] x (q0, q1], in the window's coordinates (no pixel is on outside it)
    c0, r0 = col0[..., None], row0[..., None]
    p0, p1 = ((p0.clamp(0, W - 1) - 1 - c0).clamp(-1, w - 1), (p1.clamp(0, W - 1) - c0).clamp(-1, w - 1))
    q0, q1 = ((q0.clamp(0, H - 1) - 1 - r0).clamp(-1, h - 1), (q1.clamp(0, H - 1) - r0).clamp(-1, h - 1))
    flat = integral.view(B, C, -1)

    def at(q: torch.Tensor, pp: torch.Tensor) -> torch.Tensor:  # the inclusive sum up to (q, pp); 0 before
        got = flat.gather(2, q.clamp_min(0) * w + pp.clamp_min(0))
        return torch.where((q >= 0) & (pp >= 0), got, 0)

    count = at(q1, p1) - at(q0, p1) - at(q1, p0) + at(q0, p0)
    hit = straddle | ((zmin > 0) & nonempty & (count > 0))
    return (hit.sum(1) >= m[:, None])[frame, slot]


def _silhouette_window(sil: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int, int]:
    """Inclusive pixel counts (an integral image) of each silhouette ``(B, C, H, W)`` over one window size that
    holds every silhouette's bounding box (hands cover a few percent of their images), the window's first row and
    column in each image ``(B, C)``, and the image size."""
    B, C, H, W = sil.shape

    def span(on: torch.Tensor, n: int) -> tuple[torch.Tensor, int]:
        idx = torch.arange(n, device=sil.device)
        first = torch.where(on, idx, n).amin(-1)
        last = torch.where(on, idx, -1).amax(-1)
        size = int((last - first + 1).clamp_min(1).max()) if on.numel() else 1
        return first.clamp_max(n - size), size  # the window stays inside the image

    row0, h = span(sil.any(-1), H)
    col0, w = span(sil.any(-2), W)
    rows = row0[..., None] + torch.arange(h, device=sil.device)  # (B, C, h)
    cols = col0[..., None] + torch.arange(w, device=sil.device)  # (B, C, w)
    crop = sil.gather(2, rows[..., None].expand(B, C, h, W)).gather(3, cols[:, :, None, :].expand(B, C, h, w))
    return crop.cumsum(-1, dtype=torch.int32).cumsum(-2), row0, col0, H, W


def _point_keep(
    idx: torch.Tensor,
    frame: torch.Tensor,
    M: torch.Tensor,
    k: torch.Tensor,
    sil: torch.Tensor,
    vs: float,
    m: torch.Tensor,
) -> torch.Tensor:
    """Which lattice points ``idx (n, 3)`` of frames ``frame (n,)`` have their nearest pixel on in at least ``m``
    cameras (a point must lie in front of a camera and on one of its pixels), in the dtype of ``M``."""
    B, C = M.shape[:2]
    H, W = sil.shape[-2:]
    pad, slot = _grouped((idx.double() * vs).to(M.dtype), frame, B)  # (B, n_max, 3)
    flat = sil.view(B, C, H * W)
    votes = []
    cols = max(256, _CHUNK // max(1, B * C))
    for s0 in range(0, pad.shape[1], cols):
        p = _homogeneous(pad[:, s0 : s0 + cols], M, k)  # (B, C, n, 3)
        z = p[..., 2]
        zs = torch.where(z > 0, z, torch.ones_like(z))
        u, v = torch.round(p[..., 0] / zs), torch.round(p[..., 1] / zs)
        seen = (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        pix = torch.where(seen, v * W + u, 0).long()
        votes.append((flat.gather(2, pix) & seen).sum(1))
    return (torch.cat(votes, 1) >= m[:, None])[frame, slot]


def _expand(first: torch.Tensor, frame: torch.Tensor, size: int, step: int, i_hi: torch.Tensor):
    """The sub-blocks (first points) of side ``step`` of blocks of side ``size``, clipped to each frame's box."""
    r = torch.arange(0, size, step, device=first.device)
    off = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    first = (first[:, None] + off).reshape(-1, 3)
    frame = frame.repeat_interleave(off.shape[0])
    inside = (first <= i_hi.index_select(0, frame)).all(1)
    return first[inside], frame[inside]


def carve_lattice(
    silhouettes: torch.Tensor,
    K: torch.Tensor,
    T_cam_world: torch.Tensor,
    voxel_size: float,
    lo: torch.Tensor,
    hi: torch.Tensor,
    min_cameras: int | None = None,
    dilate: int = 0,
    levels: int = LATTICE_LEVELS,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The visual hull of each frame as lattice points in its box, carved coarse to fine (module docstring).

    Args:
        silhouettes: ``(B, C, H, W)`` bool (uint8 non-zero or float ``> 0.5`` count as on).
        K: ``(B, C, 3, 3)`` intrinsics of each frame's cameras; T_cam_world: ``(B, C, 4, 4)`` world -> camera
            (pixel centres are integers, ``u`` along the width: the conventions of
            :class:`~torchhand.observe.cameras.Cameras`). Their dtype is that of the point test.
        voxel_size: lattice spacing (m); lo, hi: ``(B, 3)`` corners of each frame's box (m); the lattice points
            inside ``[lo, hi]`` are tested.
        min_cameras: cameras whose silhouette must hold a point (default all ``C``): an int, or one per frame
            ``(B,)`` (``C - 1`` for a frame with a failed camera).
        dilate: dilate the silhouettes by this many pixels first (nearest sampling otherwise loses rim points).
        levels: coarse levels (blocks of ``2^levels`` points per side first, split down to blocks of
            :data:`POINT_BLOCK`); 0 tests every point of the box.

    Returns:
        points ``(B, N, 3)`` in the rigs' dtype (zero padding, each frame's points in lattice order ``i, j, k``),
        mask ``(B, N)`` bool, and ``on_box (B,)``, the hull points of each frame on its box's faces (the hull may
        reach beyond the box there; 0 when the box holds the whole hull).

    Raises:
        ShapeError, DTypeError: malformed inputs. TorchhandError: bad settings. ObservationError: an empty box.
    """
    sizes = check_shape(silhouettes, "B C H W", "silhouettes")
    B, C, H, W = sizes["B"], sizes["C"], sizes["H"], sizes["W"]
    _check_rigs(K, T_cam_world, B, C)
    if silhouettes.dtype == torch.bool:
        sil = silhouettes
    elif silhouettes.dtype == torch.uint8:
        sil = silhouettes != 0
    elif silhouettes.is_floating_point():
        sil = silhouettes > 0.5
    else:
        raise DTypeError(f"silhouettes: expected bool, uint8 or floating dtype, got {silhouettes.dtype}")
    check_tensor(lo, f"{B} 3", "lo")
    check_tensor(hi, f"{B} 3", "hi")
    if isinstance(min_cameras, torch.Tensor):
        check_shape(min_cameras, (B,), "min_cameras")
        if min_cameras.is_floating_point() or min_cameras.dtype == torch.bool:
            raise DTypeError(f"min_cameras: expected an integer tensor, got {min_cameras.dtype}")
        if B and not bool(((min_cameras >= 1) & (min_cameras <= C)).all()):
            raise TorchhandError(f"min_cameras: expected counts in [1, {C}], got {min_cameras.tolist()}")
        m = min_cameras.to(sil.device).long()
    else:
        m = C if min_cameras is None else min_cameras
        if isinstance(m, bool) or int(m) != m or not 1 <= m <= C:
            raise TorchhandError(f"min_cameras: expected an int in [1, {C}], got {min_cameras!r}")
        m = torch.full((B,), int(m), dtype=torch.long, device=sil.device)
    if isinstance(dilate, bool) or int(dilate) != dilate or dilate < 0:
        raise TorchhandError(f"dilate: expected an int >= 0, got {dilate!r}")
    if isinstance(levels, bool) or int(levels) != levels or not 0 <= levels <= 10:
        raise TorchhandError(f"levels: expected an int in [0, 10], got {levels!r}")
    if not (isinstance(voxel_size, int | float) and voxel_size > 0):
        raise TorchhandError(f"voxel_size: expected a positive size, got {voxel_size!r}")
    device = sil.device
    vs = float(voxel_size)
    if dilate:
        sil = dilate_silhouettes(sil.reshape(B * C, H, W), int(dilate)).view(B, C, H, W)
    i_lo = torch.ceil(lo.double().to(device) / vs - 1e-9).long()  # (B, 3) first lattice index in each box
    i_hi = torch.floor(hi.double().to(device) / vs + 1e-9).long()
    ext = i_hi - i_lo + 1
    if bool((ext < 1).any()):
        raise ObservationError(f"carve_lattice: a box holds no lattice point (extents {ext.tolist()})")
    K64, T64 = K.to(device, torch.float64), T_cam_world.to(device, torch.float64)
    M64, k64 = K64 @ T64[..., :3, :3], (K64 @ T64[..., :3, 3:])[..., 0]  # pixels = M x + k (homogeneous)

    # blocks of the coarsest level that cover each box, frame by frame
    size = 1 << int(levels)
    nb = (ext + size - 1) // size  # (B, 3)
    counts = nb.prod(1)
    frame = torch.repeat_interleave(torch.arange(B, device=device), counts)
    local = torch.arange(frame.numel(), device=device) - (counts.cumsum(0) - counts).index_select(0, frame)
    nbf = nb.index_select(0, frame)
    ijk = torch.stack([local // (nbf[:, 1] * nbf[:, 2]), (local // nbf[:, 2]) % nbf[:, 1], local % nbf[:, 2]], -1)
    first = i_lo.index_select(0, frame) + size * ijk
    if size > 1:
        window = _silhouette_window(sil)
        while True:
            last = torch.minimum(first + size - 1, i_hi.index_select(0, frame))  # blocks cut by the box's edge
            keep = _block_keep(first, last, frame, M64, k64, window, vs, m)
            first, frame = first[keep], frame[keep]
            if size <= POINT_BLOCK:
                first, frame = _expand(first, frame, size, 1, i_hi)
                break
            first, frame = _expand(first, frame, size, size // 2, i_hi)
            size //= 2
    keep = _point_keep(first, frame, M64.to(K.dtype), k64.to(K.dtype), sil, vs, m)
    idx, frame = first[keep], frame[keep]
    # lattice order within each frame (frames stay in order through the blocks)
    rel = idx - i_lo.index_select(0, frame)
    e = ext.amax(0)
    order = torch.sort(((frame * e[0] + rel[:, 0]) * e[1] + rel[:, 1]) * e[2] + rel[:, 2]).indices
    idx, frame, rel = idx[order], frame[order], rel[order]
    on_face = ((rel == 0) | (rel == ext.index_select(0, frame) - 1)).any(1)
    points, _ = _grouped((idx.double() * vs).to(K.dtype), frame, B)
    mask, _ = _grouped(torch.ones_like(frame, dtype=torch.bool), frame, B, False)
    if points.shape[0] == 0 or points.shape[1] == 0:
        points = torch.zeros(B, 0, 3, dtype=K.dtype, device=device)
        mask = torch.zeros(B, 0, dtype=torch.bool, device=device)
    on_box = torch.zeros(B, dtype=torch.long, device=device).index_add_(0, frame, on_face.long())
    return points, mask, on_box
