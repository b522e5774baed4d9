"""Sequence and result files (HDF5), and a frame-level ``Dataset`` over sequence files.

Sequence file format (one sequence per file):

- root attributes ``format = "torchhand.sequence"``, ``version = 1``; SI units, float32 unless stated.
- ``/cameras/K (C, 3, 3)``, ``/cameras/T_cam_world (C, 4, 4)``, ``/cameras/image_size (2,)`` int = (H, W).
- ``/silhouettes (T, C, H, W)`` uint8 in {0, 1}: optional when ``/points`` is present.
- ``/points (T, N, 3)`` voxel centres and ``/mask (T, N)`` bool, with attribute ``voxel_size`` on ``/points``:
  optional when ``/silhouettes`` is present.
- ``/labels (T, N)`` int8 segment index or -1 (optional); ground truth when known: ``/pose (T, 27)``,
  ``/keypoints (T, 21, 3)``; root attribute ``param_names`` (list of 27 strings) when ``/pose`` is present.
- chunked one frame per chunk, gzip compression.

Other root attributes (strings or numbers, for example the hand's name) are free metadata. The cameras are
required; a voxel-only sequence may have ``C = 0`` cameras.

Result file format: root attributes ``format = "torchhand.result"``, ``version = 1``, ``method`` and
``hand`` (strings) plus any extra string or number attributes; datasets ``/pose (T, 27)``,
``/keypoints (T, 21, 3)``, ``/loglik (T,)`` (float32), ``/iterations (T,)`` int32, ``/converged (T,)`` bool,
chunked and compressed like a sequence.

Every reader checks the file before returning anything and every writer checks the data before writing: a
problem raises :class:`~torchhand.errors.FileFormatError` whose message names the file and what is wrong (a
missing dataset, a wrong shape or dtype, silhouettes outside {0, 1}, a frame count that differs between
datasets, a wrong ``format`` or ``version``, NaN values, a file HDF5 cannot read). A path that does not exist
raises ``FileNotFoundError``. Writes are atomic: the file is written to ``.NAME.tmp-XXXXXXXX`` in the target's
folder, flushed, closed and moved onto the target with ``os.replace``; on any error the temporary file is
removed and an existing target is left as it was.

Shapes: T frames, N voxels (padded), C cameras, H/W image, J = 21 keypoints, D = 27 pose parameters.
"""

from __future__ import annotations

import bisect
import contextlib
import glob
import os
import secrets
from collections.abc import Iterator
from collections.abc import Sequence as _SequenceABC
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np
import torch

from torchhand.errors import FileFormatError, ShapeError

__all__ = [
    "SEQUENCE_FORMAT",
    "RESULT_FORMAT",
    "FORMAT_VERSION",
    "Sequence",
    "write_sequence",
    "read_sequence",
    "read_sequence_frame",
    "write_result",
    "read_result",
    "SequenceDataset",
    "collate_padded",
]

SEQUENCE_FORMAT = "torchhand.sequence"
RESULT_FORMAT = "torchhand.result"
FORMAT_VERSION = 1
NUM_POSE = 27
NUM_KEYPOINTS = 21

_SEQUENCE_RESERVED = ("format", "version", "param_names")
_RESULT_RESERVED = ("format", "version")
_PER_FRAME = ("silhouettes", "points", "mask", "labels", "pose", "keypoints")

Attr = str | int | float | bool


