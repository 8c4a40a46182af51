"""The disk under ``runs/``: free space, a guard that stops recording before the disk is full, and
the error a failed or refused write raises.

A recording is ~211 bytes per sample (2 MB/s at 10 kHz), so the logger's pass (0.5 s) adds ~1 MB:
checking the free space once a pass (one ``statvfs``, a few µs) against a margin of
``DEFAULT_MIN_FREE_BYTES`` stops recording long before a write can meet a full disk. What happens
when a write meets it all the same (Rerun's file sink on its native thread) is in docs/runlog.md.
"""

from __future__ import annotations

import errno as _errno
import os
from pathlib import Path

from piezod.errors import PiezodError

DEFAULT_MIN_FREE_BYTES = 256_000_000  # rerun.min_free_mb's default (256 MB)


class RecordingError(PiezodError, OSError):
    """A recording or the run index could not be written, or writing was refused (disk full, I/O
    error, free space below the minimum). ``errno`` is the OS error's (ENOSPC, EIO, …) or ENOSPC for
    a refusal by the free-space guard; ``filename`` the file; the message says which constraint."""

    def __init__(self, path: str | Path, message: str, errno: int | None = None) -> None:
        super().__init__(errno if errno is not None else 0, message, str(path))
        self.message = message

    def __str__(self) -> str:
        code = f" [{_errno.errorcode.get(self.errno, self.errno)}]" if self.errno else ""
        return f"{self.filename}: {self.message}{code}"


def disk_free_bytes(path: str | Path) -> int:
    """Bytes an unprivileged process can still write on the file system holding ``path`` (a file
    or a directory; the nearest existing parent is used). One ``statvfs`` call."""
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    st = os.statvfs(p)
    return int(st.f_bavail) * int(st.f_frsize)


class DiskGuard:
    """Say whether there is room to go on recording under ``path``: at least ``min_free_bytes``
    free. ``check()`` raises :class:`RecordingError` (errno ENOSPC) when there is not; ``ok()``
    answers without raising; ``min_free_bytes = 0`` never refuses. ``last_free_bytes`` is what the
    last call saw."""

    def __init__(self, path: str | Path, min_free_bytes: int = DEFAULT_MIN_FREE_BYTES) -> None:
        if min_free_bytes < 0:
            raise ValueError(f"min_free_bytes = {min_free_bytes} must be ≥ 0")
        self.path = Path(path)
        self.min_free_bytes = int(min_free_bytes)
        self.last_free_bytes: int | None = None

    def ok(self) -> bool:
        if self.min_free_bytes == 0:
            return True
        self.last_free_bytes = disk_free_bytes(self.path)
        return self.last_free_bytes >= self.min_free_bytes

    def why(self) -> str:
        free = self.last_free_bytes if self.last_free_bytes is not None else disk_free_bytes(self.path)
        return (f"{free / 1e6:.0f} MB free, below the minimum of {self.min_free_bytes / 1e6:.0f} MB "
                f"(min_free_bytes = {self.min_free_bytes})")

    def check(self) -> None:
        if not self.ok():
            raise RecordingError(self.path, f"recording refused: {self.why()}", _errno.ENOSPC)


def fit_path(rrd: str | Path) -> Path:
    """A calibration run's companion recording of its fitted model (``piezod.runlog.recorder
    .write_fitted``): ``<run_id>.fit.rrd`` beside ``<run_id>.rrd``."""
    return Path(rrd).with_suffix(".fit.rrd")
