"""Pose arrays from ``.npy`` files: a ``(T, 27)`` float array, numbers only (nothing is unpickled)."""

from __future__ import annotations

import os
import warnings

import numpy as np
import torch

from torchhand.errors import FileFormatError, TorchhandError, TorchhandWarning
from torchhand.hand import motions
from torchhand.layout import JOINTS

__all__ = ["read_pose_array", "load_poses"]

_ADVICE = "expected a .npy file of a (T, 27) float array, as numpy.save writes it"


def read_pose_array(path: str | os.PathLike) -> np.ndarray:
    """The array of a ``.npy`` file; :class:`~torchhand.errors.FileFormatError` for a missing file, a folder, an
    ``.npz`` archive or anything ``numpy.load`` cannot read without unpickling."""
    try:
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise FileFormatError(f"cannot read poses from {str(path)!r}: no such file") from None
    except IsADirectoryError:
        raise FileFormatError(f"cannot read poses from {str(path)!r}: it is a folder") from None
    except (OSError, ValueError, EOFError):
        raise FileFormatError(f"cannot read poses from {str(path)!r}: not a NumPy array file ({_ADVICE})") from None
    if not isinstance(arr, np.ndarray):  # an .npz archive
        arr.close()
        raise FileFormatError(f"cannot read poses from {str(path)!r}: an .npz archive ({_ADVICE})")
    return arr


def load_poses(path: str | os.PathLike, model) -> torch.Tensor:
    """The pose sequence ``(T, 27)`` of a ``.npy`` file, checked and clamped onto the model's joint limits
    (:func:`torchhand.hand.motions.from_array`, in the model's dtype and device); joint angles that had to be
    clamped are reported in one :class:`~torchhand.errors.TorchhandWarning`. A bad array (shape, dtype, NaN) is
    a :class:`~torchhand.errors.TorchhandError` naming the file."""
    arr = read_pose_array(path)
    try:
        poses = motions.from_array(model, arr)
    except TorchhandError as e:
        raise type(e)(f"{path}: {e}") from None
    given = torch.as_tensor(arr, dtype=torch.float64)[:, JOINTS]
    moved = (poses.detach().cpu().double()[:, JOINTS] - given).abs() > 1e-6
    if bool(moved.any()):
        warnings.warn(
            f"{path}: {int(moved.any(1).sum())} of {poses.shape[0]} frames have joint angles outside the hand's "
            f"limits ({int(moved.sum())} values): clamped onto the limits",
            TorchhandWarning,
            stacklevel=2,
        )
    return poses
