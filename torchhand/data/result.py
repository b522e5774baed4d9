"""Result files (HDF5): the tracker's estimates of one sequence.

Format: root attributes ``format = "torchhand.result"``, ``version = 1``, ``method`` and ``hand`` (strings) plus any
extra string or number attributes; datasets ``/pose (T, 27)``, ``/keypoints (T, 21, 3)``, ``/loglik (T,)``
(float32), ``/iterations (T,)`` int32, ``/converged (T,)`` bool, ``/empty (T,)`` bool (the frame had no voxels: its
pose is the previous frame's, not an estimate), ``/sparse (T,)`` bool (far fewer voxels than the hand predicts),
``/health (T,)`` float32 (the tracker's health score, :mod:`torchhand.estimate.health`, relative to the sequence:
below 0 the frame was judged lost; 1 for a frame not judged), ``/reinitialized (T,)`` bool (the frame was
re-initialised after being judged lost), ``/quality (T,)`` float32 (the fit's quality, absolute:
:class:`~torchhand.estimate.em.ECMInfo`, in ``[0, 1]``, higher is better, 0 for a frame not fitted; or
:data:`QUALITY_NOT_RECORDED` = -1 where it was not recorded) and ``/lost (T,)`` bool (the fit is not where the hand
is: quality below :data:`~torchhand.estimate.likelihood.LOST_QUALITY`), chunked one frame per chunk and compressed
like a sequence file. ``/empty``, ``/sparse``, ``/health``, ``/reinitialized``, ``/quality`` and ``/lost`` are
optional on reading: files written before they existed read as all False (health all 1, quality all
:data:`QUALITY_NOT_RECORDED`). Checks, errors and atomic writes as for sequence files
(:mod:`torchhand.data.sequence`).
"""

from __future__ import annotations

import os
from typing import Any, Protocol

import numpy as np
import torch

from torchhand.data import hdf5
from torchhand.errors import FileFormatError, check_shape
from torchhand.layout import NUM_KEYPOINTS, NUM_PARAMS

__all__ = ["RESULT_FORMAT", "QUALITY_NOT_RECORDED", "write_result", "read_result"]

RESULT_FORMAT = "torchhand.result"

#: ``/quality`` of a frame whose fit quality was not recorded (a file written before it existed, a result without it)
QUALITY_NOT_RECORDED = -1.0

_RESERVED = ("format", "version")
_DATASETS = ("pose", "keypoints", "loglik", "iterations", "converged")
_FLAGS = (
    "empty",
    "sparse",
    "reinitialized",
    "lost",
)  # optional: all False when the result (writing) or file (reading) has none
_SCORES = {"health": 1.0, "quality": QUALITY_NOT_RECORDED}  # optional float32: this value when absent


class TrackedSequence(Protocol):
    """What :func:`write_result` reads: a :class:`torchhand.estimate.TrackResult` of one sequence."""

    pose: torch.Tensor
    keypoints: torch.Tensor
    loglik: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    empty: torch.Tensor  # optional, like sparse and reinitialized: stored as all False when absent
    sparse: torch.Tensor
    reinitialized: torch.Tensor
    lost: torch.Tensor
    health: torch.Tensor  # optional: stored as all 1 when absent
    quality: torch.Tensor  # optional: stored as all QUALITY_NOT_RECORDED when absent


