"""Writes that fail on a full disk with an OSError (exit 8, one line), not SIGBUS or a traceback.

A write through a memory map into a sparse file that the disk cannot back kills the process
with SIGBUS, and torch.save reports a failed write as a RuntimeError; both are turned into
OSErrors here, raised before (or instead of) the damage.
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path
from typing import Any, BinaryIO

from pipeline.core.workspace import atomic_path

FILL_BLOCK = 1 << 20
LOW_SPACE = 16 << 20  # free bytes under which a failed write is read as a full disk


def preallocate(path: Path) -> None:
    """Reserve every block of a file about to be memory-mapped, so ENOSPC is raised here.

    A filesystem without fallocate gets its holes written with zeros (the same content).
    """
    size = path.stat().st_size
    with open(path, "r+b") as fh:
        try:
            os.posix_fallocate(fh.fileno(), 0, size)
        except OSError as exc:
            if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                raise OSError(exc.errno, os.strerror(exc.errno), str(path)) from None
            _fill_holes(fh, size)


def _fill_holes(fh: BinaryIO, size: int) -> None:
    """Write every block back as read (holes read as zeros): the same bytes, all allocated."""
    for start in range(0, size, FILL_BLOCK):
        fh.seek(start)
        data = fh.read(FILL_BLOCK)
        fh.seek(start)
        fh.write(data)
    fh.flush()
    os.fsync(fh.fileno())


def save_torch(obj: Any, path: Path) -> None:
    """torch.save through a temporary file and a rename; a failed write is an OSError."""
    import torch

    with atomic_path(path) as tmp:
        try:
            torch.save(obj, tmp)
        except RuntimeError as exc:  # torch's "file write failed" from its C++ writer
            raise write_failure(tmp, exc) from None


def write_failure(path: Path, exc: Exception) -> OSError:
    """The OSError for a write a library reported otherwise: ENOSPC when the disk is full."""
    free = shutil.disk_usage(path.parent).free
    if free < LOW_SPACE:
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return OSError(errno.EIO, f"writing failed ({first[:200]})", str(path))
