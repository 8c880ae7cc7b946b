"""Atomic file output: every file hzd-pin writes appears whole or not at all.

The data go to a temporary file in the destination's directory, are flushed to disk and
moved onto the destination with ``os.replace``: a reader sees the old file or the new one,
never a partial file, and an exception (or an interrupt) leaves the destination as it was
and no temporary file behind.  The directory must exist (nothing is created silently).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from .errors import OutputError

__all__ = ["atomic_path", "atomic_open", "check_output_path", "NEW_FILE_MODE"]

NEW_FILE_MODE = 0o666  # before the umask, like open(): a new file is readable by others


def _mode_for(path: Path) -> int:
    """Keep the permissions of a file being replaced; a new one gets NEW_FILE_MODE & ~umask."""
    if path.exists():
        return path.stat().st_mode & 0o777
    umask = os.umask(0)
    os.umask(umask)
    return NEW_FILE_MODE & ~umask


def check_output_path(path) -> Path:
    """``path`` as a Path if a file can be written there: its directory exists and it is not a
    directory itself (else :class:`OutputError`).  Commands call it before any work."""
    path = Path(path)
    if not path.parent.is_dir():
        raise OutputError(f"cannot write {path}: directory {path.parent} does not exist")
    if path.is_dir():
        raise OutputError(f"cannot write {path}: it is a directory")
    return path


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path next to ``path``; on success move it onto ``path``.

    For writers that take a file name (``Figure.savefig``).  Raises :class:`OutputError`
    when the directory does not exist or ``path`` is a directory.
    """
    path = check_output_path(path)
    mode = _mode_for(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_open(path, binary: bool = False):
    """Yield an open file (UTF-8 text with ``\\n`` newlines, or ``binary``) that replaces
    ``path`` when the block succeeds; see :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") if binary else open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
