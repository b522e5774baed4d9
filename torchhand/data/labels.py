"""Label shards: HDF5 files of S synthetic training samples, one per-sample dataset per label.

Shard format (``format = "torchhand.labels"``, ``version = 1``; SI units): root attributes ``first_sample`` (the
global index of the shard's sample 0) and ``num_samples``, plus free string or number attributes (the generator's
settings, its seed). Every dataset has the samples first, ``(S, ...)``, one sample per chunk, gzip-compressed.
The datasets a shard may hold are those of :data:`LABEL_KEYS` (any subset; ``mask`` with ``points``,
``hull_mask`` with ``hull_points``). Boolean datasets are stored bit-packed along their last axis
(``numpy.packbits``, uint8, with the unpacked length in the dataset's attribute ``bits``): a 64^3 occupancy grid
takes 32 kB before compression instead of 262 kB. Voxel centres that are exact float32 multiples of the shard's
(single) voxel size, as noise-free voxels of a fixed grid are, are stored as the int16 differences of those
multiples along the voxel list (attribute ``lattice``, the step) and read back bit for bit; any other points as
float32.

Writes go through :func:`torchhand.atomic.atomic_path` (a shard is either complete or absent); reads check the
format, the version, every dataset's shape against :data:`LABEL_KEYS` and the values (finite floats, labels
in -1..15), and raise :class:`~torchhand.errors.FileFormatError` naming the file.

Shapes: S samples, N voxels (padded), M hull voxels (padded), G grid cells per side, C cameras, H/W image,
V shape-vector entries.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np
import torch

from torchhand.data import hdf5
from torchhand.errors import FileFormatError, check_shape
from torchhand.layout import NUM_KEYPOINTS, NUM_PARAMS

__all__ = [
    "LABEL_FORMAT",
    "LABEL_KEYS",
    "LabelShardInfo",
    "write_label_shard",
    "read_label_shard",
    "inspect_label_shard",
    "read_label_sample",
    "file_sha256",
]

LABEL_FORMAT = "torchhand.labels"

#: every label a shard may hold: its per-sample shape (letters bind within a shard) and its kind
LABEL_KEYS: dict[str, tuple[tuple, str]] = {
    "points": (("N", 3), "float"),  # filled-solid voxel centres (padded), world frame
    "mask": (("N",), "bool"),  # valid voxels
    "labels": (("N",), "int"),  # segment index 0-15 of each voxel, -1 for padding and clutter
    "grid": (("G", "G", "G"), "bool"),  # occupancy in a hand-centred cube, x-major
    "grid_origin": ((3,), "float"),  # centre of grid cell (0, 0, 0)
    "voxel_size": ((), "float"),  # edge of a voxel and of a grid cell
    "pose": ((NUM_PARAMS,), "float"),
    "shape": (("V",), "float"),  # HandShape.to_vector()
    "side": ((), "int"),  # 0 right, 1 left
    "keypoints": ((NUM_KEYPOINTS, 3), "float"),
    "K": (("C", 3, 3), "float"),  # camera intrinsics
    "T_cam_world": (("C", 4, 4), "float"),  # world -> camera
    "silhouettes": (("C", "H", "W"), "bool"),
    "keypoints_2d": (("C", NUM_KEYPOINTS, 2), "float"),  # pixels (u along the width)
    "in_image": (("C", NUM_KEYPOINTS), "bool"),  # keypoint in front of the camera and inside its image
    "hull_points": (("M", 3), "float"),  # visual-hull voxel centres (padded)
    "hull_mask": (("M",), "bool"),
    "hull_grid": (("G", "G", "G"), "bool"),
}
_RESERVED = ("format", "version", "first_sample", "num_samples")
#: point labels stored as int16 multiples of the shard's voxel size when that loses nothing (noise-free voxels)
LATTICE_KEYS = ("points", "hull_points")
_NEEDS = {
    "points": "mask",
    "mask": "points",
    "labels": "points",
    "hull_points": "hull_mask",
    "hull_mask": "hull_points",
}


@dataclass
class LabelShardInfo:
    """What a shard holds, read from its metadata: ``num_samples``, ``first_sample``, the label ``keys`` present,
    the bit lengths of the packed ones and the free attributes."""

    num_samples: int
    first_sample: int
    keys: tuple[str, ...]
    bits: dict[str, int] = field(default_factory=dict)
    lattice: dict[str, float] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (hex), for manifests."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _check_samples(where: str, samples: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], int]:
    if not isinstance(samples, Mapping) or not samples:
        raise FileFormatError(f"{where}: expected a non-empty dict of labels, got {type(samples).__name__}")
    unknown = [k for k in samples if k not in LABEL_KEYS]
    if unknown:
        raise FileFormatError(f"{where}: unknown labels {unknown}; a shard holds some of {list(LABEL_KEYS)}")
    for k, other in _NEEDS.items():
        if k in samples and other not in samples:
            raise FileFormatError(f"{where}: {k} needs {other}")
    sizes: dict[str, int] = {}
    data = {}
    for k, x in samples.items():
        spec, kind = LABEL_KEYS[k]
        arr = hdf5.check_array(where, k, x, ("S", *spec), kind, sizes)
        if k == "labels" and arr.size and (arr.min() < -1 or arr.max() > 15):
            raise FileFormatError(
                f"{where}: labels: expected segment indices in [-1, 15], got [{arr.min()}, {arr.max()}]"
            )
        if k == "side" and arr.size and not np.isin(arr, (0, 1)).all():
            raise FileFormatError(f"{where}: side: expected 0 (right) or 1 (left), got {np.unique(arr).tolist()}")
        data[k] = arr
    return data, sizes["S"]


def _lattice_step(arr: np.ndarray, step: float) -> np.ndarray | None:
    """``arr`` as int16 multiples of ``step`` when float32 ``index * step`` gives back every value bit for bit
    (voxel centres of a fixed grid, without noise), else None."""
    f32 = arr.astype(np.float32)
    idx = np.rint(f32.astype(np.float64) / step)
    if not (np.abs(idx) <= np.iinfo(np.int16).max).all():
        return None
    idx = idx.astype(np.int16)
    back = (torch.from_numpy(idx).to(torch.float32) * step).numpy()
    return idx if np.array_equal(back, f32) else None


def write_label_shard(
    path: str | os.PathLike, samples: Mapping[str, Any], first_sample: int = 0, attrs: dict | None = None
) -> None:
    """Write a shard of ``S`` samples atomically: ``samples`` maps label names (:data:`LABEL_KEYS`) to arrays or
    tensors ``(S, ...)``; floats are stored as float32, integers as int8 (``labels``, ``side``), booleans
    bit-packed. ``first_sample`` is the global index of sample 0; ``attrs`` free string or number attributes.

    Raises:
        FileFormatError: unknown labels, shapes that disagree, NaN, labels outside -1..15 (nothing is written).
    """
    where = os.fspath(path)
    data, S = _check_samples(where, samples)
    vs = data.get("voxel_size")
    lattice = float(vs.flat[0]) if vs is not None and vs.size and np.all(vs == vs.flat[0]) and vs.flat[0] > 0 else None
    if isinstance(first_sample, bool) or int(first_sample) != first_sample or first_sample < 0:
        raise FileFormatError(f"{where}: first_sample: expected an int >= 0, got {first_sample!r}")
    extra = hdf5.check_attrs(where, dict(attrs or {}), _RESERVED)
    with hdf5.write_file(path) as f:
        f.attrs["format"] = LABEL_FORMAT
        f.attrs["version"] = hdf5.FORMAT_VERSION
        f.attrs["first_sample"] = int(first_sample)
        f.attrs["num_samples"] = S
        for k, v in extra.items():
            f.attrs[k] = v
        for k, arr in data.items():
            kind = LABEL_KEYS[k][1]
            if kind == "bool" and arr.ndim > 1:
                ds = hdf5.create_dataset(f, k, np.packbits(arr, axis=-1), per_frame=True)
                ds.attrs["bits"] = int(arr.shape[-1])
            elif kind == "bool":
                hdf5.create_dataset(f, k, arr, per_frame=True)
            elif kind == "int":
                hdf5.create_dataset(f, k, arr.astype(np.int8), per_frame=True)
            elif k in LATTICE_KEYS and lattice is not None and (step := _lattice_step(arr, lattice)) is not None:
                # differences along the voxel list: mostly (0, 0, 1) in grid order, so they compress far better
                delta = np.diff(step.astype(np.int32), axis=1, prepend=0)
                if np.abs(delta).max(initial=0) <= np.iinfo(np.int16).max:
                    ds = hdf5.create_dataset(f, k, delta.astype(np.int16), per_frame=True)
                    ds.attrs["lattice"] = float(lattice)
                else:
                    hdf5.create_dataset(f, k, arr.astype(np.float32), per_frame=True)
            else:
                hdf5.create_dataset(f, k, arr.astype(np.float32), per_frame=True)


def inspect_label_shard(where: str, f: h5py.File) -> LabelShardInfo:
    """Check an open shard's header and datasets from their metadata; returns what it holds."""
    hdf5.check_header(where, f, LABEL_FORMAT)
    S = hdf5.attr_value(f.attrs.get("num_samples"))
    first = hdf5.attr_value(f.attrs.get("first_sample"))
    for name, v in (("num_samples", S), ("first_sample", first)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise FileFormatError(f"{where}: root attribute {name!r}: expected an int >= 0, got {v!r}")
    keys, bits, lattice = [], {}, {}
    sizes: dict[str, int] = {"S": S}
    for k in f:
        if k not in LABEL_KEYS:
            raise FileFormatError(f"{where}: /{k} is not a label of the format (expected some of {list(LABEL_KEYS)})")
        ds = hdf5.get_dataset(where, f, k, required=True)
        spec, kind = LABEL_KEYS[k]
        shape = tuple(ds.shape)
        if kind == "bool" and len(spec) >= 1 and "bits" in ds.attrs:
            n = int(ds.attrs["bits"])
            if ds.dtype != np.uint8 or shape[-1] != (n + 7) // 8:
                raise FileFormatError(f"{where}: /{k}: packed bits do not match its 'bits' attribute {n}")
            bits[k] = n
            shape = (*shape[:-1], n)
        if k in LATTICE_KEYS and "lattice" in ds.attrs:
            step = float(ds.attrs["lattice"])
            if ds.dtype != np.int16 or not step > 0:
                raise FileFormatError(f"{where}: /{k}: lattice storage needs int16 indices and a step > 0")
            lattice[k] = step
        want = {"float": "f", "int": "i", "bool": "b"}[kind]
        if k not in bits and k not in lattice and ds.dtype.kind != want:
            raise FileFormatError(f"{where}: /{k}: expected {kind} values, got dtype {ds.dtype}")
        check_shape(shape, ("S", *spec), f"{where}: /{k}", error=FileFormatError, sizes=sizes)
        keys.append(k)
    for k, other in _NEEDS.items():
        if k in keys and other not in keys:
            raise FileFormatError(f"{where}: /{k} needs /{other}")
    attrs = {k: hdf5.attr_value(v) for k, v in f.attrs.items() if k not in _RESERVED}
    return LabelShardInfo(S, first, tuple(keys), bits, lattice, attrs)


def _read(where: str, f: h5py.File, info: LabelShardInfo, key: str, sel: Any) -> torch.Tensor:
    arr = f[key][sel]
    if key in info.bits:
        arr = np.unpackbits(arr, axis=-1, count=info.bits[key]).astype(bool)
    if key in info.lattice:  # differences of int16 grid indices: the float32 values written, bit for bit
        idx = np.cumsum(arr.astype(np.int32), axis=-2)
        return torch.from_numpy(np.ascontiguousarray(idx)).to(torch.float32) * info.lattice[key]
    if arr.dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
        raise FileFormatError(f"{where}: /{key}: expected finite values, got NaN or inf")
    if key == "labels" and arr.size and (arr.min() < -1 or arr.max() > 15):
        raise FileFormatError(f"{where}: /labels: expected segment indices in [-1, 15], got [{arr.min()}, {arr.max()}]")
    t = torch.from_numpy(np.ascontiguousarray(arr))
    return t.long() if arr.dtype.kind == "i" else t


def _check_keys(where: str, info: LabelShardInfo, keys: Sequence[str] | None) -> tuple[str, ...]:
    if keys is None:
        return info.keys
    missing = [k for k in keys if k not in info.keys]
    if missing:
        raise FileFormatError(f"{where}: no /{', /'.join(missing)} (the shard holds {', '.join(info.keys)})")
    return tuple(keys)


def read_label_sample(
    where: str, f: h5py.File, info: LabelShardInfo, i: int, keys: Sequence[str] | None = None
) -> dict[str, torch.Tensor]:
    """Sample ``i`` (local index) of an open, inspected shard: the labels ``keys`` (default all), unpacked."""
    if not 0 <= i < info.num_samples:
        raise IndexError(f"{where}: sample {i} is outside the shard of {info.num_samples}")
    return {k: _read(where, f, info, k, i) for k in _check_keys(where, info, keys)}


def read_label_shard(path: str | os.PathLike, keys: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
    """All samples of a shard: ``{label: (S, ...)}`` CPU tensors (bit-packed labels unpacked to bool, ``labels``
    and ``side`` as int64), plus ``"index" (S,)``, the global sample indices."""
    where = os.fspath(path)
    with hdf5.open_file(path) as f:
        info = inspect_label_shard(where, f)
        out = {k: _read(where, f, info, k, slice(None)) for k in _check_keys(where, info, keys)}
    out["index"] = torch.arange(info.first_sample, info.first_sample + info.num_samples)
    return out
