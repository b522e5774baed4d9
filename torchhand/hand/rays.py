"""Ray-cylinder intersection: whether rays meet solid, flat-capped cylinders.

A cylinder is the solid set ``{x : |x - start - h a| <= r for some h in [0, L]}`` with unit axis
``a = (end - start) / L`` and length ``L = |end - start|``. The solid is convex, so a ray ``s * d`` (``s >= 0``)
meets it exactly when three parameter intervals overlap: the ray's ``s >= 0``, the interval where the ray is
within ``r`` of the infinite axis line (a quadratic), and the slab ``0 <= h(s) <= L`` between the caps (linear).

Used by the silhouette renderer (:mod:`torchhand.observe.render`) and by the hull-aware fit
(:mod:`torchhand.estimate.hull`), which asks whether a voxel lies in the model's own visual hull.
"""

from __future__ import annotations

import torch

__all__ = ["ray_cylinder_hit", "ray_interval_hit"]


def ray_cylinder_hit(
    dirs: torch.Tensor,
    start: torch.Tensor,
    end: torch.Tensor,
    radius: torch.Tensor,
) -> torch.Tensor:
    """Whether rays from the origin meet solid cylinders (the reference kernel, any broadcastable shapes).

    Args:
        dirs: ray directions ``(..., 3)`` (rays ``s * dirs`` with ``s >= 0``, from the origin; any length).
        start: cylinder start points ``(..., 3)``, in the frame of the rays.
        end: cylinder end points ``(..., 3)``.
        radius: cylinder radii ``(...)``.

    Returns:
        ``(...)`` bool, broadcast over the inputs.
    """
    axis = end - start
    length = axis.norm(dim=-1)
    fallback = torch.zeros_like(axis)
    fallback[..., 2] = 1.0
    a = torch.where((length > 0)[..., None], axis / length.clamp_min(1e-30)[..., None], fallback)
    o = -start
    oa = (o * a).sum(-1)
    da = (dirs * a).sum(-1)
    od = (o * dirs).sum(-1)
    dd = (dirs * dirs).sum(-1)
    oo = (o * o).sum(-1)
    return ray_interval_hit(da, od, dd, oa, oo - oa * oa - radius * radius, length)


def ray_interval_hit(
    da: torch.Tensor, od: torch.Tensor, dd: torch.Tensor, oa: torch.Tensor, cc: torch.Tensor, length: torch.Tensor
) -> torch.Tensor:
    """The interval test behind :func:`ray_cylinder_hit`, from precomputed dot products (for kernels that share
    them over many rays).

    ``da = d.a``, ``od = o.d``, ``dd = |d|^2``, ``oa = o.a``, ``cc = |o_perp|^2 - r^2`` and ``length = L``, where
    ``o`` is the ray origin relative to the cylinder start.
    """
    A = dd - da * da  # |d_perp|^2
    Bq = od - oa * da  # o_perp . d_perp
    disc = Bq * Bq - A * cc
    par = A <= 1e-12 * dd  # ray parallel to the axis
    sq = disc.clamp_min(0).sqrt()
    inv_a = 1.0 / torch.where(par, torch.ones_like(A), A)
    inf = torch.full_like(A, float("inf"))
    inside_line = cc <= 0
    s1 = torch.where(par, torch.where(inside_line, -inf, inf), (-Bq - sq) * inv_a)
    s2 = torch.where(par, torch.where(inside_line, inf, -inf), (-Bq + sq) * inv_a)
    # slab 0 <= oa + s da <= L
    ta = -oa / da
    tb = (length - oa) / da
    t1 = torch.minimum(ta, tb)
    t2 = torch.maximum(ta, tb)
    lo = torch.maximum(torch.maximum(s1, t1), torch.zeros_like(s1))
    hi = torch.minimum(s2, t2)
    return (disc >= 0) & (lo <= hi)
