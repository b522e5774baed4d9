"""Sequence files (HDF5, one sequence per file): :class:`SequenceData` in memory, and its writer and readers.

Format:

- root attributes ``format = "torchhand.sequence"``, ``version = 1``; SI units, float32 unless stated.
- ``/cameras/K (C, 3, 3)``, ``/cameras/T_cam_world (C, 4, 4)``, ``/cameras/image_size (2,)`` int = (H, W).
- ``/silhouettes (T, C, H, W)`` uint8 in {0, 1}: optional when ``/points`` is present.
- ``/points (T, N, 3)`` voxel centres and ``/mask (T, N)`` bool, with attribute ``voxel_size`` on ``/points``:
  optional when ``/silhouettes`` is present.
- ``/labels (T, N)`` int8 segment index or -1 (optional); ground truth when known: ``/pose (T, 27)``,
  ``/keypoints (T, 21, 3)``; root attribute ``param_names`` (list of 27 strings) when ``/pose`` is present.
- chunked one frame per chunk, gzip compression.

Other root attributes (strings or numbers) are free metadata; torchhand's writers record the hand there
(``hand``, ``side``, and ``hand_shape`` JSON or ``hand_urdf`` text: :class:`torchhand.data.pipeline.HandSpec`) and
what the voxels are (``voxels``). The cameras are required and must make a rig (positive focal lengths, rigid
``T_cam_world``); a voxel-only sequence may have ``C = 0`` cameras.

The reader checks the file before returning anything and the writer checks the data before writing: a problem
raises :class:`~torchhand.errors.FileFormatError` whose message names the file and what is wrong (a missing
dataset, a wrong shape or dtype, silhouettes outside {0, 1}, a frame count that differs between datasets, a
wrong ``format`` or ``version``, NaN values, a file HDF5 cannot read). A path that does not exist raises
``FileNotFoundError``. Writes are atomic (:func:`torchhand.data.hdf5.write_file`): the file is written to
``.NAME.tmp-XXXXXXXX`` in the target's folder and moved onto the target when complete; on any error the
temporary file is removed and an existing target is left as it was.

Shapes: T frames, N voxels (padded), C cameras, H/W image, J = 21 keypoints, D = 27 pose parameters.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np
import torch

from torchhand.data import hdf5
from torchhand.errors import FileFormatError, TorchhandError
from torchhand.layout import NUM_KEYPOINTS, NUM_PARAMS, NUM_SEGMENTS
from torchhand.observe.cameras import Cameras

__all__ = [
    "SEQUENCE_FORMAT",
    "PER_FRAME",
    "SequenceData",
    "SequenceContents",
    "write_sequence",
    "read_sequence",
    "read_sequence_frame",
    "inspect_sequence",
    "read_frame",
    "check_rig",
    "foreign_objects",
]

SEQUENCE_FORMAT = "torchhand.sequence"

_RESERVED = ("format", "version", "param_names")
#: the per-frame datasets, in the order they are written
PER_FRAME = ("silhouettes", "points", "mask", "labels", "pose", "keypoints")
_STORED = {
    "silhouettes": (("T", "C", "H", "W"), np.uint8),
    "points": (("T", "N", 3), np.float32),
    "mask": (("T", "N"), np.bool_),
    "labels": (("T", "N"), np.int8),
    "pose": (("T", NUM_PARAMS), np.float32),
    "keypoints": (("T", NUM_KEYPOINTS, 3), np.float32),
}


@dataclass
class SequenceData:
    """One sequence in memory: torch tensors on the CPU (numpy arrays are accepted on write).

    Attributes:
        cameras_K: ``(C, 3, 3)`` float32 intrinsics.
        cameras_T_cam_world: ``(C, 4, 4)`` float32, maps world points into each camera frame.
        image_size: ``(2,)`` int64, ``(H, W)``.
        silhouettes: ``(T, C, H, W)`` uint8 in {0, 1}, or None.
        points: ``(T, N, 3)`` float32 voxel centres in metres, or None.
        mask: ``(T, N)`` bool, True for real voxels; required with ``points``.
        voxel_size: voxel edge in metres; required with ``points``.
        labels: ``(T, N)`` int64 segment index in ``[0, 15]`` or -1 (int8 on file), or None.
        pose: ``(T, 27)`` float32 ground-truth pose, or None.
        keypoints: ``(T, 21, 3)`` float32 ground-truth keypoints in metres, or None.
        param_names: the 27 pose parameter names; required with ``pose``.
        meta: extra root attributes (string, or number) such as ``{"hand": "right"}``.
    """

    cameras_K: torch.Tensor
    cameras_T_cam_world: torch.Tensor
    image_size: torch.Tensor
    silhouettes: torch.Tensor | None = None
    points: torch.Tensor | None = None
    mask: torch.Tensor | None = None
    voxel_size: float | None = None
    labels: torch.Tensor | None = None
    pose: torch.Tensor | None = None
    keypoints: torch.Tensor | None = None
    param_names: list[str] | None = None
    meta: dict[str, hdf5.Attr] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        """T, from the points or else the silhouettes (0 if neither is set)."""
        for x in (self.points, self.silhouettes):
            if x is not None:
                return int(x.shape[0])
        return 0

    @property
    def cameras(self) -> Cameras | None:
        """The rig as :class:`~torchhand.observe.cameras.Cameras` (checked), or None for ``C = 0`` cameras."""
        if self.cameras_K.shape[0] == 0:
            return None
        image_size = tuple(int(v) for v in torch.as_tensor(self.image_size).tolist())
        return Cameras(torch.as_tensor(self.cameras_K), torch.as_tensor(self.cameras_T_cam_world), image_size)


# ------------------------------------------------------------------------------------------------ write


def _normalize(where: str, seq: SequenceData) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Check a :class:`SequenceData` for writing; returns datasets by path and root attributes."""
    if not isinstance(seq, SequenceData):
        raise FileFormatError(f"{where}: expected a torchhand.data.SequenceData, got {type(seq).__name__}")
    sz: dict[str, int] = {}
    data: dict[str, np.ndarray] = {}
    data["cameras/K"] = hdf5.check_array(where, "cameras_K", seq.cameras_K, ("C", 3, 3), "float", sz)
    data["cameras/T_cam_world"] = hdf5.check_array(
        where, "cameras_T_cam_world", seq.cameras_T_cam_world, ("C", 4, 4), "float", sz
    )
    image_size = hdf5.check_array(where, "image_size", seq.image_size, (2,), "int", sz)
    if (image_size <= 0).any():
        raise FileFormatError(f"{where}: image_size: expected positive (H, W), got {image_size.tolist()}")
    data["cameras/image_size"] = image_size.astype(np.int64)
    sz["H"], sz["W"] = (int(v) for v in image_size)
    check_rig(where, data["cameras/K"], data["cameras/T_cam_world"], image_size)
    if seq.points is None and seq.silhouettes is None:
        raise FileFormatError(f"{where}: a sequence needs points or silhouettes, got neither")
    if seq.silhouettes is not None:
        sil = hdf5.check_array(where, "silhouettes", seq.silhouettes, ("T", "C", "H", "W"), "intbool", sz)
        if sil.size and (sil.min() < 0 or sil.max() > 1):
            raise FileFormatError(f"{where}: silhouettes: expected values in {{0, 1}}, got [{sil.min()}, {sil.max()}]")
        data["silhouettes"] = sil.astype(np.uint8)
    attrs: dict[str, Any] = {}
    if seq.points is not None:
        data["points"] = hdf5.check_array(where, "points", seq.points, ("T", "N", 3), "float", sz).astype(np.float32)
        if seq.mask is None:
            raise FileFormatError(f"{where}: mask is required with points")
        data["mask"] = hdf5.check_array(where, "mask", seq.mask, ("T", "N"), "bool", sz)
        vs = seq.voxel_size
        if vs is None:
            raise FileFormatError(f"{where}: voxel_size is required with points")
        if isinstance(vs, bool) or not isinstance(vs, int | float | np.floating) or not (0 < float(vs) < np.inf):
            raise FileFormatError(f"{where}: voxel_size: expected a positive number, got {vs!r}")
    else:
        for name in ("mask", "labels"):
            if getattr(seq, name) is not None:
                raise FileFormatError(f"{where}: {name} given without points")
    if seq.labels is not None:
        lab = hdf5.check_array(where, "labels", seq.labels, ("T", "N"), "int", sz)
        if lab.size and (lab.min() < -1 or lab.max() >= NUM_SEGMENTS):
            raise FileFormatError(
                f"{where}: labels: expected segment indices in [-1, {NUM_SEGMENTS - 1}], got [{lab.min()}, {lab.max()}]"
            )
        data["labels"] = lab.astype(np.int8)
    if seq.pose is not None:
        data["pose"] = hdf5.check_array(where, "pose", seq.pose, ("T", NUM_PARAMS), "float", sz).astype(np.float32)
        names = seq.param_names
        if names is None:
            raise FileFormatError(f"{where}: param_names is required with pose")
        names = list(names)
        if len(names) != NUM_PARAMS or not all(isinstance(n, str) for n in names):
            raise FileFormatError(f"{where}: param_names: expected a list of {NUM_PARAMS} strings, got {names!r}")
        attrs["param_names"] = names
    elif seq.param_names is not None:
        raise FileFormatError(f"{where}: param_names given without pose")
    if seq.keypoints is not None:
        data["keypoints"] = hdf5.check_array(
            where, "keypoints", seq.keypoints, ("T", NUM_KEYPOINTS, 3), "float", sz
        ).astype(np.float32)
    if sz["T"] < 1:
        raise FileFormatError(f"{where}: a sequence needs at least one frame, got T = 0")
    for k in ("cameras/K", "cameras/T_cam_world"):
        data[k] = data[k].astype(np.float32)
    attrs.update(hdf5.check_attrs(where, dict(seq.meta), _RESERVED))
    return data, attrs


