"""A frame-level PyTorch ``Dataset`` over sequence files, and the collate function for its ragged voxel sets."""

from __future__ import annotations

import bisect
import contextlib
import glob
import os
from collections.abc import Sequence
from typing import Any

import h5py
import numpy as np
import torch

from torchhand.data import hdf5
from torchhand.data.sequence import SequenceContents, inspect_sequence, read_frame
from torchhand.errors import FileFormatError, ShapeError, TorchhandError
from torchhand.observe.voxels import pad_stack

__all__ = ["SequenceDataset", "collate_padded"]


class SequenceDataset(torch.utils.data.Dataset):
    """Frames of one or more sequence files, one item per frame (frames of all files, in file order).

    The constructor reads each file's metadata (checked, then closed) to count its frames. Files are opened
    lazily on first access in each process and the handles kept per process id, so the dataset works with
    a ``DataLoader`` with ``num_workers > 0`` (fork or spawn); handles are never pickled.

    Args:
        files: a folder (its ``*.h5`` and ``*.hdf5`` files, sorted by name), one file, or a list of files.
        transform: optional callable applied to each item dict.
        keys: the per-frame datasets to read (of ``points``, ``mask``, ``labels``, ``silhouettes``, ``pose``,
            ``keypoints``; ``mask`` comes with ``points``); default: all the files have. Only these are read.
        num_points: with ``M``, each item holds a random subset of ``M`` of its frame's valid voxels (drawn with
            replacement when the frame has fewer; ``mask`` then marks the ``M`` draws valid, and is all False for
            a frame without voxels), so items of all frames have the same shape and PyTorch's default collate
            works. The draw depends only on ``(seed, epoch, index)``: the same in every worker and every run;
            call :meth:`set_epoch` to draw anew each epoch.
        seed: the seed of those draws.

    Items are dicts of CPU tensors: ``points (N, 3)``, ``mask (N,)``, ``labels (N,)``, ``silhouettes
    (C, H, W)``, ``pose (27,)``, ``keypoints (21, 3)`` when the file has them (or those of ``keys``), and
    ``sequence`` (index of the file) and ``frame`` (index in the file), 0-d long tensors. Files with different
    N need :func:`collate_padded` (or ``num_points``).
    """

    def __init__(
        self,
        files: str | os.PathLike | Sequence[str | os.PathLike],
        transform: Any = None,
        keys: Sequence[str] | None = None,
        num_points: int | None = None,
        seed: int = 0,
    ):
        if isinstance(files, str | os.PathLike):
            root = os.fspath(files)
            if os.path.isdir(root):
                paths = sorted(glob.glob(os.path.join(root, "*.h5")) + glob.glob(os.path.join(root, "*.hdf5")))
            else:
                paths = [root]
        else:
            paths = [os.fspath(p) for p in files]
        self.paths: list[str] = paths
        self.transform = transform
        self._contents: list[SequenceContents] = []
        for p in paths:
            with hdf5.open_file(p) as f:
                self._contents.append(inspect_sequence(p, f))
        self.keys = _check_keys(keys, num_points)
        if self.keys is not None:
            for p, c in zip(paths, self._contents):
                missing = [k for k in self.keys if k not in c.present]
                if missing:
                    raise FileFormatError(f"{p}: no /{', /'.join(missing)} for keys {list(self.keys)}")
        if num_points is not None and (isinstance(num_points, bool) or int(num_points) != num_points or num_points < 1):
            raise TorchhandError(f"num_points: expected a positive int or None, got {num_points!r}")
        self.num_points = None if num_points is None else int(num_points)
        self.seed = int(seed)
        self.epoch = 0
        self.frame_counts: list[int] = [c.num_frames for c in self._contents]
        self._starts: list[int] = np.concatenate([[0], np.cumsum(self.frame_counts, dtype=np.int64)]).tolist()
        self._handles: dict[int, dict[int, h5py.File]] = {}

    def __len__(self) -> int:
        return self._starts[-1]

    def locate(self, index: int) -> tuple[int, int]:
        """``(sequence, frame)`` of item ``index``."""
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"index {index} is outside the dataset of {n} frames")
        index %= n
        s = bisect.bisect_right(self._starts, index) - 1
        return s, index - self._starts[s]

    def _handle(self, s: int) -> h5py.File:
        per_process = self._handles.setdefault(os.getpid(), {})
        f = per_process.get(s)
        if f is None:
            f = per_process[s] = hdf5.open_h5(self.paths[s])
        return f

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s, t = self.locate(int(index))
        where = self.paths[s]
        try:
            item = read_frame(where, self._handle(s), self._contents[s], t, self.keys)
        except OSError as e:
            raise hdf5.damaged(where, e) from e
        if self.num_points is not None and "points" in item:
            item = self._subsample(item, int(index) % len(self))
        item["sequence"] = torch.tensor(s, dtype=torch.long)
        item["frame"] = torch.tensor(t, dtype=torch.long)
        return self.transform(item) if self.transform is not None else item

    def set_epoch(self, epoch: int) -> None:
        """Draw the ``num_points`` subsets of epoch ``epoch`` (call it in each process, e.g. before each epoch)."""
        self.epoch = int(epoch)

    def _subsample(self, item: dict[str, torch.Tensor], index: int) -> dict[str, torch.Tensor]:
        """``num_points`` of the frame's valid voxels, drawn from ``(seed, epoch, index)`` alone."""
        M = self.num_points
        valid = torch.nonzero(item["mask"]).squeeze(1)
        # one seed per (seed, epoch, index), the same in every process (no hash randomisation)
        g = torch.Generator().manual_seed(((self.seed * 1_000_003 + self.epoch) * 1_000_033 + index) % 2**63)
        n = valid.numel()
        if n >= M:
            pick = valid[torch.randperm(n, generator=g)[:M]]
        elif n:
            pick = valid[torch.randint(n, (M,), generator=g)]
        out = dict(item)
        for k in PAD_VALUES:
            if k in item:
                x = item[k]
                out[k] = x[pick] if n else torch.full((M, *x.shape[1:]), PAD_VALUES[k], dtype=x.dtype)
        out["mask"] = torch.full((M,), n > 0, dtype=torch.bool)
        return out

    def close(self) -> None:
        """Close the files this process opened."""
        for f in self._handles.pop(os.getpid(), {}).values():
            with contextlib.suppress(Exception):
                f.close()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_handles"] = {}
        return state


