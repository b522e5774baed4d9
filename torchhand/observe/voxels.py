"""Simulated voxel hands: solid cylinders filled with the voxel centres of a regular world grid.

This is the simulation protocol of the paper (section 5): the posed hand is a set of solid cylinders (fingers
and palm), and every voxel centre that falls inside one of them is an observation. The grid is fixed in the
world: voxel centres sit at integer multiples of ``voxel_size`` along each axis, so a voxel shared by two
overlapping cylinders is one voxel.

Realism options are separate plain functions on the padded voxel set ``(points, mask, labels)``, each seeded
by a ``torch.Generator``:

- :func:`jitter` moves every voxel by Gaussian noise,
- :func:`add_outliers` scatters clutter points (label -1) in each frame's bounding box,
- :func:`drop_voxels` removes a missing part (a ball) or drops voxels independently.

:func:`pad_stack` is the package's one padding helper: it stacks ragged voxel sets (or sequences of them) into
the padded layout below.

:func:`segment_moments` gives the per-label sample mean and covariance of a voxel set, and
:func:`cylinder_moments` the analytic covariance of a uniformly filled cylinder, so that voxel moments can be
compared with the Gaussian shapes of the hand model.

Shapes: B batch, P primitives (cylinders), N voxels (padded), K segments. Every voxel set is padded across the
batch: ``points (B, N, 3)``, ``mask (B, N)`` bool, ``labels (B, N)`` long; padded entries have ``mask`` False,
zero points and label -1, and the functions here return the valid voxels of each frame first.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from torchhand.errors import (
    DTypeError,
    ShapeError,
    TorchhandError,
    check_same_device,
    check_shape,
    check_tensor,
)

__all__ = [
    "pad_stack",
    "masked_bounds",
    "fill_cylinders",
    "jitter",
    "add_outliers",
    "drop_voxels",
    "segment_moments",
    "cylinder_moments",
]


def pad_stack(
    tensors: Sequence[torch.Tensor],
    value: float | bool = 0,
    ragged: int = 1,
    min_size: Sequence[int] = (),
) -> torch.Tensor:
    """Stack tensors along a new first dim, padding their first ``ragged`` dims at the end with ``value``.

    The padded sizes are the largest of the inputs (and at least ``min_size``, one entry per ragged dim); the
    other dims must agree. Voxel sets of several frames, ``points (N_b, 3)`` -> ``(B, N, 3)`` with
    ``mask (N_b,)`` -> ``(B, N)`` padded False; sequences ``(T_s, N_s, 3)`` with ``ragged=2`` -> ``(S, T, N, 3)``.
    The result has the dtype and device of the first tensor.

    Raises:
        ShapeError: for no tensors, tensors of different dims, or different sizes outside the ragged dims.
    """
    if len(tensors) == 0:
        raise ShapeError("pad_stack: expected at least one tensor, got none")
    first = tensors[0]
    for i, x in enumerate(tensors):
        if x.ndim != first.ndim or x.ndim < ragged or x.shape[ragged:] != first.shape[ragged:]:
            raise ShapeError(
                f"pad_stack: tensor {i} has shape {tuple(x.shape)}, tensor 0 {tuple(first.shape)}: "
                f"only the first {ragged} dim(s) may differ"
            )
    floor = list(min_size) + [0] * (ragged - len(min_size))
    sizes = [max([floor[d]] + [int(x.shape[d]) for x in tensors]) for d in range(ragged)]
    out = first.new_full((len(tensors), *sizes, *first.shape[ragged:]), value)
    for i, x in enumerate(tensors):
        out[(i, *(slice(0, n) for n in x.shape[:ragged]))] = x
    return out


# Voxel centres within this fraction of a voxel outside a cylinder's surface still count as inside, so that
# centres lying exactly on a surface (axis-aligned cylinders that start on a grid point) are counted the same
# way on every device and dtype instead of by round-off.
_BOUNDARY_TOL = 1e-3
# Bytes of the dense array over the frames' boxes that one pass of fill_cylinders may use; larger batches are
# filled in groups of frames (one frame alone may exceed it).
_DENSE_LIMIT = 1 << 27


def fill_cylinders(
    start: torch.Tensor,
    end: torch.Tensor,
    radius: torch.Tensor,
    labels: torch.Tensor,
    voxel_size: float = 0.003,
    valid: torch.Tensor | None = None,
    chunk_size: int = 1 << 19,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Voxel centres of a fixed world grid that lie inside at least one solid cylinder.

    A cylinder ``p`` of frame ``b`` is the flat-capped solid around the segment from ``start[b, p]`` to
    ``end[b, p]``: a point ``x`` is inside when its axial coordinate ``t = (x - start) . d`` (``d`` the unit
    axis) lies in ``[0, length]`` and its distance to the axis is at most ``radius``. Voxel centres are
    the points ``voxel_size * (i, j, k)`` for integers ``i, j, k``; a centre inside several cylinders appears
    once, with the label of the lowest-index cylinder that contains it. Within a frame the voxels are
    ordered by their grid index (x, then y, then z).

    Each cylinder is scanned in grid columns of its axis-aligned bounding box; the voxels of a column that lie
    inside form one interval, solved in closed form, so only inside voxels are enumerated. Columns are
    processed in chunks that produce at most ``chunk_size`` voxels; each voxel found marks its entry of one
    dense byte array over every frame's bounding box (the lowest cylinder index wins), whose occupied entries
    in index order are the output, so no sort is needed. The working memory is one chunk, the output and
    one byte per voxel of the frames' boxes (about 0.1 MB per hand at 3 mm). Centres within 0.1% of a
    voxel outside a surface count as inside, so that centres exactly on a surface are counted the same way
    on every device and dtype.

    Args:
        start: ``(B, P, 3)`` first cap centres, in metres (float; sets dtype and device of the outputs).
        end: ``(B, P, 3)`` second cap centres.
        radius: ``(P,)`` or ``(B, P)`` radii, non-negative.
        labels: ``(P,)`` integer label of each cylinder (for example its segment index; several cylinders
            may share one label).
        voxel_size: grid spacing in metres.
        valid: optional ``(P,)`` or ``(B, P)`` bool; cylinders marked False are left out. Cylinders of zero
            length hold no voxels.
        chunk_size: bound on the number of voxels produced per chunk.

    Returns:
        points: ``(B, N, 3)`` voxel centres, N the largest voxel count of the batch, padded with zeros.
        mask: ``(B, N)`` bool, True for real voxels (they come first in each frame).
        labels: ``(B, N)`` long, the label of the first cylinder containing each voxel, -1 for padding.

    Raises:
        ShapeError, DTypeError, NonFiniteError: for malformed inputs.
        TorchhandError: for a non-positive ``voxel_size``, a negative radius or a non-positive ``chunk_size``.
    """
    bound = check_tensor(start, "B P 3", "start")
    B, P = bound["B"], bound["P"]
    check_tensor(end, f"{B} {P} 3", "end")
    check_same_device(start, end, radius, labels, names=("start", "end", "radius", "labels"))
    if radius.dim() == 1:
        check_tensor(radius, f"{P}", "radius")
    else:
        check_tensor(radius, f"{B} {P}", "radius")
    check_shape(labels, f"{P}", "labels")
    if labels.is_floating_point() or labels.is_complex() or labels.dtype == torch.bool:
        raise DTypeError(f"labels: expected an integer tensor, got {labels.dtype}")
    if not voxel_size > 0:
        raise TorchhandError(f"voxel_size: expected a positive number, got {voxel_size}")
    if chunk_size < 1:
        raise TorchhandError(f"chunk_size: expected a positive integer, got {chunk_size}")
    if bool((radius < 0).any()):
        raise TorchhandError(f"radius: expected non-negative radii, got minimum {float(radius.min())}")
    dtype, device = start.dtype, start.device
    start, end = start.detach(), end.detach()  # voxel centres are grid points: nothing to differentiate
    r = radius.detach().to(dtype).expand(B, P)
    axis = end - start
    length = torch.linalg.vector_norm(axis, dim=-1)  # (B, P)
    use = length > 0
    if valid is not None:
        if valid.dtype != torch.bool:
            raise DTypeError(f"valid: expected a bool tensor, got {valid.dtype}")
        if valid.dim() == 1:
            check_shape(valid, f"{P}", "valid")
        else:
            check_shape(valid, f"{B} {P}", "valid")
        use = use & valid.to(device).expand(B, P)
    d = axis / length.clamp_min(torch.finfo(dtype).tiny).unsqueeze(-1)

    vs = float(voxel_size)
    tol = _BOUNDARY_TOL * vs
    # Half extent of the cap discs along each world axis: r * sqrt(1 - d_i^2).
    disc = (r + tol).unsqueeze(-1) * (1 - d * d).clamp_min(0).sqrt()
    lo = torch.ceil((torch.minimum(start, end) - disc - tol) / vs).long()  # first grid index in the box
    hi = torch.floor((torch.maximum(start, end) + disc + tol) / vs).long()  # last grid index in the box
    dims = (hi - lo + 1).clamp_min(0)  # (B, P, 3)
    use = use & (dims > 0).all(-1)

    # Every frame's voxels are found in the box of its used cylinders, as indices of one dense array of all
    # frames' boxes (frame-major, then x, y, z): the lowest cylinder index of each voxel is kept there, and the
    # occupied entries, in index order, are the voxels in grid order.
    big = torch.iinfo(torch.long).max // 4
    box_lo = torch.where(use[..., None], lo, big).amin(1)  # (B, 3)
    box_hi = torch.where(use[..., None], hi, -big).amax(1)
    any_use = use.any(1)
    box_lo = torch.where(any_use[:, None], box_lo, 0)
    ext = torch.where(any_use[:, None], box_hi - box_lo + 1, 0)  # (B, 3)
    vol = ext.prod(-1)
    total_vol = int(vol.sum())
    if B > 1 and total_vol > _DENSE_LIMIT:  # frames far apart or huge: fill groups of frames, then stack
        groups: list[list[int]] = [[]]
        acc = 0
        for i, v in enumerate(vol.tolist()):  # consecutive frames within the budget (or one frame alone)
            if groups[-1] and acc + v > _DENSE_LIMIT:
                groups.append([])
                acc = 0
            groups[-1].append(i)
            acc += v
        parts = []
        for group in groups:
            rows = torch.tensor(group, device=device)
            r_k = radius if radius.dim() == 1 else radius.index_select(0, rows)
            v_k = valid if valid is None or valid.dim() == 1 else valid.index_select(0, rows.to(valid.device))
            parts.append(fill_cylinders(start[rows], end[rows], r_k, labels, voxel_size, v_k, chunk_size))
        N = max(p[0].shape[1] for p in parts)
        return tuple(
            torch.cat([torch.nn.functional.pad(p[i], (0, 0, 0, N - p[i].shape[1]) if i == 0 else (0, N - p[i].shape[1]),
                                               value=(0, False, -1)[i]) for p in parts])
            for i in range(3)
        )  # fmt: skip
    vol_off = vol.cumsum(0) - vol  # (B,) first entry of each frame's box
    strides = torch.stack([ext[:, 1] * ext[:, 2], ext[:, 2], torch.ones_like(ext[:, 2])], -1)  # (B, 3)

    # Each cylinder is scanned in grid columns along the world axis a most oblique to its own axis
    # (smallest |d_a|, so 1 - d_a^2 >= 2/3); the voxels of a column inside the cylinder form one interval
    # that is solved in closed form, so only voxels that are inside are ever enumerated.
    col_axis = d.abs().argmin(-1)  # (B, P)
    ax_u = torch.where(col_axis == 0, 1, 0)
    ax_w = torch.where(col_axis == 2, 1, 2)
    dims_u = dims.gather(-1, ax_u.unsqueeze(-1)).squeeze(-1)
    dims_w = dims.gather(-1, ax_w.unsqueeze(-1)).squeeze(-1)
    depth = dims.gather(-1, col_axis.unsqueeze(-1)).squeeze(-1)
    ncol = torch.where(use, dims_u * dims_w, 0).reshape(-1)  # (B*P,)
    st = strides[:, None, :].expand(B, P, 3)
    key0 = vol_off[:, None] + ((lo - box_lo[:, None]) * st).sum(-1)  # (B, P) entry of each box's first voxel
    ints = torch.cat(
        [lo, dims_w.unsqueeze(-1), ax_u.unsqueeze(-1), ax_w.unsqueeze(-1), col_axis.unsqueeze(-1),
         key0.unsqueeze(-1), st.gather(-1, ax_u[..., None]), st.gather(-1, ax_w[..., None]),
         st.gather(-1, col_axis[..., None])], dim=-1,
    ).reshape(B * P, 11)  # fmt: skip
    floats = torch.cat([start, d, length.unsqueeze(-1), r.unsqueeze(-1)], dim=-1).reshape(B * P, 8)
    cum = ncol.cumsum(0)
    total = int(cum[-1]) if cum.numel() else 0
    max_depth = int(torch.where(use, depth, 0).max()) if use.numel() else 0
    step = max(1, chunk_size // max(1, max_depth))
    code_dtype = torch.int8 if P < 127 else (torch.int16 if P < 32767 else torch.int32)
    empty = torch.iinfo(code_dtype).max
    dense = torch.full((int(vol.sum()),), empty, dtype=code_dtype, device=device)
    cyl_code = (torch.arange(B * P, device=device) % P).to(code_dtype)

    for s0 in range(0, total, step):
        flat = torch.arange(s0, min(s0 + step, total), device=device)
        cyl = torch.searchsorted(cum, flat, right=True)
        local = flat - (cum - ncol).index_select(0, cyl)
        g = ints.index_select(0, cyl)
        c = floats.index_select(0, cyl)
        iu = local // g[:, 3]
        iw = local % g[:, 3]
        base = g[:, :3].clone()
        base.scatter_add_(1, g[:, 4:5], iu.unsqueeze(1))
        base.scatter_add_(1, g[:, 5:6], iw.unsqueeze(1))
        a_col = g[:, 6:7]
        v0 = base.to(dtype) * vs - c[:, 0:3]  # column origin at the box's first voxel: v0 stays small
        dd = c[:, 3:6]
        d_a = dd.gather(1, a_col).squeeze(1)
        t0 = (v0 * dd).sum(-1)
        # Point v0 + s e_a (s from the column origin): axial t0 + s d_a, squared radial A s^2 + 2 Bq s + Cq.
        A = 1 - d_a * d_a
        Bq = v0.gather(1, a_col).squeeze(1) - t0 * d_a
        Cq = (v0 * v0).sum(-1) - t0 * t0
        rr = c[:, 7] + tol
        disc_q = Bq * Bq - A * (Cq - rr * rr)
        root = disc_q.clamp_min(0).sqrt()
        s_lo = (-Bq - root) / A
        s_hi = (-Bq + root) / A
        slope = torch.where(d_a.abs() > 0, d_a, 1.0)
        c1 = (-tol - t0) / slope
        c2 = (c[:, 6] + tol - t0) / slope
        flat_cap = d_a.abs() > 0
        s_lo = torch.where(flat_cap, torch.maximum(s_lo, torch.minimum(c1, c2)), s_lo)
        s_hi = torch.where(flat_cap, torch.minimum(s_hi, torch.maximum(c1, c2)), s_hi)
        k_lo = torch.ceil(s_lo / vs).long().clamp_min(0)  # offsets from the column origin
        k_hi = torch.floor(s_hi / vs).long().clamp_max(max_depth)
        ok = (disc_q >= 0) & (flat_cap | ((t0 >= -tol) & (t0 <= c[:, 6] + tol)))
        count = torch.where(ok, (k_hi - k_lo + 1).clamp_min(0), 0)
        nz = count > 0
        count, cyl, gk = count[nz], cyl[nz], g[nz]
        col_key = gk[:, 7] + iu[nz] * gk[:, 8] + iw[nz] * gk[:, 9] + k_lo[nz] * gk[:, 10]
        col = torch.repeat_interleave(torch.arange(count.numel(), device=device), count)
        off = torch.arange(col.numel(), device=device) - (count.cumsum(0) - count).index_select(0, col)
        key = col_key.index_select(0, col) + off * gk[:, 10].index_select(0, col)
        dense.scatter_reduce_(0, key, cyl_code.index_select(0, cyl).index_select(0, col), "amin")

    keys = torch.nonzero(dense != empty).squeeze(1)  # ascending: frame, then grid order
    code = dense.index_select(0, keys).long()
    batch = torch.searchsorted(vol_off + vol, keys, right=True)
    rem = keys - vol_off.index_select(0, batch)
    sb = strides.index_select(0, batch)
    i = rem // sb[:, 0]
    rem = rem - i * sb[:, 0]
    j = rem // sb[:, 1]
    idx = torch.stack([i, j, rem - j * sb[:, 1]], -1) + box_lo.index_select(0, batch)

    n = torch.bincount(batch, minlength=B)
    N = int(n.max()) if B > 0 and batch.numel() else 0
    pos = torch.arange(batch.numel(), device=device) - (n.cumsum(0) - n)[batch]
    points = torch.zeros(B, N, 3, dtype=dtype, device=device)
    mask = torch.zeros(B, N, dtype=torch.bool, device=device)
    out_labels = torch.full((B, N), -1, dtype=torch.long, device=device)
    points[batch, pos] = idx.to(dtype) * vs
    mask[batch, pos] = True
    out_labels[batch, pos] = labels.long()[code]
    return points, mask, out_labels


def _check_voxel_set(points: torch.Tensor, mask: torch.Tensor, labels: torch.Tensor) -> tuple[int, int]:
    bound = check_tensor(points, "B N 3", "points")
    B, N = bound["B"], bound["N"]
    check_shape(mask, f"{B} {N}", "mask")
    check_shape(labels, f"{B} {N}", "labels")
    if mask.dtype != torch.bool:
        raise DTypeError(f"mask: expected a bool tensor, got {mask.dtype}")
    if labels.is_floating_point() or labels.is_complex() or labels.dtype == torch.bool:
        raise DTypeError(f"labels: expected an integer tensor, got {labels.dtype}")
    check_same_device(points, mask, labels, names=("points", "mask", "labels"))
    return B, N


def _repack(
    points: torch.Tensor, mask: torch.Tensor, labels: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Move the valid entries of each frame first (keeping their order) and trim N to the largest count."""
    order = torch.sort((~mask).to(torch.uint8), dim=1, stable=True).indices
    n_max = int(mask.sum(1).max()) if mask.shape[0] > 0 else 0
    order = order[:, :n_max]
    mask = mask.gather(1, order)
    points = points.gather(1, order.unsqueeze(-1).expand(-1, -1, 3)) * mask.unsqueeze(-1)
    labels = torch.where(mask, labels.long().gather(1, order), -1)
    return points, mask, labels


def _random(kind: str, shape: tuple[int, ...], generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """Uniform or normal samples drawn on the generator's device (CPU by default), moved to ``like``."""
    gen_device = generator.device if generator is not None else like.device
    fn = torch.randn if kind == "normal" else torch.rand
    return fn(shape, generator=generator, device=gen_device, dtype=like.dtype).to(like.device)


def jitter(
    points: torch.Tensor,
    mask: torch.Tensor,
    labels: torch.Tensor,
    sigma: float | torch.Tensor,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Add isotropic Gaussian noise of standard deviation ``sigma`` (metres; a number, or one per frame ``(B,)``)
    to every valid voxel.

    Args:
        points: ``(B, N, 3)`` voxel positions.
        mask: ``(B, N)`` bool.
        labels: ``(B, N)`` integer labels (kept).
        sigma: noise standard deviation, non-negative.
        generator: seeds the noise (samples are drawn on its device, then moved to ``points``).

    Returns:
        ``(points, mask, labels)`` repacked; padded entries stay zero.
    """
    B, _ = _check_voxel_set(points, mask, labels)
    if isinstance(sigma, torch.Tensor):
        check_shape(sigma, f"{B}", "sigma")
        if not bool((sigma >= 0).all()):
            raise TorchhandError(f"sigma: expected non-negative values, got minimum {float(sigma.min())}")
        sigma = sigma.to(points).reshape(B, 1, 1)
    elif not sigma >= 0:
        raise TorchhandError(f"sigma: expected a non-negative number, got {sigma}")
    noise = _random("normal", tuple(points.shape), generator, points)
    points = points + sigma * noise * mask.unsqueeze(-1)
    return _repack(points, mask, labels)


def masked_bounds(points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-frame bounding box ``(lo (B, 3), hi (B, 3))`` of the valid points of ``points (B, N, 3)``; a frame
    without valid points gets ``lo = +max``, ``hi = -max`` of the dtype (an empty box)."""
    big = torch.finfo(points.dtype).max
    lo = torch.where(mask.unsqueeze(-1), points, big).amin(1)
    hi = torch.where(mask.unsqueeze(-1), points, -big).amax(1)
    return lo, hi


def add_outliers(
    points: torch.Tensor,
    mask: torch.Tensor,
    labels: torch.Tensor,
    fraction: float | torch.Tensor,
    box: tuple[torch.Tensor, torch.Tensor] | None = None,
    margin: float = 0.01,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Add ``round(fraction * n)`` uniformly scattered clutter points to each frame of ``n`` voxels.

    The clutter is uniform in ``box`` when given, else in the axis-aligned bounding box of each frame's valid
    voxels grown by ``margin`` on every side. It gets label -1 and ``mask`` True, and follows the frame's
    voxels.

    Args:
        points: ``(B, N, 3)`` voxel positions.
        mask: ``(B, N)`` bool.
        labels: ``(B, N)`` integer labels.
        fraction: number of outliers per voxel, non-negative: a number, or one per frame ``(B,)``.
        box: optional ``(lo, hi)``, each ``(3,)`` or ``(B, 3)``: corners of the clutter box in metres.
        margin: growth of the default box, in metres.
        generator: seeds the clutter positions.

    Returns:
        ``(points, mask, labels)`` with ``N' = max(n + round(fraction * n))`` entries, valid first.
    """
    B, _ = _check_voxel_set(points, mask, labels)
    if isinstance(fraction, torch.Tensor):
        check_shape(fraction, f"{B}", "fraction")
        if not bool((fraction >= 0).all()):
            raise TorchhandError(f"fraction: expected non-negative values, got minimum {float(fraction.min())}")
        fraction = fraction.to(device=points.device, dtype=torch.float64)
    elif not fraction >= 0:
        raise TorchhandError(f"fraction: expected a non-negative number, got {fraction}")
    points, mask, labels = _repack(points, mask, labels)
    n = mask.sum(1)
    m = torch.floor(n.to(torch.float64) * fraction + 0.5).long()
    if box is None:
        lo, hi = masked_bounds(points, mask)
        lo, hi = lo - margin, hi + margin
        m = torch.where(n > 0, m, 0)
    else:
        lo, hi = box
        for name, corner in (("box[0]", lo), ("box[1]", hi)):
            check_tensor(corner, "... 3", name)
            if corner.dim() > 2 or (corner.dim() == 2 and corner.shape[0] not in (1, B)):
                raise ShapeError(f"{name}: expected shape (3) or ({B} 3), got {tuple(corner.shape)}")
        lo = lo.to(points).expand(B, 3)
        hi = hi.to(points).expand(B, 3)
    m_max = int(m.max()) if B > 0 else 0
    n_new = int((n + m).max()) if B > 0 else 0
    N = points.shape[1]
    pad = n_new - N
    points = torch.cat([points, points.new_zeros(B, pad, 3)], 1)
    mask = torch.cat([mask, mask.new_zeros(B, pad)], 1)
    labels = torch.cat([labels, labels.new_full((B, pad), -1)], 1)
    if m_max > 0:
        u = _random("uniform", (B, m_max, 3), generator, points)
        clutter = lo.unsqueeze(1) + u * (hi - lo).unsqueeze(1)
        j = torch.arange(m_max, device=points.device)
        sel = j.unsqueeze(0) < m.unsqueeze(1)  # (B, m_max)
        b_idx = torch.arange(B, device=points.device).unsqueeze(1).expand(B, m_max)[sel]
        pos = (n.unsqueeze(1) + j.unsqueeze(0))[sel]
        points[b_idx, pos] = clutter[sel]
        mask[b_idx, pos] = True
        labels[b_idx, pos] = -1
    return points, mask, labels


def drop_voxels(
    points: torch.Tensor,
    mask: torch.Tensor,
    labels: torch.Tensor,
    fraction: float,
    mode: str = "region",
    radius: float | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Remove about ``fraction`` of each frame's voxels.

    ``mode="random"`` drops every voxel independently with probability ``fraction``. ``mode="region"`` cuts
    out missing parts: balls around random voxels. With ``radius=None`` one ball around one random voxel
    takes the ``round(fraction * n)`` nearest voxels (and any tied at the same distance); with a ``radius`` in
    metres, balls of that radius around random remaining voxels are removed until at least
    ``round(fraction * n)`` voxels are gone.

    Args:
        points: ``(B, N, 3)`` voxel positions.
        mask: ``(B, N)`` bool.
        labels: ``(B, N)`` integer labels.
        fraction: in ``[0, 1]``.
        mode: ``"region"`` or ``"random"``.
        radius: ball radius for ``mode="region"``, or None for one ball sized to ``fraction``.
        generator: seeds the choice of voxels.

    Returns:
        ``(points, mask, labels)`` repacked, the kept voxels first in their original order.
    """
    B, N = _check_voxel_set(points, mask, labels)
    if not 0 <= fraction <= 1:
        raise TorchhandError(f"fraction: expected a number in [0, 1], got {fraction}")
    if mode not in ("region", "random"):
        raise TorchhandError(f"mode: expected 'region' or 'random', got {mode!r}")
    if radius is not None and not radius > 0:
        raise TorchhandError(f"radius: expected a positive number or None, got {radius}")
    if mode == "random":
        keep = mask & (_random("uniform", (B, N), generator, points) >= fraction)
        return _repack(points, keep, labels)

    n = mask.sum(1)
    target = torch.floor(n.to(torch.float64) * fraction + 0.5).long()
    keep = mask.clone()
    if radius is None:
        seed = _pick(keep, generator, points)
        dist = torch.linalg.vector_norm(points - seed.unsqueeze(1), dim=-1)
        dist = torch.where(keep, dist, torch.inf)
        ranked = torch.sort(dist, dim=1).values
        kth = ranked.gather(1, (target - 1).clamp_min(0).unsqueeze(1))  # (B, 1)
        drop = keep & (dist <= kth) & (target > 0).unsqueeze(1)
        keep = keep & ~drop
    else:
        removed = torch.zeros_like(n)
        while True:
            todo = (removed < target) & keep.any(1)
            if not bool(todo.any()):
                break
            seed = _pick(keep, generator, points)
            dist = torch.linalg.vector_norm(points - seed.unsqueeze(1), dim=-1)
            drop = keep & (dist <= radius) & todo.unsqueeze(1)
            drop |= keep & todo.unsqueeze(1) & (dist == 0)  # the seed itself, whatever the radius
            removed = removed + drop.sum(1)
            keep = keep & ~drop
    return _repack(points, keep, labels)


def _pick(keep: torch.Tensor, generator: torch.Generator | None, points: torch.Tensor) -> torch.Tensor:
    """One uniformly chosen valid point per frame, ``(B, 3)`` (arbitrary for frames with none)."""
    u = _random("uniform", tuple(keep.shape), generator, points)
    j = torch.where(keep, u, -1.0).argmax(1)
    return points.gather(1, j.view(-1, 1, 1).expand(-1, 1, 3)).squeeze(1)


def segment_moments(
    points: torch.Tensor, mask: torch.Tensor, labels: torch.Tensor, num_segments: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-label voxel count, sample mean and covariance.

    The covariance is the maximum-likelihood one (divided by the count, as in the M-step). Voxels with
    ``mask`` False or a label outside ``[0, num_segments)`` are ignored; empty segments get zeros.

    Args:
        points: ``(B, N, 3)``.
        mask: ``(B, N)`` bool.
        labels: ``(B, N)`` integer labels.
        num_segments: K.

    Returns:
        counts: ``(B, K)`` long.
        means: ``(B, K, 3)``.
        covariances: ``(B, K, 3, 3)``.
    """
    B, N = _check_voxel_set(points, mask, labels)
    K = int(num_segments)
    if K < 1:
        raise TorchhandError(f"num_segments: expected a positive integer, got {num_segments}")
    use = mask & (labels >= 0) & (labels < K)
    lab = torch.where(use, labels.long(), 0)
    w = use.to(points.dtype).unsqueeze(-1)
    counts = torch.zeros(B, K, dtype=torch.long, device=points.device).scatter_add_(1, lab, use.long())
    denom = counts.clamp_min(1).to(points.dtype).unsqueeze(-1)
    sums = points.new_zeros(B, K, 3).scatter_add_(1, lab.unsqueeze(-1).expand(B, N, 3), points * w)
    means = sums / denom
    centred = (points - means.gather(1, lab.unsqueeze(-1).expand(B, N, 3))) * w
    outer = (centred.unsqueeze(-1) * centred.unsqueeze(-2)).reshape(B, N, 9)
    cov = points.new_zeros(B, K, 9).scatter_add_(1, lab.unsqueeze(-1).expand(B, N, 9), outer)
    return counts, means, (cov / denom).reshape(B, K, 3, 3)


def cylinder_moments(length: torch.Tensor | float, radius: torch.Tensor | float) -> torch.Tensor:
    """Covariance diagonal of a uniformly filled solid cylinder in its own frame (axis along y).

    ``(r^2 / 4, L^2 / 12, r^2 / 4)``; the centroid is the middle of the axis.

    Args:
        length: ``(...)`` or a number, L.
        radius: ``(...)`` or a number, r (broadcast against ``length``).

    Returns:
        ``(..., 3)`` variances along x, y, z; dtype from the tensor inputs (default dtype for numbers).
    """
    ref = length if isinstance(length, torch.Tensor) else radius
    if isinstance(ref, torch.Tensor):
        if not ref.is_floating_point():
            raise DTypeError(f"cylinder_moments: expected floating-point inputs, got {ref.dtype}")
        L = torch.as_tensor(length, dtype=ref.dtype, device=ref.device)
        r = torch.as_tensor(radius, dtype=ref.dtype, device=ref.device)
    else:
        L, r = torch.tensor(float(length)), torch.tensor(float(radius))
    L, r = torch.broadcast_tensors(L, r)
    return torch.stack([r * r / 4, L * L / 12, r * r / 4], dim=-1)
