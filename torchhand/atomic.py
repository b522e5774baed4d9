"""Atomic writes: a file the user asked for is either written whole or not touched.

The package's one atomic writer. :func:`atomic_path` yields a temporary path ``.NAME.tmp-PID-XXXXXXXX`` beside the
target (``PID`` the writing process; missing folders are created) and renames it onto the target when the block
completes; on any error, Ctrl-C included, the temporary file is removed and an existing target is left as it was.
The file ends up with the permissions ``open()`` would give it. :func:`atomic_open` and :func:`atomic_write_text`
are its text forms (flushed and synced before the rename); HDF5 files use it through
:func:`torchhand.data.hdf5.write_file`, figures through :func:`torchhand.eval.plots.save_figure`.

Interruption:

- **SIGINT and SIGTERM are deferred while a write is open** (:func:`signals_deferred`, main thread only): the
  signal is recorded instead of raising somewhere inside a library (h5py swallows a ``KeyboardInterrupt`` raised
  in its clean-up callbacks and would complete the file), and :func:`check_interrupt` raises it at the next safe
  point: the end of the block, before the rename, and between the datasets of an HDF5 file. The temporary file is
  then removed and the signal's own handler runs (Ctrl-C: ``KeyboardInterrupt``; the CLI turns SIGTERM into
  :class:`Interrupted` with :func:`raise_interrupted`); a signal whose action is the default one is delivered
  again once the handlers are restored, so the process ends as it would have.
- **Stale temporary files** (a writer killed by SIGKILL or a crash) are removed by the next write of the same
  target: those named ``.NAME.tmp-PID-*`` whose process no longer runs on this machine, and those without a pid
  (older versions) untouched for :data:`STALE_SECONDS`. Temporary files of other targets are left alone.
- ``TORCHHAND_TEST_PAUSE_BEFORE_RENAME=SECONDS`` (environment; for the interruption tests only) holds every write
  for that long with its temporary file complete, just before the rename, so a test can signal it there.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

__all__ = [
    "STALE_SECONDS",
    "Interrupted",
    "raise_interrupted",
    "signals_deferred",
    "check_interrupt",
    "remove_stale_temps",
    "atomic_path",
    "atomic_open",
    "atomic_write_text",
]

#: a temporary file without a pid in its name counts as stale when untouched for this long (seconds)
STALE_SECONDS = 600.0

PAUSE_ENV = "TORCHHAND_TEST_PAUSE_BEFORE_RENAME"

_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_state = {"depth": 0, "pending": [], "previous": {}, "redeliver": None}


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM as an exception, like Ctrl-C's ``KeyboardInterrupt``; ``signum`` says which."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


def raise_interrupted(signum: int, frame=None) -> None:
    """A signal handler that raises :class:`Interrupted` (the CLI installs it for SIGTERM)."""
    raise Interrupted(signum)


def _record(signum: int, frame) -> None:
    _state["pending"].append(signum)


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Record SIGINT and SIGTERM instead of acting on them until :func:`check_interrupt` or the end of the block.

    Re-entrant; a no-op outside the main thread (signals reach only the main thread) and for an ignored signal.
    On leaving the outermost block a signal still pending is acted on as its handler says.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _state["depth"] == 0:
        _state["pending"], _state["previous"], _state["redeliver"] = [], {}, None
        for sig in _SIGNALS:
            prev = signal.getsignal(sig)
            if prev not in (signal.SIG_IGN, None):
                _state["previous"][sig] = prev
                signal.signal(sig, _record)
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
        if _state["depth"] == 0:
            for sig, prev in _state["previous"].items():
                signal.signal(sig, prev)
            again = ([_state["redeliver"]] if _state["redeliver"] else []) + _state["pending"]
            _state["pending"], _state["redeliver"] = [], None
            for sig in dict.fromkeys(again):
                signal.raise_signal(sig)  # now handled as it would have been without the deferral


def check_interrupt() -> None:
    """Act on a signal recorded by :func:`signals_deferred`: call its handler (which usually raises), or raise
    :class:`Interrupted` for a default action (the signal is delivered again when the block ends)."""
    pending = _state["pending"]
    while pending:
        signum = pending.pop(0)
        prev = _state["previous"].get(signum, signal.default_int_handler)
        if callable(prev):
            prev(signum, None)
        elif prev == signal.SIG_DFL:
            pending.clear()
            _state["redeliver"] = signum
            raise Interrupted(signum)


def _pid_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    except OSError:
        return True
    try:  # a zombie (killed, not yet reaped) writes nothing any more
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def remove_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Remove the stale temporary files of the target ``path`` (see the module docstring); returns them."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    prefix = f".{path.name}.tmp-"
    removed = []
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return removed
    now = time.time()
    for e in entries:
        if not e.name.startswith(prefix):
            continue
        rest = e.name[len(prefix) :]
        m = re.fullmatch(r"(\d+)-[A-Za-z0-9_]+", rest)
        try:
            if m:
                stale = not _pid_running(int(m.group(1)))
            elif re.fullmatch(r"[A-Za-z0-9_]+", rest):
                stale = now - e.stat(follow_symlinks=False).st_mtime > STALE_SECONDS
            else:
                continue  # another target's temporary file (a target whose name extends this one's)
            if stale and e.is_file(follow_symlinks=False):
                os.unlink(e.path)
                removed.append(Path(e.path))
        except OSError:
            continue
    return removed


def _test_pause() -> None:
    seconds = float(os.environ.get(PAUSE_ENV, "0") or 0)
    end = time.monotonic() + seconds
    while time.monotonic() < end and not _state["pending"]:
        time.sleep(min(0.02, max(end - time.monotonic(), 0.0)))


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``, on error removed.

    SIGINT and SIGTERM are deferred while the block runs (:func:`signals_deferred`) and abort the write at the
    end of the block; stale temporary files of ``path`` are removed first (:func:`remove_stale_temps`).
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path)
    with signals_deferred():
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-{os.getpid()}-", dir=parent)
        os.close(fd)
        try:
            yield Path(tmp)
            check_interrupt()
            if os.environ.get(PAUSE_ENV):
                _test_pause()
                check_interrupt()
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the permissions open() would
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike) -> Iterator[TextIO]:
    """Yield a text file open for writing (``newline=""``) that becomes ``path`` when the block completes."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_open(path) as f:
        f.write(text)