@dataclass
class Sequence:
    """One sequence in memory: torch tensors on the CPU (numpy arrays are accepted on write).

    Attributes:
        cameras_K: ``(C, 3, 3)`` float32 intrinsics.
        cameras_T_cam_world: ``(C, 4, 4)`` float32, maps world points into each camera frame.
        image_size: ``(2,)`` int64, ``(H, W)``.
        silhouettes: ``(T, C, H, W)`` uint8 in {0, 1}, or None.
        points: ``(T, N, 3)`` float32 voxel centres in metres, or None.
        mask: ``(T, N)`` bool, True for real voxels; required with ``points``.
        voxel_size: voxel edge in metres; required with ``points``.
        labels: ``(T, N)`` int64 segment index or -1 (int8 on file, so in ``[-1, 127]``), or None.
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
    meta: dict[str, Attr] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        """T, from the points or else the silhouettes (0 if neither is set)."""
        for x in (self.points, self.silhouettes):
            if x is not None:
                return int(x.shape[0])
        return 0


# --------------------------------------------------------------------------------------------- helpers


def _as_numpy(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _kind_ok(arr: np.ndarray, kind: str) -> bool:
    """kind: 'float', 'int' (integers, not bool), 'bool', 'intbool' (integers or bool)."""
    k = arr.dtype.kind
    return {
        "float": k == "f",
        "int": k in "iu",
        "bool": k == "b",
        "intbool": k in "iub",
    }[kind]


def _check_array(where: str, name: str, x: Any, shape: tuple, kind: str, sizes: dict[str, int]) -> np.ndarray:
    """Check ``x`` against ``shape`` (ints or letters bound in ``sizes``) and a dtype kind; returns numpy."""
    arr = _as_numpy(x)
    if not _kind_ok(arr, kind):
        want = {"float": "floating-point", "int": "integer", "bool": "bool", "intbool": "integer or bool"}
        raise FileFormatError(f"{where}: {name}: expected {want[kind]} values, got dtype {arr.dtype}")
    _check_dims(where, name, arr.shape, shape, sizes)
    if kind == "float" and arr.size and not np.isfinite(arr).all():
        n_nan, n_inf = int(np.isnan(arr).sum()), int(np.isinf(arr).sum())
        raise FileFormatError(f"{where}: {name}: expected finite values, got {n_nan} NaN and {n_inf} inf")
    return arr


def _check_dims(where: str, name: str, got: tuple, shape: tuple, sizes: dict[str, int]) -> None:
    spec = " ".join(str(s) for s in shape)
    bad = len(got) != len(shape)
    if not bad:
        for s, g in zip(shape, got):
            if isinstance(s, int):
                bad = bad or s != g
            elif s in sizes:
                bad = bad or sizes[s] != g
            else:
                sizes[s] = g
    if bad:
        detail = ""
        if len(got) == len(shape):
            for s, g in zip(shape, got):
                if isinstance(s, str) and s in sizes and sizes[s] != g:
                    detail = f" ({s} = {sizes[s]} elsewhere)"
                    break
        raise FileFormatError(f"{where}: {name}: expected shape ({spec}), got {tuple(got)}{detail}")


def _check_attrs(where: str, attrs: dict[str, Any], reserved: tuple[str, ...]) -> dict[str, Attr]:
    out: dict[str, Attr] = {}
    for k, v in attrs.items():
        if not isinstance(k, str) or not k:
            raise FileFormatError(f"{where}: attribute names must be non-empty strings, got {k!r}")
        if k in reserved:
            raise FileFormatError(f"{where}: attribute {k!r} is reserved by the file format")
        if isinstance(v, np.generic):
            v = v.item()
        if not isinstance(v, str | int | float | bool):
            raise FileFormatError(f"{where}: attribute {k!r}: expected a string or a number, got {type(v).__name__}")
        out[k] = v
    return out


def _attr_value(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return [_attr_value(x) for x in v.tolist()] if v.dtype.kind in "OS" else v.tolist()
    return v


def _create_dataset(group: h5py.Group, name: str, data: np.ndarray, per_frame: bool) -> h5py.Dataset:
    """Write one dataset: one frame per chunk, gzip, when it is per-frame and non-empty."""
    if per_frame and data.ndim >= 1 and all(s > 0 for s in data.shape):
        return group.create_dataset(
            name, data=data, chunks=(1, *data.shape[1:]), compression="gzip", compression_opts=4, shuffle=True
        )
    return group.create_dataset(name, data=data)


@contextlib.contextmanager
def _atomic_h5(path: str | os.PathLike) -> Iterator[h5py.File]:
    """Yield an ``h5py.File`` on a temporary file next to ``path``; move it onto ``path`` on success."""
    target = os.path.abspath(os.fspath(path))
    folder, name = os.path.split(target)
    while True:
        tmp = os.path.join(folder, f".{name}.tmp-{secrets.token_hex(4)}")
        try:
            fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
            break
        except FileExistsError:
            continue
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            yield f
            f.flush()
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


@contextlib.contextmanager
def _open_read(path: str | os.PathLike) -> Iterator[h5py.File]:
    """Open for reading; HDF5 failures (corrupt, truncated, not HDF5) become :class:`FileFormatError`."""
    where = os.fspath(path)
    if not os.path.exists(where):
        raise FileNotFoundError(f"{where}: no such file")
    try:
        f = h5py.File(where, "r")
    except OSError as e:
        raise FileFormatError(f"{where}: cannot be read as an HDF5 file ({e})") from e
    try:
        yield f
    except OSError as e:
        raise FileFormatError(f"{where}: cannot be read, the file is damaged or truncated ({e})") from e
    finally:
        f.close()


def _check_header(where: str, f: h5py.File, fmt: str) -> None:
    got = _attr_value(f.attrs.get("format"))
    if got is None:
        raise FileFormatError(f"{where}: root attribute 'format' is missing (expected {fmt!r})")
    if got != fmt:
        raise FileFormatError(f"{where}: root attribute 'format' is {got!r}, expected {fmt!r}")
    version = _attr_value(f.attrs.get("version"))
    if version is None:
        raise FileFormatError(f"{where}: root attribute 'version' is missing (expected {FORMAT_VERSION})")
    if isinstance(version, bool) or not isinstance(version, int) or version != FORMAT_VERSION:
        raise FileFormatError(f"{where}: unsupported version {version!r}, this reader knows {FORMAT_VERSION}")


def _dataset(where: str, f: h5py.File, name: str, required: bool) -> h5py.Dataset | None:
    obj = f.get(name)
    if obj is None:
        if required:
            raise FileFormatError(f"{where}: required dataset /{name} is missing")
        return None
    if not isinstance(obj, h5py.Dataset):
        raise FileFormatError(f"{where}: /{name} is a {type(obj).__name__}, expected a dataset")
    return obj


def _check_stored(where: str, ds: h5py.Dataset, shape: tuple, dtype: np.dtype | str, sizes: dict[str, int]) -> None:
    want = np.dtype(dtype)
    ok = ds.dtype == want if want.kind != "i" or want.itemsize != 8 else ds.dtype.kind in "iu"
    if not ok:
        raise FileFormatError(f"{where}: /{ds.name.lstrip('/')}: expected dtype {want}, got {ds.dtype}")
    _check_dims(where, "/" + ds.name.lstrip("/"), ds.shape, shape, sizes)


def _check_values(where: str, name: str, arr: np.ndarray) -> None:
    if name in ("silhouettes",) and arr.size and int(arr.max()) > 1:
        bad = np.unique(arr[arr > 1])[:5].tolist()
        raise FileFormatError(f"{where}: /{name}: expected values in {{0, 1}}, got also {bad}")
    if name == "labels" and arr.size and int(arr.min()) < -1:
        raise FileFormatError(f"{where}: /labels: expected segment indices >= -1, got {int(arr.min())}")
    if arr.dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
        n_nan = int(np.isnan(arr).sum())
        n_inf = int(np.isinf(arr).sum())
        raise FileFormatError(f"{where}: /{name}: expected finite values, got {n_nan} NaN and {n_inf} inf")


# ----------------------------------------------------------------------------------------- sequences


def _normalize_sequence(where: str, seq: Sequence) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Check a :class:`Sequence` for writing; returns datasets by path and root attributes."""
    if not isinstance(seq, Sequence):
        raise FileFormatError(f"{where}: expected a torchhand.io.Sequence, got {type(seq).__name__}")
    sz: dict[str, int] = {}
    data: dict[str, np.ndarray] = {}
    data["cameras/K"] = _check_array(where, "cameras_K", seq.cameras_K, ("C", 3, 3), "float", sz)
    data["cameras/T_cam_world"] = _check_array(
        where, "cameras_T_cam_world", seq.cameras_T_cam_world, ("C", 4, 4), "float", sz
    )
    image_size = _check_array(where, "image_size", seq.image_size, (2,), "int", sz)
    if (image_size <= 0).any():
        raise FileFormatError(f"{where}: image_size: expected positive (H, W), got {image_size.tolist()}")
    data["cameras/image_size"] = image_size.astype(np.int64)
    sz["H"], sz["W"] = (int(v) for v in image_size)
    if seq.points is None and seq.silhouettes is None:
        raise FileFormatError(f"{where}: a sequence needs points or silhouettes, got neither")
    if seq.silhouettes is not None:
        sil = _check_array(where, "silhouettes", seq.silhouettes, ("T", "C", "H", "W"), "intbool", sz)
        if sil.size and (sil.min() < 0 or sil.max() > 1):
            raise FileFormatError(f"{where}: silhouettes: expected values in {{0, 1}}, got [{sil.min()}, {sil.max()}]")
        data["silhouettes"] = sil.astype(np.uint8)
    attrs: dict[str, Any] = {}
    if seq.points is not None:
        data["points"] = _check_array(where, "points", seq.points, ("T", "N", 3), "float", sz).astype(np.float32)
        if seq.mask is None:
            raise FileFormatError(f"{where}: mask is required with points")
        data["mask"] = _check_array(where, "mask", seq.mask, ("T", "N"), "bool", sz)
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
        lab = _check_array(where, "labels", seq.labels, ("T", "N"), "int", sz)
        if lab.size and (lab.min() < -1 or lab.max() > 127):
            raise FileFormatError(
                f"{where}: labels: expected values in [-1, 127] (int8 on file), got [{lab.min()}, {lab.max()}]"
            )
        data["labels"] = lab.astype(np.int8)
    if seq.pose is not None:
        data["pose"] = _check_array(where, "pose", seq.pose, ("T", NUM_POSE), "float", sz).astype(np.float32)
        names = seq.param_names
        if names is None:
            raise FileFormatError(f"{where}: param_names is required with pose")
        names = list(names)
        if len(names) != NUM_POSE or not all(isinstance(n, str) for n in names):
            raise FileFormatError(f"{where}: param_names: expected a list of {NUM_POSE} strings, got {names!r}")
        attrs["param_names"] = names
    elif seq.param_names is not None:
        raise FileFormatError(f"{where}: param_names given without pose")
    if seq.keypoints is not None:
        data["keypoints"] = _check_array(
            where, "keypoints", seq.keypoints, ("T", NUM_KEYPOINTS, 3), "float", sz
        ).astype(np.float32)
    if sz["T"] < 1:
        raise FileFormatError(f"{where}: a sequence needs at least one frame, got T = 0")
    for k in ("cameras/K", "cameras/T_cam_world"):
        data[k] = data[k].astype(np.float32)
    attrs.update(_check_attrs(where, dict(seq.meta), _SEQUENCE_RESERVED))
    if seq.points is not None:
        attrs["/points/voxel_size"] = float(seq.voxel_size)
    return data, attrs