def check_rig(where: str, K: Any, T_cam_world: Any, image_size: Any) -> None:
    """A file's cameras ``K (C, 3, 3)``, ``T_cam_world (C, 4, 4)`` and ``image_size (H, W)`` as a rig: positive
    focal lengths, rigid transforms (:class:`~torchhand.observe.cameras.Cameras`' checks); ``C = 0`` passes.

    Raises:
        FileFormatError: naming the file and the cameras that are wrong.
    """
    K, T = torch.as_tensor(np.asarray(K)), torch.as_tensor(np.asarray(T_cam_world))
    if K.shape[0] == 0:
        return
    try:
        Cameras(K, T, tuple(int(v) for v in np.asarray(image_size).tolist()))
    except TorchhandError as e:
        raise FileFormatError(f"{where}: /cameras: {e}") from None


def write_sequence(path: str | os.PathLike, seq: SequenceData) -> None:
    """Write ``seq`` to ``path`` (atomically; see the module docstring for the format).

    Floating-point arrays are stored as float32, labels as int8, silhouettes as uint8.

    Raises:
        FileFormatError: if ``seq`` does not make a valid sequence file (nothing is written then).
    """
    where = os.fspath(path)
    data, attrs = _normalize(where, seq)
    with hdf5.write_file(path) as f:
        f.attrs["format"] = SEQUENCE_FORMAT
        f.attrs["version"] = hdf5.FORMAT_VERSION
        for k, v in attrs.items():
            f.attrs[k] = v
        cams = f.create_group("cameras")
        for k in ("K", "T_cam_world", "image_size"):
            hdf5.create_dataset(cams, k, data[f"cameras/{k}"], per_frame=False)
        for k in PER_FRAME:
            if k in data:
                ds = hdf5.create_dataset(f, k, data[k], per_frame=True)
                if k == "points":
                    ds.attrs["voxel_size"] = float(seq.voxel_size)


