"""The HDF5 plumbing shared by the sequence and result files: checks, attributes, atomic writes, safe reads.

Every function names the file (``where``) in its errors, which are :class:`~torchhand.errors.FileFormatError`:

- :func:`check_array` checks data before writing (dtype kind, shape spec, finite values) and returns numpy;
  :func:`check_stored` checks a stored dataset's dtype and shape from its metadata alone, and
  :func:`check_values` the values read (silhouettes in {0, 1}, labels >= -1, no NaN or inf).
- :func:`check_attrs` checks user attributes for writing, :func:`attr_value` turns a stored attribute into a
  plain Python value (bytes become ``str``, numpy scalars and arrays Python numbers and lists).
- :func:`check_header` checks the root ``format`` and ``version``; :func:`get_dataset` finds a dataset.
- :func:`create_dataset` writes one dataset, per-frame ones chunked one frame per chunk and gzip-compressed.
- :func:`write_file` yields an ``h5py.File`` that becomes ``path`` only when the block completes
  (:func:`torchhand.atomic.atomic_path`, the package's one atomic writer); :func:`open_file` (a context manager)
  and :func:`open_h5` open for reading and turn HDF5's failures into one-line errors; :func:`damaged` is that
  error for a failure while reading an opened file.

Shape specs are those of :func:`torchhand.errors.check_shape` (``("T", 21, 3)``: letters bind across the calls
that share one ``sizes`` dict, so a frame count that differs between datasets is reported as such).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import Any

import h5py
import numpy as np
import torch

from torchhand.atomic import atomic_path, check_interrupt
from torchhand.errors import FileFormatError, check_shape
from torchhand.layout import NUM_SEGMENTS

__all__ = [
    "FORMAT_VERSION",
    "Attr",
    "as_numpy",
    "check_array",
    "check_attrs",
    "attr_value",
    "create_dataset",
    "write_file",
    "open_h5",
    "open_file",
    "damaged",
    "check_header",
    "get_dataset",
    "check_stored",
    "check_values",
]

#: the version of the sequence and result formats that this package writes and reads
FORMAT_VERSION = 1

#: an attribute value the formats accept: a string or a number
Attr = str | int | float | bool

_KINDS = {
    "float": ("f", "floating-point"),
    "int": ("iu", "integer"),
    "bool": ("b", "bool"),
    "intbool": ("iub", "integer or bool"),
}


def as_numpy(x: Any) -> np.ndarray:
    """``x`` (a tensor on any device, an array or a nested list) as a numpy array."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def check_array(where: str, name: str, x: Any, spec: tuple, kind: str, sizes: dict[str, int]) -> np.ndarray:
    """Check data for writing: the dtype ``kind`` (``"float"``, ``"int"``, ``"bool"`` or ``"intbool"``), the
    shape ``spec`` (letters bound in ``sizes``) and, for floats, finite values; returns it as numpy."""
    arr = as_numpy(x)
    kinds, words = _KINDS[kind]
    if arr.dtype.kind not in kinds:
        raise FileFormatError(f"{where}: {name}: expected {words} values, got dtype {arr.dtype}")
    check_shape(arr, spec, f"{where}: {name}", error=FileFormatError, sizes=sizes)
    if kind == "float" and arr.size and not np.isfinite(arr).all():
        n_nan, n_inf = int(np.isnan(arr).sum()), int(np.isinf(arr).sum())
        raise FileFormatError(f"{where}: {name}: expected finite values, got {n_nan} NaN and {n_inf} inf")
    return arr


def check_attrs(where: str, attrs: dict[str, Any], reserved: tuple[str, ...]) -> dict[str, Attr]:
    """Check user attributes for writing: non-empty string names, none of ``reserved``, string or number values."""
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


def attr_value(v: Any) -> Any:
    """A stored attribute as a plain value: bytes decoded, numpy scalars and arrays as Python numbers and lists."""
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return [attr_value(x) for x in v.tolist()] if v.dtype.kind in "OS" else v.tolist()
    return v


def create_dataset(group: h5py.Group, name: str, data: np.ndarray, per_frame: bool) -> h5py.Dataset:
    """Write one dataset: one frame per chunk, gzip, when it is per-frame and non-empty; plain otherwise.

    A Ctrl-C or SIGTERM that came while writing it aborts the file's write here
    (:func:`torchhand.atomic.check_interrupt`).
    """
    if per_frame and data.ndim >= 1 and all(s > 0 for s in data.shape):
        ds = group.create_dataset(
            name, data=data, chunks=(1, *data.shape[1:]), compression="gzip", compression_opts=4, shuffle=True
        )
    else:
        ds = group.create_dataset(name, data=data)
    check_interrupt()
    return ds