def write_sequence(path: str | os.PathLike, seq: Sequence) -> None:
    """Write ``seq`` to ``path`` (atomically; see the module docstring for the format).

    Floating-point arrays are stored as float32, labels as int8, silhouettes as uint8.

    Raises:
        FileFormatError: if ``seq`` does not make a valid sequence file (nothing is written then).
    """
    where = os.fspath(path)
    data, attrs = _normalize_sequence(where, seq)
    voxel_size = attrs.pop("/points/voxel_size", None)
    with _atomic_h5(path) as f:
        f.attrs["format"] = SEQUENCE_FORMAT
        f.attrs["version"] = FORMAT_VERSION
        for k, v in attrs.items():
            f.attrs[k] = v
        cams = f.create_group("cameras")
        for k in ("K", "T_cam_world", "image_size"):
            _create_dataset(cams, k, data[f"cameras/{k}"], per_frame=False)
        for k in _PER_FRAME:
            if k in data:
                ds = _create_dataset(f, k, data[k], per_frame=True)
                if k == "points":
                    ds.attrs["voxel_size"] = voxel_size


@dataclass
class _Layout:
    """What a sequence file holds, found from its metadata alone."""

    num_frames: int
    present: tuple[str, ...]
    voxel_size: float | None
    param_names: list[str] | None
    meta: dict[str, Any]


