"""One daemon per axis: the axis lock (docs/daemon.md)."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from piezod.errors import PiezodError


class AxisLockError(PiezodError, RuntimeError):
    """Another daemon holds this axis (the message names its pid), or the runs directory is unusable."""


class AxisLock:
    """One daemon per axis and runs directory: an exclusive flock on ``<runs_dir>/<axis>/piezod.lock``
    holding the owner's pid, taken before the driver is opened; the kernel drops it when the
    process ends, however it ends."""

    def __init__(self, runs_dir: str, axis: str) -> None:
        self.path = Path(runs_dir) / axis / "piezod.lock"
        self.fd: int | None = None

    def acquire(self) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise AxisLockError(f"runs_dir: cannot create {self.path}: {exc.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise AxisLockError(f"axis {self.path.parent.name!r} is already driven by piezod pid {owner} "
                                f"(lock {self.path}); stop it first or use another axis name") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