def write_result(path: str | os.PathLike, result: TrackedSequence, attrs: dict[str, hdf5.Attr]) -> None:
    """Write the estimates of one sequence (atomically; see the module docstring for the format).

    Args:
        result: a :class:`~torchhand.estimate.TrackResult` of ONE sequence, ``S = 1`` (for example
            ``track(...).sequence(s)``), on any device: ``pose (1, T, 27)``, ``keypoints (1, T, 21, 3)``,
            ``loglik (1, T)`` (no NaN; -inf is allowed for a failed frame), ``iterations (1, T)`` integer counts
            (stored as int32), ``converged (1, T)`` bool, and when it has them ``empty (1, T)``, ``sparse (1, T)``,
            ``reinitialized (1, T)`` and ``lost (1, T)`` bool (stored as all False when absent), ``health (1, T)``
            (finite; stored as float32, all 1 when absent) and ``quality (1, T)`` (in ``[0, 1]``, or
            :data:`QUALITY_NOT_RECORDED`; stored as float32, all :data:`QUALITY_NOT_RECORDED` when absent). Its
            other fields are not stored.
        attrs: must hold ``method`` and ``hand`` (strings); other string or number entries are stored too.

    Raises:
        FileFormatError: if the data do not make a valid result file (nothing is written then).
    """
    where = os.fspath(path)
    sz: dict[str, int] = {}
    fields = {}
    for name in _DATASETS:
        value = getattr(result, name, None)
        if not isinstance(value, torch.Tensor | np.ndarray):
            raise FileFormatError(f"{where}: result.{name}: expected a tensor, got {type(value).__name__}")
        fields[name] = hdf5.as_numpy(value)
        if fields[name].ndim < 1 or fields[name].shape[0] != 1:
            got = fields[name].shape[:1]
            raise FileFormatError(
                f"{where}: result: expected one sequence (S = 1, e.g. TrackResult.sequence(s)), "
                f"got {name} of shape {fields[name].shape} (S = {got[0] if got else None})"
            )
        fields[name] = fields[name][0]
    data = {
        "pose": hdf5.check_array(where, "pose", fields["pose"], ("T", NUM_PARAMS), "float", sz).astype(np.float32),
        "keypoints": hdf5.check_array(
            where, "keypoints", fields["keypoints"], ("T", NUM_KEYPOINTS, 3), "float", sz
        ).astype(np.float32),
    }
    ll = fields["loglik"]
    if ll.dtype.kind != "f":
        raise FileFormatError(f"{where}: loglik: expected floating-point values, got dtype {ll.dtype}")
    check_shape(ll, ("T",), f"{where}: loglik", error=FileFormatError, sizes=sz)  # -inf allowed: no check_array
    if np.isnan(ll).any():
        raise FileFormatError(f"{where}: loglik: expected no NaN, got {int(np.isnan(ll).sum())}")
    data["loglik"] = ll.astype(np.float32)
    it = hdf5.check_array(where, "iterations", fields["iterations"], ("T",), "int", sz)
    if it.size and (it.min() < 0 or it.max() > np.iinfo(np.int32).max):
        raise FileFormatError(f"{where}: iterations: expected non-negative int32 counts, got [{it.min()}, {it.max()}]")
    data["iterations"] = it.astype(np.int32)
    data["converged"] = hdf5.check_array(where, "converged", fields["converged"], ("T",), "bool", sz)
    for name in _FLAGS:
        flag = _optional(where, result, name, "bool", sz)
        data[name] = np.zeros(sz["T"], dtype=np.bool_) if flag is None else flag
    for name, absent in _SCORES.items():
        score = _optional(where, result, name, "float", sz)
        data[name] = np.full(sz["T"], absent, dtype=np.float32) if score is None else score.astype(np.float32)
    _check_quality(where, "quality", data["quality"])
    if not isinstance(attrs, dict):
        raise FileFormatError(f"{where}: attrs: expected a dict, got {type(attrs).__name__}")
    extra = hdf5.check_attrs(where, attrs, _RESERVED)
    for k in ("method", "hand"):
        if not isinstance(extra.get(k), str):
            raise FileFormatError(f"{where}: attrs[{k!r}]: a string is required, got {extra.get(k)!r}")
    with hdf5.write_file(path) as f:
        f.attrs["format"] = RESULT_FORMAT
        f.attrs["version"] = hdf5.FORMAT_VERSION
        for k, v in extra.items():
            f.attrs[k] = v
        for k in _DATASETS + _FLAGS + tuple(_SCORES):
            hdf5.create_dataset(f, k, data[k], per_frame=True)