def _inspect_sequence(where: str, f: h5py.File) -> _Layout:
    _check_header(where, f, SEQUENCE_FORMAT)
    sz: dict[str, int] = {}
    _check_stored(where, _dataset(where, f, "cameras/K", True), ("C", 3, 3), np.float32, sz)
    _check_stored(where, _dataset(where, f, "cameras/T_cam_world", True), ("C", 4, 4), np.float32, sz)
    ims = _dataset(where, f, "cameras/image_size", True)
    _check_stored(where, ims, (2,), np.int64, sz)
    sz["H"], sz["W"] = (int(v) for v in ims[()])
    if sz["H"] <= 0 or sz["W"] <= 0:
        raise FileFormatError(f"{where}: /cameras/image_size: expected positive (H, W), got {ims[()].tolist()}")
    shapes = {
        "silhouettes": (("T", "C", "H", "W"), np.uint8),
        "points": (("T", "N", 3), np.float32),
        "mask": (("T", "N"), np.bool_),
        "labels": (("T", "N"), np.int8),
        "pose": (("T", NUM_POSE), np.float32),
        "keypoints": (("T", NUM_KEYPOINTS, 3), np.float32),
    }
    present = []
    has_points = "points" in f
    if not has_points and "silhouettes" not in f:
        raise FileFormatError(f"{where}: a sequence needs /points or /silhouettes, the file has neither")
    for name, (shape, dtype) in shapes.items():
        ds = _dataset(where, f, name, required=(name == "mask" and has_points))
        if ds is None:
            continue
        if name in ("mask", "labels") and not has_points:
            raise FileFormatError(f"{where}: /{name} is present without /points")
        _check_stored(where, ds, shape, dtype, sz)
        present.append(name)
    if sz["T"] < 1:
        raise FileFormatError(f"{where}: the sequence has no frames (T = 0)")
    voxel_size = None
    if has_points:
        vs = _attr_value(f["points"].attrs.get("voxel_size"))
        if vs is None:
            raise FileFormatError(f"{where}: /points: attribute 'voxel_size' is missing")
        if isinstance(vs, bool) or not isinstance(vs, int | float) or not (0 < vs < np.inf):
            raise FileFormatError(f"{where}: /points: attribute 'voxel_size' must be a positive number, got {vs!r}")
        voxel_size = float(vs)
    param_names = None
    if "pose" in present:
        names = _attr_value(f.attrs.get("param_names"))
        if names is None:
            raise FileFormatError(f"{where}: root attribute 'param_names' is missing (required with /pose)")
        if not isinstance(names, list) or len(names) != NUM_POSE or not all(isinstance(n, str) for n in names):
            raise FileFormatError(f"{where}: root attribute 'param_names': expected {NUM_POSE} strings, got {names!r}")
        param_names = names
    meta = {k: _attr_value(v) for k, v in f.attrs.items() if k not in _SEQUENCE_RESERVED}
    return _Layout(sz["T"], tuple(present), voxel_size, param_names, meta)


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


