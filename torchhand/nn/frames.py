"""The canonical frame of a point cloud: its centre and principal axes, from the points alone (no labels).

A network that sees clouds in their canonical frame is left a narrow set of orientations instead of all of SO(3).
The frame of ``points (..., N, 3)`` with ``mask (..., N)`` is the masked mean ``mu (..., 3)`` and the principal
axes ``A (..., 3, 3)`` (columns, a proper rotation, the largest variance first); canonical coordinates are
``q = A^T (p - mu)`` (:func:`to_canonical`) and back ``p = A q + mu`` (:func:`from_canonical`).

Sign convention: the first two axes point where the cloud's third moment along them is positive (a zero moment
keeps the sign ``eigh`` gave), the third is their cross product. The frame then follows the cloud: for a rotation
``R`` and a translation ``t``, the cloud ``R p + t`` has the frame ``(R mu + t, R A)`` and the same canonical
coordinates. Where two principal variances are equal, or a third moment is close to zero, the axes or their signs
are ill-defined and jump under small changes of the cloud; :func:`axis_flips` lists the four sign choices that a
multi-hypothesis network can cover.
"""

from __future__ import annotations

import torch

from torchhand.errors import DTypeError, check_mask, check_same_device, check_tensor

__all__ = ["canonical_frame", "to_canonical", "from_canonical", "axis_flips"]


def canonical_frame(points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The masked mean ``mu (..., 3)`` and principal axes ``A (..., 3, 3)`` of ``points (..., N, 3)``.

    ``mask (..., N)`` (bool) marks the valid points; padding does not count, whatever its values (NaN included).
    The covariance is decomposed in float64 (``eigh``) and cast back to the points' dtype; a cloud without valid
    points gets ``mu = 0``. The signs follow the module's convention (third moments positive along the first two
    axes, the third axis their cross product), so ``det A = +1``. Differentiable where the principal variances are
    distinct.

    Raises:
        ShapeError, DTypeError: unless ``points`` is a floating-point ``(..., N, 3)`` tensor and ``mask`` a bool
        ``(..., N)`` one; DeviceError: if they live on different devices.
    """
    check_tensor(points, "... N 3", "points", finite=False)
    check_mask(mask, points)
    if mask.dtype != torch.bool:
        raise DTypeError(f"mask: expected a bool tensor, got {mask.dtype}")
    check_same_device(points, mask, names=("points", "mask"))
    w = mask.to(points.dtype)[..., None]
    valid = mask[..., None]
    n = w.sum(-2).clamp(min=1)
    mu = torch.where(valid, points, 0.0).sum(-2) / n
    d = torch.where(valid, points - mu[..., None, :], 0.0)
    cov = d.transpose(-1, -2) @ d / n[..., None]
    _, vecs = torch.linalg.eigh(cov.double())
    A = vecs.flip(-1).to(points.dtype)
    skew = ((d @ A) ** 3 * w).sum(-2)
    sign = torch.where(skew[..., :2] < 0, -1.0, 1.0).to(points.dtype)
    a0, a1 = A[..., 0] * sign[..., :1], A[..., 1] * sign[..., 1:]
    return mu, torch.stack([a0, a1, torch.linalg.cross(a0, a1)], -1)


def to_canonical(points: torch.Tensor, mu: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
    """Canonical coordinates ``q = A^T (p - mu)``, ``(..., N, 3)``, of ``points (..., N, 3)`` in the frame
    ``mu (..., 3)``, ``A (..., 3, 3)`` (from :func:`canonical_frame`; leading dims broadcast).

    Raises:
        ShapeError, DTypeError: unless the three are floating-point tensors of these shapes.
    """
    _check_frame(points, mu, A)
    return (points - mu[..., None, :]) @ A


def from_canonical(q: torch.Tensor, mu: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
    """World points ``p = A q + mu``, ``(..., N, 3)``, of canonical coordinates ``q (..., N, 3)``: the inverse of
    :func:`to_canonical`.

    Raises:
        ShapeError, DTypeError: unless the three are floating-point tensors of these shapes.
    """
    _check_frame(q, mu, A, "q")
    return q @ A.transpose(-1, -2) + mu[..., None, :]


def axis_flips(dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> torch.Tensor:
    """The four proper rotations ``F (4, 3, 3)`` that keep the principal axes as lines: the identity and the
    rotations by pi about the first, second and third axis (``diag(1, -1, -1)``, ``diag(-1, 1, -1)``,
    ``diag(-1, -1, 1)``).

    ``A @ F`` are the four right-handed frames with the axes of ``A``: the sign choices that the convention of
    :func:`canonical_frame` picks among; in canonical coordinates they act as ``q -> F q``.
    """
    signs = torch.tensor([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])
    return torch.diag_embed(signs).to(device=device, dtype=dtype or torch.get_default_dtype())


def _check_frame(points: torch.Tensor, mu: torch.Tensor, A: torch.Tensor, name: str = "points") -> None:
    check_tensor(points, "... N 3", name, finite=False)
    check_tensor(mu, "... 3", "mu", finite=False)
    check_tensor(A, "... 3 3", "A", finite=False)
