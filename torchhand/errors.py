"""Typed errors of the package and the input checks used at every public edge.

Every check raises a subclass of :class:`TorchhandError` (itself a ``ValueError``) whose message says what was
expected and what came, so a caller can catch one type and a user reads one clear line.
"""

from __future__ import annotations

import torch

__all__ = [
    "TorchhandError",
    "ShapeError",
    "DTypeError",
    "NonFiniteError",
    "DeviceError",
    "ModelError",
    "FileFormatError",
    "ObservationError",
    "check_tensor",
    "check_shape",
    "check_finite",
    "check_float",
    "check_same_device",
    "check_mask",
]


class TorchhandError(ValueError):
    """Base class of every error this package raises for bad input."""


class ShapeError(TorchhandError):
    """A tensor has the wrong number of dimensions or the wrong size along one of them."""


class DTypeError(TorchhandError):
    """A tensor has the wrong dtype (for example an integer pose)."""


class NonFiniteError(TorchhandError):
    """A tensor holds NaN or infinite values."""


class DeviceError(TorchhandError):
    """Tensors that must live together are on different devices."""


class ModelError(TorchhandError):
    """A hand description (URDF or shape file) lacks what the hand model needs or cannot be read."""


class FileFormatError(TorchhandError):
    """A sequence or result file is malformed, incomplete or of another format."""


class ObservationError(TorchhandError):
    """Observations cannot be used: an empty hull, a camera that sees nothing of the grid, and the like."""


def check_shape(x: torch.Tensor, spec: str, name: str = "tensor") -> dict[str, int]:
    """Check ``x`` against a shape spec such as ``"... 21 3"`` or ``"B N 3"``.

    Letters bind sizes (the same letter must have the same size everywhere it appears), numbers must match
    exactly, and a leading ``...`` admits any number of leading dimensions. Returns the bound letters.

    Raises:
        ShapeError: naming the expected and the received shape.
    """
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor of shape ({spec}), got {type(x).__name__}")
    dims = spec.split()
    ellipsis = bool(dims) and dims[0] == "..."
    if ellipsis:
        dims = dims[1:]
    shape = tuple(x.shape)
    bad = len(shape) < len(dims) if ellipsis else len(shape) != len(dims)
    bound: dict[str, int] = {}
    if not bad:
        tail = shape[len(shape) - len(dims) :] if dims else ()
        for d, s in zip(dims, tail):
            if d.isdigit():
                bad = bad or int(d) != s
            elif d in bound:
                bad = bad or bound[d] != s
            else:
                bound[d] = s
    if bad:
        raise ShapeError(f"{name}: expected shape ({spec}), got {shape}")
    return bound


def check_float(x: torch.Tensor, name: str = "tensor") -> None:
    """Raise :class:`DTypeError` unless ``x`` is a floating-point tensor."""
    if not torch.is_floating_point(x):
        raise DTypeError(f"{name}: expected a floating-point tensor (float32 or float64), got {x.dtype}")


def check_finite(x: torch.Tensor, name: str = "tensor") -> None:
    """Raise :class:`NonFiniteError` if ``x`` holds NaN or inf."""
    if not bool(torch.isfinite(x).all()):
        n_nan = int(torch.isnan(x).sum())
        n_inf = int(torch.isinf(x).sum())
        raise NonFiniteError(f"{name}: expected finite values, got {n_nan} NaN and {n_inf} inf")


def check_same_device(*tensors: torch.Tensor, names: tuple[str, ...] | None = None) -> None:
    """Raise :class:`DeviceError` unless all tensors share one device."""
    devices = [t.device for t in tensors]
    if any(d != devices[0] for d in devices):
        labels = names or tuple(f"arg{i}" for i in range(len(tensors)))
        listing = ", ".join(f"{n} on {d}" for n, d in zip(labels, devices))
        raise DeviceError(f"expected all tensors on one device, got {listing}")


def check_mask(mask: torch.Tensor, points: torch.Tensor, name: str = "mask") -> None:
    """Raise :class:`ShapeError` unless ``mask`` is a tensor shaped like ``points`` without its last dimension."""
    if not isinstance(mask, torch.Tensor) or mask.shape != points.shape[:-1]:
        got = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise ShapeError(f"{name}: expected shape {tuple(points.shape[:-1])} matching points, got {got}")


def check_tensor(x: torch.Tensor, spec: str, name: str = "tensor", finite: bool = True) -> dict[str, int]:
    """Shape, floating dtype and (optionally) finiteness in one call; returns the bound sizes."""
    bound = check_shape(x, spec, name)
    check_float(x, name)
    if finite:
        check_finite(x, name)
    return bound