def read_sequence(path: str | os.PathLike, frames: Any = None) -> Sequence:
    """Read a sequence file (all frames, or ``frames``: an int, a slice or a list of frame indices).

    Returns:
        A :class:`Sequence` of CPU tensors with ``T`` = the number of selected frames.

    Raises:
        FileFormatError: naming the file and what is wrong with it.
        FileNotFoundError: if ``path`` does not exist.
        IndexError: for frame indices outside the sequence.
    """
    where = os.fspath(path)
    with _open_read(path) as f:
        layout = _inspect_sequence(where, f)
        sel, reorder = _frame_selection(frames, layout.num_frames)
        out: dict[str, Any] = {}
        for k in ("K", "T_cam_world", "image_size"):
            arr = f["cameras"][k][()]
            _check_values(where, f"cameras/{k}", arr)
            out[k] = _to_torch(k, arr)
        for name in layout.present:
            arr = _read_selected(f[name], sel, reorder)
            _check_values(where, name, arr)
            out[name] = _to_torch(name, arr)
    return Sequence(
        cameras_K=out["K"],
        cameras_T_cam_world=out["T_cam_world"],
        image_size=out["image_size"],
        silhouettes=out.get("silhouettes"),
        points=out.get("points"),
        mask=out.get("mask"),
        voxel_size=layout.voxel_size,
        labels=out.get("labels"),
        pose=out.get("pose"),
        keypoints=out.get("keypoints"),
        param_names=layout.param_names,
        meta=layout.meta,
    )


