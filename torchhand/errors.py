"""Typed errors of the package and the input checks used at every public edge.

Every check raises a subclass of :class:`TorchhandError` (itself a ``ValueError``) whose message says what was
expected and what came, so a caller can catch one type and a user reads one clear line.

Shape, dtype and device checks read only metadata and always run. Value checks (:func:`check_finite`: NaN and
inf; the keypoint checks of ``HandModel.fit_keypoints``) read the data, which on a GPU waits for it (a host
sync): they run by default and can be switched off for production loops with :func:`set_value_checks` or the
:func:`value_checks` context manager. Hot loops inside the package call the public kernels with ``check=False``
instead, so they never sync on a check.

Value checks step aside by themselves while a function is traced or transformed, where the data they read is
not there to read: under ``torch.compile`` and ``torch.export`` (a check would be a data-dependent branch, a
graph break or an error with ``fullgraph=True``), ``torch.jit.trace``, and any ``torch.func`` transform
(``vmap``, ``grad``, ``jacrev``, ``jacfwd``, ``functionalize``: ``bool()`` of a batched tensor is an error).
So ``torch.func.vmap(model.keypoints)`` and ``torch.compile(model.keypoints, fullgraph=True)`` work with the
default settings; check the inputs before the transform where they may hold NaN.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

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
    "OutputError",
    "TorchhandWarning",
    "check_device",
    "check_output",
    "check_tensor",
    "check_shape",
    "check_finite",
    "check_float",
    "check_same_device",
    "check_mask",
    "set_value_checks",
    "value_checks",
    "value_checks_enabled",
]

_VALUE_CHECKS = [True]


def _traced_or_transformed() -> bool:
    """Whether this code runs under ``torch.compile``/``torch.export`` tracing, ``torch.jit.trace`` or an active
    ``torch.func`` transform.

    ``torch.compiler.is_compiling()`` is the public flag of dynamo and export (strict and non-strict); dynamo
    folds it to a constant, so a check behind it leaves no trace in the graph. For the functorch transforms
    torch has no public query; ``torch._C._are_functorch_transforms_active()`` (true while any functorch
    interpreter, vmap/grad/jvp/functionalize, is on the stack: what ``torch.autograd.backward`` and
    ``autograd.Function`` test to refuse or redirect themselves inside a transform) is the one torch itself uses
    and dynamo traces as a constant; ``torch._C._functorch.peek_interpreter_stack()`` says the same where it is
    missing (checked on torch 2.13). Evaluated in this order so that under ``torch.compile`` nothing after the
    first test is traced.
    """
    if torch.compiler.is_compiling() or torch.jit.is_tracing():
        return True
    active = getattr(torch._C, "_are_functorch_transforms_active", None)
    if active is not None:
        return bool(active())
    return torch._C._functorch.peek_interpreter_stack() is not None


def value_checks_enabled() -> bool:
    """Whether the value checks that read tensor data (and so sync with a GPU) run here and now: the setting of
    :func:`set_value_checks` (on by default), and never while the code is traced (``torch.compile``,
    ``torch.export``, ``torch.jit.trace``) or under a ``torch.func`` transform (``vmap``, ``grad``, ``jacrev``,
    ``jacfwd``), where the data is not there to read."""
    return _VALUE_CHECKS[0] and not _traced_or_transformed()


def set_value_checks(enabled: bool) -> bool:
    """Switch the value checks on or off for the whole process; returns the previous setting.

    On (the default) they still step aside while traced or transformed (:func:`value_checks_enabled`); off they
    never run (production loops on a GPU: no host sync per call)."""
    previous = _VALUE_CHECKS[0]
    _VALUE_CHECKS[0] = bool(enabled)
    return previous


@contextlib.contextmanager
def value_checks(enabled: bool) -> Iterator[None]:
    """Context manager: value checks on or off inside the block, the previous setting restored after it (the
    checks step aside under tracing and ``torch.func`` transforms either way: :func:`value_checks_enabled`)."""
    previous = set_value_checks(enabled)
    try:
        yield
    finally:
        set_value_checks(previous)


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


class OutputError(TorchhandError):
    """An output path cannot be written: it is an input, its folder cannot be created, or it is not writable."""


class TorchhandWarning(UserWarning):
    """Input the package accepts but changes or finds doubtful (clamped joint angles, a hand outside an image,
    a file that records no hand): the message says what and how often."""


def check_device(device: str | torch.device) -> torch.device:
    """``device`` as a ``torch.device``; a :class:`DeviceError` unless it is a CPU or a CUDA device torch sees.

    Reads no tensor, so every command runs it before any work (``torchhand ... --device cuda`` without CUDA).
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise DeviceError(f"device: expected 'cpu' or 'cuda', got {device!r}") from e
    if dev.type not in ("cpu", "cuda"):
        raise DeviceError(f"device: expected 'cpu' or 'cuda', got {device!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(f"device: {str(device)!r} asked for, but torch sees no CUDA device")
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            raise DeviceError(f"device: {str(device)!r} asked for, but torch sees {count} CUDA device(s)")
    return dev


def _same_file(a: str, b: str) -> bool:
    """Whether two paths name one file (after links; hard links too when both exist)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_output(
    path: str | os.PathLike, inputs: Iterable[str | os.PathLike | None] = (), folder: bool = False, what: str = "output"
) -> Path:
    """Check, before any work, that ``path`` can be written; creates nothing.

    ``path`` is a file to write (``folder=False``: an existing file may be replaced, a folder may not) or a folder
    to write into (``folder=True``: an existing folder, or a missing one that can be created). It must not be one
    of ``inputs`` (the same file or folder after links, ``None`` entries ignored), and its nearest existing folder
    must be a folder this process can write in (tried with an anonymous temporary file, so that read-only file
    systems and root-owned folders count as what they are).

    Raises:
        OutputError: naming ``path`` as the user gave it and what is wrong.
    """
    where = os.fspath(path)
    for item in inputs:
        if item is not None and _same_file(where, os.fspath(item)):
            kind = "folder" if os.path.isdir(item) else "file"
            raise OutputError(f"{what} {where}: is the input {kind} {os.fspath(item)}; choose another {what} path")
    p = Path(os.path.abspath(where))
    if folder and p.exists() and not p.is_dir():
        raise OutputError(f"{what} {where}: exists and is not a folder")
    if not folder and p.is_dir():
        raise OutputError(f"{what} {where}: is a folder, expected a file name")
    start = p if folder else p.parent
    existing = next((a for a in (start, *start.parents) if a.exists()), None)

    def shown(a: Path) -> str:  # as the user wrote the path: relative when it was
        return os.fspath(a) if os.path.isabs(where) else os.path.relpath(a)

    if existing is None or not existing.is_dir():
        blocker = shown(existing or start)
        raise OutputError(f"{what} {where}: cannot create the folder {shown(start)}: {blocker} is not a folder")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as e:
        raise OutputError(f"{what} {where}: cannot write in the folder {shown(existing)} ({e.strerror or e})") from None
    return Path(where)


def check_shape(
    x, spec: str | tuple, name: str = "tensor", error: type[TorchhandError] | None = None, sizes: dict | None = None
) -> dict[str, int]:
    """Check the shape of ``x`` against a spec such as ``"... 21 3"``, ``"B N 3"`` or ``("T", 21, 3)``.

    Letters bind sizes (the same letter must have the same size everywhere it appears, also across calls that
    share ``sizes``), numbers must match exactly, and a leading ``...`` admits any number of leading dimensions.
    ``x`` is a tensor, a numpy array or anything with ``.shape`` (an HDF5 dataset), or a shape tuple itself.
    Returns the bound letters (``sizes`` updated in place when given).

    Raises:
        ShapeError (or ``error``, e.g. :class:`FileFormatError` for a file's datasets): naming the expected and
        the received shape, and which earlier size a letter disagrees with.
    """
    error = error or ShapeError
    dims = spec.split() if isinstance(spec, str) else [str(d) for d in spec]
    text = " ".join(dims)
    if isinstance(x, tuple):
        shape = tuple(int(v) for v in x)
    elif hasattr(x, "shape") and not isinstance(x, type):
        shape = tuple(int(v) for v in x.shape)
    else:
        raise error(f"{name}: expected a torch.Tensor of shape ({text}), got {type(x).__name__}")
    ellipsis = bool(dims) and dims[0] == "..."
    if ellipsis:
        dims = dims[1:]
    bound: dict[str, int] = sizes if sizes is not None else {}
    before = dict(bound)
    bad = len(shape) < len(dims) if ellipsis else len(shape) != len(dims)
    detail = ""
    if not bad:
        tail = shape[len(shape) - len(dims) :] if dims else ()
        for d, s in zip(dims, tail):
            if d.isdigit():
                bad = bad or int(d) != s
            elif d in bound:
                if bound[d] != s:
                    bad = True
                    if d in before and not detail:
                        detail = f" ({d} = {before[d]} elsewhere)"
            else:
                bound[d] = s
    if bad:
        raise error(f"{name}: expected shape ({text}), got {shape}{detail}")
    return bound


def check_float(x: torch.Tensor, name: str = "tensor") -> None:
    """Raise :class:`DTypeError` unless ``x`` is a floating-point tensor."""
    if not torch.is_floating_point(x):
        raise DTypeError(f"{name}: expected a floating-point tensor (float32 or float64), got {x.dtype}")


def check_finite(x: torch.Tensor, name: str = "tensor") -> None:
    """Raise :class:`NonFiniteError` if ``x`` holds NaN or inf (a value check: off with :func:`set_value_checks`,
    skipped while traced or transformed, :func:`value_checks_enabled`)."""
    if not value_checks_enabled():
        return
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
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor of shape ({spec}), got {type(x).__name__}")
    bound = check_shape(x, spec, name)
    check_float(x, name)
    if finite:
        check_finite(x, name)
    return bound