def _optional(where: str, result: TrackedSequence, name: str, kind: str, sz: dict[str, int]) -> np.ndarray | None:
    """``result.name`` of one sequence as ``(T,)`` numpy, checked as ``kind`` (:func:`torchhand.data.hdf5.check_array`),
    or None when the result has no such field."""
    value = getattr(result, name, None)
    if value is None:
        return None
    if not isinstance(value, torch.Tensor | np.ndarray):
        raise FileFormatError(f"{where}: result.{name}: expected a tensor, got {type(value).__name__}")
    a = hdf5.as_numpy(value)
    if a.ndim < 1 or a.shape[0] != 1:
        raise FileFormatError(f"{where}: result: expected one sequence (S = 1), got {name} of shape {a.shape}")
    return hdf5.check_array(where, name, a[0], ("T",), kind, sz)


def _check_quality(where: str, name: str, q: np.ndarray) -> None:
    """Fit qualities ``q`` (finite): each in ``[0, 1]`` or :data:`QUALITY_NOT_RECORDED`."""
    bad = ~(((q >= 0) & (q <= 1)) | (q == QUALITY_NOT_RECORDED))
    if bad.any():
        raise FileFormatError(
            f"{where}: {name}: expected values in [0, 1] (or {QUALITY_NOT_RECORDED} where not recorded), "
            f"got {q[bad][:5].tolist()}"
        )


def read_result(path: str | os.PathLike) -> dict[str, Any]:
    """Read a result file.

    Returns:
        ``{"pose": (T, 27), "keypoints": (T, 21, 3), "loglik": (T,), "iterations": (T,) int32,
        "converged": (T,) bool, "empty": (T,) bool, "sparse": (T,) bool, "reinitialized": (T,) bool,
        "lost": (T,) bool, "health": (T,) float32, "quality": (T,) float32, "attrs": dict}``; tensors on the CPU;
        ``empty``, ``sparse``, ``reinitialized`` and ``lost`` all False, ``health`` all 1 and ``quality`` all
        :data:`QUALITY_NOT_RECORDED` for a file without them; ``attrs`` holds ``method``, ``hand`` and the extra
        attributes (not ``format`` and ``version``).

    Raises:
        FileFormatError: naming the file and what is wrong with it.
        FileNotFoundError: if ``path`` does not exist.
    """
    where = os.fspath(path)
    spec = {
        "pose": (("T", NUM_PARAMS), np.float32),
        "keypoints": (("T", NUM_KEYPOINTS, 3), np.float32),
        "loglik": (("T",), np.float32),
        "iterations": (("T",), np.int32),
        "converged": (("T",), np.bool_),
    }
    with hdf5.open_file(path) as f:
        hdf5.check_header(where, f, RESULT_FORMAT)
        sz: dict[str, int] = {}
        out: dict[str, Any] = {}
        for name, (shape, dtype) in spec.items():
            ds = hdf5.get_dataset(where, f, name, required=True)
            hdf5.check_stored(where, ds, shape, dtype, sz)
            out[name] = ds[()]
        for name in _FLAGS:
            ds = hdf5.get_dataset(where, f, name, required=False)
            if ds is None:
                out[name] = np.zeros(sz["T"], dtype=np.bool_)
            else:
                hdf5.check_stored(where, ds, ("T",), np.bool_, sz)
                out[name] = ds[()]
        for name, absent in _SCORES.items():
            ds = hdf5.get_dataset(where, f, name, required=False)
            if ds is None:
                out[name] = np.full(sz["T"], absent, dtype=np.float32)
            else:
                hdf5.check_stored(where, ds, ("T",), np.float32, sz)
                out[name] = ds[()]
        attrs = {k: hdf5.attr_value(v) for k, v in f.attrs.items() if k not in _RESERVED}
    for k in ("method", "hand"):
        if not isinstance(attrs.get(k), str):
            raise FileFormatError(f"{where}: root attribute {k!r} is missing or not a string")
    for name in ("pose", "keypoints", *_SCORES):
        hdf5.check_values(where, name, out[name])
    _check_quality(where, "/quality", out["quality"])
    if np.isnan(out["loglik"]).any():
        raise FileFormatError(f"{where}: /loglik: expected no NaN, got {int(np.isnan(out['loglik']).sum())}")
    result: dict[str, Any] = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in out.items()}
    result["attrs"] = attrs
    return result