def _read_frame(where: str, f: h5py.File, layout: _Layout, t: int) -> dict[str, torch.Tensor]:
    T = layout.num_frames
    if not -T <= t < T:
        raise IndexError(f"{where}: frame {t} is outside the sequence of {T} frames")
    t = t % T
    item: dict[str, torch.Tensor] = {}
    for name in layout.present:
        arr = f[name][t]
        _check_values(where, name, arr)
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
            return _read_frame(where, f, _inspect_sequence(where, f), int(t))
        except OSError as e:
            raise FileFormatError(f"{where}: cannot be read, the file is damaged or truncated ({e})") from e
    where = os.fspath(path_or_handle)
    with _open_read(path_or_handle) as f:
        return _read_frame(where, f, _inspect_sequence(where, f), int(t))


# ------------------------------------------------------------------------------------------- results


def write_result(
    path: str | os.PathLike,
    pose: torch.Tensor,
    keypoints: torch.Tensor,
    loglik: torch.Tensor,
    iterations: torch.Tensor,
    converged: torch.Tensor,
    attrs: dict[str, Attr],
) -> None:
    """Write the estimates of one sequence (atomically; see the module docstring for the format).

    Args:
        pose: ``(T, 27)`` estimated pose.
        keypoints: ``(T, 21, 3)`` estimated keypoints in metres.
        loglik: ``(T,)`` final log-likelihood per frame (no NaN; -inf is allowed for a failed frame).
        iterations: ``(T,)`` integer iteration counts (stored as int32).
        converged: ``(T,)`` bool.
        attrs: must hold ``method`` and ``hand`` (strings); other string or number entries are stored too.

    Raises:
        FileFormatError: if the data do not make a valid result file (nothing is written then).
    """
    where = os.fspath(path)
    sz: dict[str, int] = {}
    data = {
        "pose": _check_array(where, "pose", pose, ("T", NUM_POSE), "float", sz).astype(np.float32),
        "keypoints": _check_array(where, "keypoints", keypoints, ("T", NUM_KEYPOINTS, 3), "float", sz).astype(
            np.float32
        ),
    }
    ll = _as_numpy(loglik)
    if ll.dtype.kind != "f":
        raise FileFormatError(f"{where}: loglik: expected floating-point values, got dtype {ll.dtype}")
    _check_dims(where, "loglik", ll.shape, ("T",), sz)
    if np.isnan(ll).any():
        raise FileFormatError(f"{where}: loglik: expected no NaN, got {int(np.isnan(ll).sum())}")
    data["loglik"] = ll.astype(np.float32)
    it = _check_array(where, "iterations", iterations, ("T",), "int", sz)
    if it.size and (it.min() < 0 or it.max() > np.iinfo(np.int32).max):
        raise FileFormatError(f"{where}: iterations: expected non-negative int32 counts, got [{it.min()}, {it.max()}]")
    data["iterations"] = it.astype(np.int32)
    data["converged"] = _check_array(where, "converged", converged, ("T",), "bool", sz)
    if not isinstance(attrs, dict):
        raise FileFormatError(f"{where}: attrs: expected a dict, got {type(attrs).__name__}")
    extra = _check_attrs(where, attrs, _RESULT_RESERVED)
    for k in ("method", "hand"):
        if not isinstance(extra.get(k), str):
            raise FileFormatError(f"{where}: attrs[{k!r}]: a string is required, got {extra.get(k)!r}")
    with _atomic_h5(path) as f:
        f.attrs["format"] = RESULT_FORMAT
        f.attrs["version"] = FORMAT_VERSION
        for k, v in extra.items():
            f.attrs[k] = v
        for k in ("pose", "keypoints", "loglik", "iterations", "converged"):
            _create_dataset(f, k, data[k], per_frame=True)


