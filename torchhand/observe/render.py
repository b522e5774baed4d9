"""Binary silhouettes of solid cylinders by analytic ray-cylinder intersection, and silhouette noise.

A cylinder is the solid set ``{x : |x - start - h a| <= r for some h in [0, L]}`` with unit axis
``a = (end - start) / L`` and length ``L = |end - start|``: flat caps, finite length. Pixel ``(u, v)`` (integer
pixel centres, ``u`` along the width) is *on* when the camera ray through its centre meets any cylinder in front of
the camera. The solid is convex, so a ray meets it exactly when three parameter intervals overlap: the ray's
``s >= 0``, the interval where the ray is within ``r`` of the infinite axis line (a quadratic), and the slab
``0 <= h(s) <= L`` between the caps (linear).

Cost is kept down by a cull: each cylinder's image is bounded by the projected corners of the boxes around its two
end discs, and only the ``tile x tile`` pixel tiles that this rectangle touches are tested. Work is chunked so
that memory stays bounded whatever ``B * C * H * W * P``.

Shapes: ``B`` frames, ``P`` primitives (cylinders), ``C`` cameras, ``H``/``W`` image height and width.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from torchhand.errors import DTypeError, ShapeError, TorchhandError, check_shape, check_tensor
from torchhand.hand.rays import ray_cylinder_hit, ray_interval_hit
from torchhand.observe.cameras import Cameras

__all__ = [
    "render_silhouettes",
    "ray_cylinder_hit",
    "flip_pixels",
    "drop_camera",
]


def _prepare(start, end, radius, valid):
    sizes = check_tensor(start, "B P 3", "start")
    check_tensor(end, "B P 3", "end")
    if end.shape != start.shape:
        raise ShapeError(f"end: expected shape {tuple(start.shape)} (as start), got {tuple(end.shape)}")
    B, P = sizes["B"], sizes["P"]
    if not isinstance(radius, torch.Tensor) or tuple(radius.shape) not in ((P,), (B, P)):
        got = tuple(radius.shape) if isinstance(radius, torch.Tensor) else type(radius).__name__
        raise ShapeError(f"radius: expected shape ({P},) or ({B}, {P}), got {got}")
    check_tensor(radius, "... P", "radius")
    radius = radius.expand(B, P)
    if bool((radius < 0).any()):
        raise TorchhandError(f"radius: expected non-negative radii, got min {float(radius.min())}")
    if valid is None:
        valid = torch.ones(B, P, dtype=torch.bool, device=start.device)
    else:
        check_shape(valid, f"{B} {P}", "valid")
        if valid.dtype != torch.bool:
            raise DTypeError(f"valid: expected a bool tensor, got {valid.dtype}")
    for name, t in (("end", end), ("radius", radius), ("valid", valid)):
        if t.device != start.device:
            raise TorchhandError(f"{name} on {t.device}, expected start's device {start.device}")
    return B, P, end.to(start.dtype), radius.to(start.dtype), valid


def render_silhouettes(
    start: torch.Tensor,
    end: torch.Tensor,
    radius: torch.Tensor,
    cameras: Cameras,
    valid: torch.Tensor | None = None,
    tile: int = 16,
    max_elements: int = 1 << 20,
) -> torch.Tensor:
    """Render binary silhouettes of solid, flat-capped cylinders seen by a camera rig.

    Args:
        start: cylinder start points in the world ``(B, P, 3)``.
        end: cylinder end points ``(B, P, 3)``.
        radius: radii ``(P,)`` or ``(B, P)``, ``>= 0``.
        cameras: the rig, ``C`` cameras of image size ``(H, W)``; cast to ``start``'s dtype.
        valid: optional ``(B, P)`` bool; cylinders marked ``False`` are not drawn.
        tile: side of the square pixel tiles used by the cull.
        max_elements: bound on the number of (pixel, cylinder) tests held in memory at once.

    Returns:
        ``(B, C, H, W)`` bool silhouettes on ``start``'s device: pixel ``(u, v)`` is on when the ray through its
        centre meets a cylinder in front of the camera.
    """
    B, P, end, radius, valid = _prepare(start, end, radius, valid)
    if cameras.device != start.device:
        raise TorchhandError(f"cameras on {cameras.device}, expected start's device {start.device}")
    dtype, device = start.dtype, start.device
    cams = cameras.to(dtype=dtype)
    C = cams.num_cameras
    H, W = cams.image_size
    T = int(tile)
    nty, ntx = -(-H // T), -(-W // T)
    result = torch.zeros(B, C, H, W, dtype=torch.bool, device=device)
    if B == 0 or P == 0:
        return result

    R, t, K = cams.R, cams.t, cams.K
    s_cam = torch.einsum("cij,bpj->bcpi", R, start) + t[None, :, None]  # (B, C, P, 3)
    e_cam = torch.einsum("cij,bpj->bcpi", R, end) + t[None, :, None]
    r = radius[:, None, :].expand(B, C, P)
    axis = e_cam - s_cam
    length = axis.norm(dim=-1)
    fallback = torch.zeros_like(axis)
    fallback[..., 2] = 1.0
    a = torch.where((length > 0)[..., None], axis / length.clamp_min(1e-30)[..., None], fallback)
    o = -s_cam
    oa = (o * a).sum(-1)
    cc = (o * o).sum(-1) - oa * oa - r * r

    # --- cull: bounding rectangle of the projected corners of the end discs' boxes
    ext = r[..., None] * (1.0 - a * a).clamp_min(0).sqrt()  # (B, C, P, 3) half-extents of an end disc
    signs = (
        torch.tensor([[(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], dtype=dtype, device=device) * 2 - 1
    )
    corners = torch.cat(
        [s_cam[..., None, :] + signs * ext[..., None, :], e_cam[..., None, :] + signs * ext[..., None, :]], dim=-2
    )  # (B, C, P, 16, 3)
    z = corners[..., 2]
    z_safe = torch.where(z > 0, z, torch.ones_like(z))
    Kc = K[None, :, None, None]  # (1, C, 1, 1, 3, 3)
    u = (Kc[..., 0, 0] * corners[..., 0] + Kc[..., 0, 1] * corners[..., 1]) / z_safe + Kc[..., 0, 2]
    v = (Kc[..., 1, 1] * corners[..., 1]) / z_safe + Kc[..., 1, 2]
    all_front = (z > 0).all(-1)
    any_front = (z > 0).any(-1)
    tol = 1e-3
    umin = torch.where(all_front, u.amin(-1), torch.zeros_like(u[..., 0])) - tol
    umax = torch.where(all_front, u.amax(-1), torch.full_like(u[..., 0], W - 1.0)) + tol
    vmin = torch.where(all_front, v.amin(-1), torch.zeros_like(v[..., 0])) - tol
    vmax = torch.where(all_front, v.amax(-1), torch.full_like(v[..., 0], H - 1.0)) + tol
    alive = valid[:, None, :] & any_front & (umax >= 0) & (umin <= W - 1) & (vmax >= 0) & (vmin <= H - 1)
    i0 = umin.ceil().clamp(0, W - 1).long() // T
    i1 = umax.floor().clamp(0, W - 1).long() // T
    j0 = vmin.ceil().clamp(0, H - 1).long() // T
    j1 = vmax.floor().clamp(0, H - 1).long() // T

    # per-camera inverse intrinsics for ray directions d = K^-1 [u, v, 1] (z = 1)
    fx, fy, sk, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 1], K[:, 0, 2], K[:, 1, 2]
    lin = torch.arange(T, device=device)
    lv, lu = torch.meshgrid(lin, lin, indexing="ij")
    lu = lu.reshape(-1).to(dtype)
    lv = lv.reshape(-1).to(dtype)
    tx_range = torch.arange(ntx, device=device)
    ty_range = torch.arange(nty, device=device)

    # frames per chunk: bounds the (frames, C, P, tiles) cull mask and the int32 tile accumulator
    per_frame = max(1, min((1 << 24) // max(1, C * P * nty * ntx), (1 << 24) // (C * nty * ntx * T * T)))
    chunk_pairs = max(1, int(max_elements) // (T * T))
    for b0 in range(0, B, per_frame):
        b1 = min(B, b0 + per_frame)
        sl = slice(b0, b1)
        out = torch.zeros((b1 - b0) * C * nty * ntx, T * T, dtype=torch.int32, device=device)
        mx = (tx_range >= i0[sl, ..., None]) & (tx_range <= i1[sl, ..., None])  # (b, C, P, ntx)
        my = (ty_range >= j0[sl, ..., None]) & (ty_range <= j1[sl, ..., None])  # (b, C, P, nty)
        mask = my[..., :, None] & mx[..., None, :] & alive[sl, ..., None, None]
        bl, ci, pi, tyi, txi = torch.nonzero(mask, as_tuple=True)
        bi = bl + b0
        for m0 in range(0, bi.numel(), chunk_pairs):
            ms = slice(m0, m0 + chunk_pairs)
            b_, c_, p_, ty_, tx_ = bi[ms], ci[ms], pi[ms], tyi[ms], txi[ms]
            uu = (tx_ * T).to(dtype)[:, None] + lu  # (M, T*T)
            vv = (ty_ * T).to(dtype)[:, None] + lv
            dy = (vv - cy[c_, None]) / fy[c_, None]
            dx = (uu - cx[c_, None] - sk[c_, None] * dy) / fx[c_, None]
            aa = a[b_, c_, p_]  # (M, 3)
            oo_ = o[b_, c_, p_]
            da = dx * aa[:, 0:1] + dy * aa[:, 1:2] + aa[:, 2:3]
            od = dx * oo_[:, 0:1] + dy * oo_[:, 1:2] + oo_[:, 2:3]
            dd = dx * dx + dy * dy + 1.0
            hit = ray_interval_hit(da, od, dd, oa[b_, c_, p_, None], cc[b_, c_, p_, None], length[b_, c_, p_, None])
            flat = (((b_ - b0) * C + c_) * nty + ty_) * ntx + tx_
            out.index_add_(0, flat, hit.to(torch.int32))
        img = out.view(b1 - b0, C, nty, ntx, T, T).permute(0, 1, 2, 4, 3, 5).reshape(b1 - b0, C, nty * T, ntx * T)
        result[sl] = img[:, :, :H, :W] > 0
    return result


# ------------------------------------------------------------------------------------------------- noise
def _check_sil(sil: torch.Tensor, name: str = "sil") -> None:
    check_shape(sil, "... H W", name)
    if sil.dim() < 2:
        raise ShapeError(f"{name}: expected shape (..., H, W), got {tuple(sil.shape)}")


def flip_pixels(
    sil: torch.Tensor, fraction: float | torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Flip each pixel of bool silhouettes ``(..., H, W)`` independently with probability ``fraction``: one
    number, or one per entry of the first dim ``(B,)`` (per-sample noise of silhouettes ``(B, ..., H, W)``).

    ``generator`` (on ``sil``'s device) seeds the noise. Returns a new bool tensor.
    """
    _check_sil(sil)
    if sil.dtype != torch.bool:
        raise DTypeError(f"sil: expected a bool tensor, got {sil.dtype}")
    noise = torch.rand(sil.shape, generator=generator, device=sil.device)
    if isinstance(fraction, torch.Tensor):
        check_shape(fraction, (sil.shape[0],), "fraction")
        if fraction.numel() and not bool(((fraction >= 0) & (fraction <= 1)).all()):
            raise TorchhandError(f"fraction: expected values in [0, 1], got {fraction.tolist()}")
        fraction = fraction.to(sil.device, noise.dtype).view(-1, *[1] * (sil.dim() - 1))
    elif not 0.0 <= fraction <= 1.0:
        raise TorchhandError(f"fraction: expected in [0, 1], got {fraction!r}")
    return sil ^ (noise < fraction)


def drop_camera(sil: torch.Tensor, index: int | Sequence[int]) -> torch.Tensor:
    """A copy of silhouettes ``(..., C, H, W)`` with camera(s) ``index`` all off (a failed camera)."""
    check_shape(sil, "... C H W", "sil")
    c = sil.shape[-3]
    idx = [index] if isinstance(index, int) else list(index)
    bad = [i for i in idx if not -c <= i < c]
    if bad:
        raise TorchhandError(f"index: camera(s) {bad} out of range for {c} cameras")
    out = sil.clone()
    out[..., idx, :, :] = 0
    return out