# ------------------------------------------------------------------------------------------------- read


@dataclass
class SequenceContents:
    """What a sequence file holds, found (and checked) from its metadata alone.

    Attributes:
        num_frames: T. present: the per-frame datasets in the file, in :data:`PER_FRAME` order.
        voxel_size: of ``/points`` (None without points). param_names: with ``/pose``, else None.
        meta: the free root attributes.
    """

    num_frames: int
    present: tuple[str, ...]
    voxel_size: float | None
    param_names: list[str] | None
    meta: dict[str, Any]


def inspect_sequence(where: str, f: h5py.File) -> SequenceContents:
    """Check an open sequence file's header, datasets (dtypes, shapes) and attributes; reads no frame data."""
    hdf5.check_header(where, f, SEQUENCE_FORMAT)
    sz: dict[str, int] = {}
    hdf5.check_stored(where, hdf5.get_dataset(where, f, "cameras/K", True), ("C", 3, 3), np.float32, sz)
    hdf5.check_stored(where, hdf5.get_dataset(where, f, "cameras/T_cam_world", True), ("C", 4, 4), np.float32, sz)
    ims = hdf5.get_dataset(where, f, "cameras/image_size", True)
    hdf5.check_stored(where, ims, (2,), np.int64, sz)
    sz["H"], sz["W"] = (int(v) for v in ims[()])
    if sz["H"] <= 0 or sz["W"] <= 0:
        raise FileFormatError(f"{where}: /cameras/image_size: expected positive (H, W), got {ims[()].tolist()}")
    present = []
    has_points = "points" in f
    if not has_points and "silhouettes" not in f:
        raise FileFormatError(f"{where}: a sequence needs /points or /silhouettes, the file has neither")
    for name, (spec, dtype) in _STORED.items():
        ds = hdf5.get_dataset(where, f, name, required=(name == "mask" and has_points))
        if ds is None:
            continue
        if name in ("mask", "labels") and not has_points:
            raise FileFormatError(f"{where}: /{name} is present without /points")
        hdf5.check_stored(where, ds, spec, dtype, sz)
        present.append(name)
    if sz["T"] < 1:
        raise FileFormatError(f"{where}: the sequence has no frames (T = 0)")
    voxel_size = None
    if has_points:
        vs = hdf5.attr_value(f["points"].attrs.get("voxel_size"))
        if vs is None:
            raise FileFormatError(f"{where}: /points: attribute 'voxel_size' is missing")
        if isinstance(vs, bool) or not isinstance(vs, int | float) or not (0 < vs < np.inf):
            raise FileFormatError(f"{where}: /points: attribute 'voxel_size' must be a positive number, got {vs!r}")
        voxel_size = float(vs)
    param_names = None
    if "pose" in present:
        names = hdf5.attr_value(f.attrs.get("param_names"))
        if names is None:
            raise FileFormatError(f"{where}: root attribute 'param_names' is missing (required with /pose)")
        if not isinstance(names, list) or len(names) != NUM_PARAMS or not all(isinstance(n, str) for n in names):
            raise FileFormatError(
                f"{where}: root attribute 'param_names': expected {NUM_PARAMS} strings, got {names!r}"
            )
        param_names = names
    meta = {k: hdf5.attr_value(v) for k, v in f.attrs.items() if k not in _RESERVED}
    return SequenceContents(sz["T"], tuple(present), voxel_size, param_names, meta)


