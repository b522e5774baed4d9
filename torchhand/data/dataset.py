"""PyTorch ``Dataset`` s over sequence files (one item per frame) and label shards (one item per sample), and the
collate function for their ragged voxel sets."""

from __future__ import annotations

import bisect
import contextlib
import glob
import json
import os
from collections.abc import Sequence
from typing import Any

import h5py
import numpy as np
import torch

from torchhand.data import hdf5
from torchhand.data.labels import LABEL_KEYS, LabelShardInfo, inspect_label_shard, read_label_sample
from torchhand.data.sequence import SequenceContents, inspect_sequence, read_frame
from torchhand.errors import FileFormatError, ShapeError, TorchhandError
from torchhand.observe.voxels import pad_stack

__all__ = ["SequenceDataset", "LabelDataset", "collate_padded", "subsample_voxels"]


class _FileDataset(torch.utils.data.Dataset):
    """What both datasets share: items spread over files, file handles opened lazily per process (never
    pickled), and the ``num_points`` voxel subsets drawn from ``(seed, epoch, index)``."""

    def _init_files(self, paths: list[str], counts: list[int], num_points: int | None, seed: int) -> None:
        if num_points is not None and (isinstance(num_points, bool) or int(num_points) != num_points or num_points < 1):
            raise TorchhandError(f"num_points: expected a positive int or None, got {num_points!r}")
        self.paths = paths
        self.num_points = None if num_points is None else int(num_points)
        self.seed = int(seed)
        self.epoch = 0
        self._starts: list[int] = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).tolist()
        self._handles: dict[int, dict[int, h5py.File]] = {}

    def __len__(self) -> int:
        return self._starts[-1]

    def locate(self, index: int) -> tuple[int, int]:
        """``(file, item within the file)`` of item ``index``."""
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"index {index} is outside the dataset of {n} items")
        index %= n
        s = bisect.bisect_right(self._starts, index) - 1
        return s, index - self._starts[s]

    def _handle(self, s: int) -> h5py.File:
        per_process = self._handles.setdefault(os.getpid(), {})
        f = per_process.get(s)
        if f is None:
            f = per_process[s] = hdf5.open_h5(self.paths[s])
        return f

    def set_epoch(self, epoch: int) -> None:
        """Draw the ``num_points`` subsets of epoch ``epoch`` (call it in each process, e.g. before each epoch)."""
        self.epoch = int(epoch)

    def _subsample(self, item: dict[str, torch.Tensor], index: int) -> dict[str, torch.Tensor]:
        if self.num_points is None or "points" not in item:
            return item
        return subsample_voxels(item, self.num_points, (self.seed, self.epoch, index % len(self)))

    def close(self) -> None:
        """Close the files this process opened."""
        for f in self._handles.pop(os.getpid(), {}).values():
            with contextlib.suppress(Exception):
                f.close()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_handles"] = {}
        return state


def subsample_voxels(item: dict[str, torch.Tensor], num_points: int, key: tuple[int, ...]) -> dict[str, torch.Tensor]:
    """``num_points`` of an item's valid voxels (``points``, ``labels``; ``mask`` becomes all True, or all False
    for an item without voxels), drawn without replacement when there are enough, with replacement otherwise.

    The draw depends only on ``key`` (e.g. ``(seed, epoch, index)``): the same in every process and run.
    """
    M = num_points
    valid = torch.nonzero(item["mask"]).squeeze(1)
    seed = 0
    for k in key:  # a fixed mix of the key's integers (Python's hash of a tuple is not the same in every run)
        seed = (seed * 1_000_003 + int(k)) % 2**63
    g = torch.Generator().manual_seed(seed)
    n = valid.numel()
    if n >= M:
        pick = valid[torch.randperm(n, generator=g)[:M]]
    elif n:
        pick = valid[torch.randint(n, (M,), generator=g)]
    out = dict(item)
    for k in ("points", "labels"):
        if k in item:
            x = item[k]
            out[k] = x[pick] if n else torch.full((M, *x.shape[1:]), PAD_VALUES[k], dtype=x.dtype)
    out["mask"] = torch.full((M,), n > 0, dtype=torch.bool)
    return out


class SequenceDataset(_FileDataset):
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
        self.transform = transform
        self._contents: list[SequenceContents] = []
        for p in paths:
            with hdf5.open_file(p) as f:
                self._contents.append(inspect_sequence(p, f))
        self.keys = _check_keys(keys)
        if self.keys is not None:
            for p, c in zip(paths, self._contents):
                missing = [k for k in self.keys if k not in c.present]
                if missing:
                    raise FileFormatError(f"{p}: no /{', /'.join(missing)} for keys {list(self.keys)}")
        self.frame_counts: list[int] = [c.num_frames for c in self._contents]
        self._init_files(paths, self.frame_counts, num_points, seed)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s, t = self.locate(int(index))
        where = self.paths[s]
        try:
            item = read_frame(where, self._handle(s), self._contents[s], t, self.keys)
        except OSError as e:
            raise hdf5.damaged(where, e) from e
        item = self._subsample(item, int(index))
        item["sequence"] = torch.tensor(s, dtype=torch.long)
        item["frame"] = torch.tensor(t, dtype=torch.long)
        return self.transform(item) if self.transform is not None else item