def read_result(path: str | os.PathLike) -> dict[str, Any]:
    """Read a result file.

    Returns:
        ``{"pose": (T, 27), "keypoints": (T, 21, 3), "loglik": (T,), "iterations": (T,) int32,
        "converged": (T,) bool, "attrs": dict}``; tensors on the CPU; ``attrs`` holds ``method``, ``hand`` and
        the extra attributes (not ``format`` and ``version``).

    Raises:
        FileFormatError: naming the file and what is wrong with it.
        FileNotFoundError: if ``path`` does not exist.
    """
    where = os.fspath(path)
    spec = {
        "pose": (("T", NUM_POSE), np.float32),
        "keypoints": (("T", NUM_KEYPOINTS, 3), np.float32),
        "loglik": (("T",), np.float32),
        "iterations": (("T",), np.int32),
        "converged": (("T",), np.bool_),
    }
    with _open_read(path) as f:
        _check_header(where, f, RESULT_FORMAT)
        sz: dict[str, int] = {}
        out: dict[str, Any] = {}
        for name, (shape, dtype) in spec.items():
            ds = _dataset(where, f, name, required=True)
            _check_stored(where, ds, shape, dtype, sz)
            out[name] = ds[()]
        attrs = {k: _attr_value(v) for k, v in f.attrs.items() if k not in _RESULT_RESERVED}
    for k in ("method", "hand"):
        if not isinstance(attrs.get(k), str):
            raise FileFormatError(f"{where}: root attribute {k!r} is missing or not a string")
    for name in ("pose", "keypoints"):
        _check_values(where, name, out[name])
    if np.isnan(out["loglik"]).any():
        raise FileFormatError(f"{where}: /loglik: expected no NaN, got {int(np.isnan(out['loglik']).sum())}")
    result: dict[str, Any] = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in out.items()}
    result["attrs"] = attrs
    return result


# ------------------------------------------------------------------------------------------- dataset


class SequenceDataset(torch.utils.data.Dataset):
    """Frames of one or more sequence files, one item per frame (frames of all files, in file order).

    The constructor reads each file's metadata (checked, then closed) to count its frames. Files are opened
    lazily on first access in each process and the handles kept per process id, so the dataset works with
    a ``DataLoader`` with ``num_workers > 0`` (fork or spawn); handles are never pickled.

    Args:
        files: a folder (its ``*.h5`` and ``*.hdf5`` files, sorted by name), one file, or a list of files.
        transform: optional callable applied to each item dict.

    Items are dicts of CPU tensors: ``points (N, 3)``, ``mask (N,)``, ``labels (N,)``, ``silhouettes
    (C, H, W)``, ``pose (27,)``, ``keypoints (21, 3)`` when the file has them, and ``sequence`` (index of the
    file) and ``frame`` (index in the file), 0-d long tensors. Files with different N need
    :func:`collate_padded`.
    """

    def __init__(self, files: str | os.PathLike | _SequenceABC[str | os.PathLike], transform: Any = None):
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
        self._layouts: list[_Layout] = []
        for p in paths:
            with _open_read(p) as f:
                self._layouts.append(_inspect_sequence(p, f))
        self.frame_counts: list[int] = [lay.num_frames for lay in self._layouts]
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
            try:
                f = h5py.File(self.paths[s], "r")
            except OSError as e:
                raise FileFormatError(f"{self.paths[s]}: cannot be read as an HDF5 file ({e})") from e
            per_process[s] = f
        return f

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s, t = self.locate(int(index))
        where = self.paths[s]
        try:
            item = _read_frame(where, self._handle(s), self._layouts[s], t)
        except OSError as e:
            raise FileFormatError(f"{where}: cannot be read, the file is damaged or truncated ({e})") from e
        item["sequence"] = torch.tensor(s, dtype=torch.long)
        item["frame"] = torch.tensor(t, dtype=torch.long)
        return self.transform(item) if self.transform is not None else item

    def close(self) -> None:
        """Close the files this process opened."""
        for f in self._handles.pop(os.getpid(), {}).values():
            with contextlib.suppress(Exception):
                f.close()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_handles"] = {}
        return state


_PAD_VALUES = {"points": 0.0, "mask": False, "labels": -1}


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
    n_max = max((int(item["points"].shape[0]) for item in batch), default=0) if "points" in keys else 0
    for k in keys:
        xs = [item[k] for item in batch]
        if k in _PAD_VALUES:
            padded = []
            for x in xs:
                pad = x.new_full((n_max - x.shape[0], *x.shape[1:]), _PAD_VALUES[k])
                padded.append(torch.cat([x, pad], 0))
            xs = padded
        shapes = {tuple(x.shape) for x in xs}
        if len(shapes) > 1:
            raise ShapeError(f"collate_padded: {k!r} has different shapes across items: {sorted(shapes)}")
        out[k] = torch.stack(xs, 0)
    return out