def _frame_selection(frames: Any, T: int) -> tuple[Any, np.ndarray | None]:
    """h5py selection for ``frames`` and, for arbitrary index lists, the reorder to apply after reading."""
    if frames is None:
        return slice(None), None
    if isinstance(frames, slice):
        start, stop, step = frames.indices(T)
        if step == 1:
            return slice(start, max(start, stop)), None
        frames = range(start, stop, step)
    if isinstance(frames, int | np.integer):
        frames = [int(frames)]
    idx = np.asarray(list(frames), dtype=np.int64).reshape(-1)
    if idx.size and ((idx < -T).any() or (idx >= T).any()):
        raise IndexError(f"frames: indices must lie in [{-T}, {T}), got {idx.min()}..{idx.max()}")
    idx = np.where(idx < 0, idx + T, idx)
    uniq, inverse = np.unique(idx, return_inverse=True)
    return uniq, inverse


def _read_selected(ds: h5py.Dataset, sel: Any, reorder: np.ndarray | None) -> np.ndarray:
    if isinstance(sel, np.ndarray):
        if sel.size == 0:
            return np.zeros((0, *ds.shape[1:]), dtype=ds.dtype)
        if sel.size == sel[-1] - sel[0] + 1:  # contiguous: a slice is much faster than a point list
            arr = ds[int(sel[0]) : int(sel[-1]) + 1]
        else:
            arr = ds[sel]
        return arr[reorder]
    return ds[sel]


def _to_torch(name: str, arr: np.ndarray) -> torch.Tensor:
    t = torch.from_numpy(np.ascontiguousarray(arr))
    if name in ("labels", "image_size"):
        t = t.long()
    return t


