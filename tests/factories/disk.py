"""A full disk for tests: a 2 MiB tmpfs filled up where mounting works, else an injected ENOSPC.

`FullDisk.mount(folder)` mounts the small filesystem on folder (root only; unmounted by
`close`). `fill(leave)` then fills it to `leave` free bytes. Where no tmpfs can be mounted,
`mounted` is False and the caller injects the ENOSPC its code would see instead.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
from pathlib import Path

SIZE = "2m"
CHUNK = 1 << 12


class FullDisk:
    """A small filesystem on one folder, or the note that none could be mounted."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.mounted = False
        if os.geteuid() == 0 and shutil.which("mount"):
            done = subprocess.run(
                ["mount", "-t", "tmpfs", "-o", f"size={SIZE}", "tmpfs", str(folder)],
                capture_output=True,
                timeout=10,
            )
            self.mounted = done.returncode == 0

    def fill(self, leave: int = 0) -> None:
        """Write a filler file until the disk is full, then give back `leave` bytes."""
        filler = self.folder / ".filler"
        with open(filler, "ab", buffering=0) as fh:
            try:
                while True:
                    fh.write(b"\0" * CHUNK)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
        if leave:
            os.truncate(filler, max(0, filler.stat().st_size - leave))

    def close(self) -> None:
        """Unmount (lazily if a test still holds a file open on it)."""
        if self.mounted:
            done = subprocess.run(["umount", str(self.folder)], capture_output=True, timeout=10)
            if done.returncode:
                subprocess.run(["umount", "-l", str(self.folder)], check=True, timeout=10)
            self.mounted = False