#: the ragged entries of an item (their first dim is N) and their padding values
PAD_VALUES = {"points": 0.0, "mask": False, "labels": -1}
#: the per-frame datasets an item can hold
FRAME_KEYS = ("points", "mask", "labels", "silhouettes", "pose", "keypoints")


def _check_keys(keys: Sequence[str] | None, num_points: int | None) -> tuple[str, ...] | None:
    if keys is None:
        return None
    if isinstance(keys, str):
        keys = (keys,)
    keys = tuple(keys)
    unknown = [k for k in keys if k not in FRAME_KEYS]
    if unknown or not keys:
        raise TorchhandError(f"keys: expected some of {list(FRAME_KEYS)}, got {list(keys)}")
    if ("points" in keys or "labels" in keys) and "mask" not in keys:
        keys = keys + ("mask",)  # the valid voxels come with them
    return keys


def collate_padded(batch: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack items of :class:`SequenceDataset`, padding ``points``, ``mask`` and ``labels`` to the largest N.

    Returns:
        A dict of batched tensors: ``points (B, N, 3)``, ``mask (B, N)`` (False for padding), ``labels
        (B, N)`` (-1 for padding), and every other key stacked along a new first dimension.

    Raises:
        ShapeError: if the items have different keys, or other entries differ in shape.
    """
    if not batch:
        raise ShapeError("collate_padded: expected a non-empty list of items")
    keys = list(batch[0].keys())
    for i, item in enumerate(batch):
        if set(item.keys()) != set(keys):
            raise ShapeError(f"collate_padded: item {i} has keys {sorted(item)}, item 0 has {sorted(keys)}")
    out: dict[str, torch.Tensor] = {}
    for k in keys:
        xs = [item[k] for item in batch]
        shapes = {tuple(x.shape[1:] if k in PAD_VALUES else x.shape) for x in xs}
        if len(shapes) > 1 or len({x.ndim for x in xs}) > 1:
            raise ShapeError(f"collate_padded: {k!r} has different shapes across items: {sorted(shapes)}")
        out[k] = pad_stack(xs, PAD_VALUES[k]) if k in PAD_VALUES else torch.stack(xs, 0)
    return out
