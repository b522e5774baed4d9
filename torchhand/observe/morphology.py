"""Morphology of binary silhouettes: dilation and erosion by a square, as separable running extrema.

Shapes: silhouettes ``(..., H, W)`` of any dtype (bool included), kept.
"""

from __future__ import annotations

import torch

from torchhand.errors import TorchhandError, check_shape

__all__ = ["dilate", "erode", "square_filter"]


def square_filter(sil: torch.Tensor, pixels: int, maximum: bool) -> torch.Tensor:
    """Separable ``(2k+1) x (2k+1)`` max (or min) filter of ``sil (..., H, W)``, stride 1, the border neutral.

    Equal to ``F.max_pool2d(x, 2k+1, stride=1, padding=k)`` (of ``-x`` for the min), computed as running maxima
    of shifted views, which is much faster than ``max_pool2d`` on the CPU and keeps the dtype (bool included).
    """
    check_shape(sil, "... H W", "sil")
    k = int(pixels)
    if k != pixels or k < 0:
        raise TorchhandError(f"pixels: expected an int >= 0, got {pixels!r}")
    op = torch.maximum if maximum else torch.minimum
    out = sil.clone()
    for dim in (-1, -2):
        src = sil if dim == -1 else out.clone()
        n = sil.shape[dim]
        for j in range(1, min(k, n - 1) + 1):
            a = out.narrow(dim, j, n - j)
            op(a, src.narrow(dim, 0, n - j), out=a)
            a = out.narrow(dim, 0, n - j)
            op(a, src.narrow(dim, j, n - j), out=a)
    return out


def dilate(sil: torch.Tensor, pixels: int = 1) -> torch.Tensor:
    """Dilate silhouettes ``(..., H, W)`` by a ``(2 pixels + 1)`` square: a stride-1 max-pool; keeps the dtype."""
    return square_filter(sil, pixels, maximum=True)


def erode(sil: torch.Tensor, pixels: int = 1) -> torch.Tensor:
    """Erode silhouettes ``(..., H, W)`` by a ``(2 pixels + 1)`` square: a stride-1 min-pool; keeps the dtype.

    Outside the image counts as neither on nor off: a silhouette that touches the border is not eaten from there.
    """
    return square_filter(sil, pixels, maximum=False)