def read_sequence(path: str | os.PathLike, frames: Any = None) -> SequenceData:
    """Read a sequence file (all frames, or ``frames``: an int, a slice or a list of frame indices).

    Returns:
        A :class:`SequenceData` of CPU tensors with ``T`` = the number of selected frames.

    Raises:
        FileFormatError: naming the file and what is wrong with it.
        FileNotFoundError: if ``path`` does not exist.
        IndexError: for frame indices outside the sequence.
    """
    where = os.fspath(path)
    with hdf5.open_file(path) as f:
        contents = inspect_sequence(where, f)
        sel, reorder = _frame_selection(frames, contents.num_frames)
        out: dict[str, Any] = {}
        for k in ("K", "T_cam_world", "image_size"):
            arr = f["cameras"][k][()]
            hdf5.check_values(where, f"cameras/{k}", arr)
            out[k] = _to_torch(k, arr)
        check_rig(where, out["K"], out["T_cam_world"], out["image_size"])
        for name in contents.present:
            arr = _read_selected(f[name], sel, reorder)
            hdf5.check_values(where, name, arr)
            out[name] = _to_torch(name, arr)
    return SequenceData(
        cameras_K=out["K"],
        cameras_T_cam_world=out["T_cam_world"],
        image_size=out["image_size"],
        silhouettes=out.get("silhouettes"),
        points=out.get("points"),
        mask=out.get("mask"),
        voxel_size=contents.voxel_size,
        labels=out.get("labels"),
        pose=out.get("pose"),
        keypoints=out.get("keypoints"),
        param_names=contents.param_names,
        meta=contents.meta,
    )


def foreign_objects(path: str | os.PathLike) -> list[str]:
    """The groups and datasets of a sequence file that the format does not define (``"/extra"``, ...), which a
    rewrite through :class:`SequenceData` would not keep; ``[]`` for a file of this package's writer."""
    known = {"cameras", *PER_FRAME}
    with hdf5.open_file(path) as f:
        out = [f"/{k}" for k in f if k not in known]
        cams = f.get("cameras")
        if isinstance(cams, h5py.Group):
            out += [f"/cameras/{k}" for k in cams if k not in ("K", "T_cam_world", "image_size")]
    return out


def read_frame(
    where: str, f: h5py.File, contents: SequenceContents, t: int, names: Sequence[str] | None = None
) -> dict[str, torch.Tensor]:
    """Frame ``t`` of an open, inspected sequence file (see :func:`read_sequence_frame`): the per-frame datasets
    ``names`` (default: all present), which must be present. HDF5 failures raise ``OSError``, which the callers
    turn into :class:`FileFormatError`."""
    T = contents.num_frames
    if not -T <= t < T:
        raise IndexError(f"{where}: frame {t} is outside the sequence of {T} frames")
    t = t % T
    if names is None:
        names = contents.present
    missing = [n for n in names if n not in contents.present]
    if missing:
        raise FileFormatError(f"{where}: no /{', /'.join(missing)} (the file has {', '.join(contents.present)})")
    item: dict[str, torch.Tensor] = {}
    for name in names:
        arr = f[name][t]
        hdf5.check_values(where, name, arr)
        item[name] = _to_torch(name, arr)
    return item


def read_sequence_frame(path_or_handle: str | os.PathLike | h5py.File, t: int) -> dict[str, torch.Tensor]:
    """Read frame ``t`` of a sequence file, given by path or as an open ``h5py.File``.

    Returns:
        A dict with the datasets present in the file, for that frame: ``points (N, 3)``, ``mask (N,)``,
        ``labels (N,)`` long, ``silhouettes (C, H, W)`` uint8, ``pose (27,)``, ``keypoints (21, 3)``.

    Raises:
        FileFormatError: naming the file and what is wrong with it.
        IndexError: if ``t`` is outside the sequence.
    """
    if isinstance(path_or_handle, h5py.File):
        f = path_or_handle
        where = f.filename
        try:
            return read_frame(where, f, inspect_sequence(where, f), int(t))
        except OSError as e:
            raise hdf5.damaged(where, e) from e
    where = os.fspath(path_or_handle)
    with hdf5.open_file(path_or_handle) as f:
        return read_frame(where, f, inspect_sequence(where, f), int(t))
