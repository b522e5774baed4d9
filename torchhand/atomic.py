"""Atomic writes: a file the user asked for is either written whole or not touched.

The package's one atomic writer. :func:`atomic_path` yields a temporary path ``.NAME.tmp-XXXXXXXX`` beside the
target (missing folders are created) and renames it onto the target when the block completes; on any error,
Ctrl-C included, the temporary file is removed and an existing target is left as it was. The file ends up
with the permissions ``open()`` would give it. :func:`atomic_open` and :func:`atomic_write_text` are its text
forms (flushed and synced before the rename); HDF5 files use it through :func:`torchhand.data.hdf5.write_file`,
figures through :func:`torchhand.viz.save_figure`.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

__all__ = ["atomic_path", "atomic_open", "atomic_write_text"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``, on error removed."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=parent)
    os.close(fd)
    try:
        yield Path(tmp)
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