class LabelDataset(_FileDataset):
    """The samples of a folder of label shards (:mod:`torchhand.data.labels`), map-style, in global sample order.

    The constructor reads each shard's metadata (checked, then closed); shards are opened lazily in each process,
    so the dataset works with ``DataLoader(num_workers > 0)`` under fork and spawn.

    Args:
        root: a folder of shards (``*.h5``; with a ``manifest.json`` listing ``shards``, only those), one shard,
            or a list of shards.
        keys: the labels to read (of :data:`~torchhand.data.labels.LABEL_KEYS`; ``mask`` comes with
            ``points``); default all the shards have. Only these are read.
        num_points: with ``M``, ``points``/``labels``/``mask`` are a random subset of ``M`` valid voxels as in
            :class:`SequenceDataset` (drawn from ``(seed, epoch, index)``), so the default collate works for them;
            without it (or for the variable-size hull) use :func:`collate_padded`.
        seed: of those draws. transform: optional callable applied to each item.

    Items are dicts of CPU tensors with the labels asked for and ``index``, the global sample index (0-d long).

    Raises:
        FileFormatError: a shard that is not a readable label shard, lacks a key asked for, or whose samples
        overlap another shard's.
    """

    def __init__(
        self,
        root: str | os.PathLike | Sequence[str | os.PathLike],
        keys: Sequence[str] | None = None,
        num_points: int | None = None,
        seed: int = 0,
        transform: Any = None,
    ):
        paths = _label_paths(root)
        self.keys = _check_keys(keys, tuple(LABEL_KEYS))
        self.transform = transform
        infos = []
        for path in paths:
            with hdf5.open_file(path) as f:
                info = inspect_label_shard(path, f)
            if self.keys is not None:
                missing = [k for k in self.keys if k not in info.keys]
                if missing:
                    raise FileFormatError(f"{path}: no /{', /'.join(missing)} for keys {list(self.keys)}")
            infos.append(info)
        order = sorted(range(len(paths)), key=lambda i: infos[i].first_sample)
        paths, infos = [paths[i] for i in order], [infos[i] for i in order]
        for a, b, pa, pb in zip(infos, infos[1:], paths, paths[1:]):
            if a.first_sample + a.num_samples > b.first_sample:
                raise FileFormatError(f"{pb}: its samples overlap those of {pa}")
        self._infos: list[LabelShardInfo] = infos
        self._init_files(paths, [i.num_samples for i in infos], num_points, seed)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s, i = self.locate(int(index))
        where = self.paths[s]
        try:
            item = read_label_sample(where, self._handle(s), self._infos[s], i, self.keys)
        except OSError as e:
            raise hdf5.damaged(where, e) from e
        item = self._subsample(item, int(index))
        item["index"] = torch.tensor(self._infos[s].first_sample + i, dtype=torch.long)
        return self.transform(item) if self.transform is not None else item


def _label_paths(root: str | os.PathLike | Sequence[str | os.PathLike]) -> list[str]:
    if not isinstance(root, str | os.PathLike):
        return [os.fspath(p) for p in root]
    root = os.fspath(root)
    if not os.path.isdir(root):
        return [root]
    manifest = os.path.join(root, "manifest.json")
    if os.path.exists(manifest):
        try:
            with open(manifest) as f:
                shards = json.load(f)["shards"]
            return [os.path.join(root, s["file"] if isinstance(s, dict) else s) for s in shards]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise FileFormatError(f"{manifest}: not a readable manifest with a 'shards' list ({e})") from e
    paths = sorted(glob.glob(os.path.join(root, "*.h5")))
    if not paths:
        raise FileFormatError(f"{root}: no label shards (*.h5) in the folder")
    return paths


#: the ragged entries of an item (their first dim is N, or M for the hull) and their padding values
PAD_VALUES = {"points": 0.0, "mask": False, "labels": -1, "hull_points": 0.0, "hull_mask": False}
#: the per-frame datasets an item can hold
FRAME_KEYS = ("points", "mask", "labels", "silhouettes", "pose", "keypoints")


def _check_keys(keys: Sequence[str] | None, allowed: Sequence[str] = FRAME_KEYS) -> tuple[str, ...] | None:
    if keys is None:
        return None
    if isinstance(keys, str):
        keys = (keys,)
    keys = tuple(keys)
    unknown = [k for k in keys if k not in allowed]
    if unknown or not keys:
        raise TorchhandError(f"keys: expected some of {list(allowed)}, got {list(keys)}")
    if ("points" in keys or "labels" in keys) and "mask" not in keys:
        keys = keys + ("mask",)  # the valid voxels come with them
    if "hull_points" in keys and "hull_mask" not in keys:
        keys = keys + ("hull_mask",)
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