@contextlib.contextmanager
def write_file(path: str | os.PathLike) -> Iterator[h5py.File]:
    """Yield a new ``h5py.File`` on a temporary file beside ``path``; flushed, synced and moved onto ``path`` when
    the block completes, removed (``path`` untouched) when it raises or is interrupted (Ctrl-C, SIGTERM: deferred
    while the file is open and raised between datasets, see :mod:`torchhand.atomic`)."""
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            yield f
            f.flush()
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())


def damaged(where: str, e: OSError) -> FileFormatError:
    """The error for an HDF5 failure while reading an opened file."""
    return FileFormatError(f"{where}: cannot be read, the file is damaged or truncated ({e})")


def open_h5(where: str) -> h5py.File:
    """``h5py.File(where, "r")``; a file HDF5 cannot open raises :class:`FileFormatError`."""
    try:
        return h5py.File(where, "r")
    except OSError as e:
        raise FileFormatError(f"{where}: cannot be read as an HDF5 file ({e})") from e


@contextlib.contextmanager
def open_file(path: str | os.PathLike) -> Iterator[h5py.File]:
    """Open for reading; a missing path raises ``FileNotFoundError``, HDF5 failures (corrupt, truncated, not HDF5)
    on opening or inside the block :class:`FileFormatError`."""
    where = os.fspath(path)
    if not os.path.exists(where):
        raise FileNotFoundError(f"{where}: no such file")
    f = open_h5(where)
    try:
        yield f
    except OSError as e:
        raise damaged(where, e) from e
    finally:
        f.close()


def check_header(where: str, f: h5py.File, fmt: str) -> None:
    """The root attributes ``format`` (must be ``fmt``) and ``version`` (must be :data:`FORMAT_VERSION`)."""
    got = attr_value(f.attrs.get("format"))
    if got is None:
        raise FileFormatError(f"{where}: root attribute 'format' is missing (expected {fmt!r})")
    if got != fmt:
        raise FileFormatError(f"{where}: root attribute 'format' is {got!r}, expected {fmt!r}")
    version = attr_value(f.attrs.get("version"))
    if version is None:
        raise FileFormatError(f"{where}: root attribute 'version' is missing (expected {FORMAT_VERSION})")
    if isinstance(version, bool) or not isinstance(version, int) or version != FORMAT_VERSION:
        raise FileFormatError(f"{where}: unsupported version {version!r}, this reader knows {FORMAT_VERSION}")


def get_dataset(where: str, f: h5py.File, name: str, required: bool) -> h5py.Dataset | None:
    """The dataset ``/name``; ``None`` when absent and not ``required``."""
    obj = f.get(name)
    if obj is None:
        if required:
            raise FileFormatError(f"{where}: required dataset /{name} is missing")
        return None
    if not isinstance(obj, h5py.Dataset):
        raise FileFormatError(f"{where}: /{name} is a {type(obj).__name__}, expected a dataset")
    return obj


def check_stored(where: str, ds: h5py.Dataset, spec: tuple, dtype: np.dtype | str, sizes: dict[str, int]) -> None:
    """A stored dataset's dtype (exact; for int64, any integer type) and shape ``spec``, from its metadata."""
    want = np.dtype(dtype)
    ok = ds.dtype == want if want.kind != "i" or want.itemsize != 8 else ds.dtype.kind in "iu"
    name = "/" + ds.name.lstrip("/")
    if not ok:
        raise FileFormatError(f"{where}: {name}: expected dtype {want}, got {ds.dtype}")
    check_shape(ds, spec, f"{where}: {name}", error=FileFormatError, sizes=sizes)


def check_values(where: str, name: str, arr: np.ndarray) -> None:
    """Values read from ``/name``: silhouettes in {0, 1}, labels a segment index or -1, floats finite."""
    if name == "silhouettes" and arr.size and int(arr.max()) > 1:
        bad = np.unique(arr[arr > 1])[:5].tolist()
        raise FileFormatError(f"{where}: /{name}: expected values in {{0, 1}}, got also {bad}")
    if name == "labels" and arr.size and (int(arr.min()) < -1 or int(arr.max()) >= NUM_SEGMENTS):
        raise FileFormatError(
            f"{where}: /labels: expected segment indices in [-1, {NUM_SEGMENTS - 1}], "
            f"got [{int(arr.min())}, {int(arr.max())}]"
        )
    if arr.dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
        n_nan = int(np.isnan(arr).sum())
        n_inf = int(np.isinf(arr).sum())
        raise FileFormatError(f"{where}: /{name}: expected finite values, got {n_nan} NaN and {n_inf} inf")
