"""A real full disk for the integration tests: a small tmpfs (root: mount) and a filler."""

from __future__ import annotations

import contextlib
import os
import subprocess
import threading
import time
from pathlib import Path

import pytest


@contextlib.contextmanager
def small_tmpfs(where: Path, size_mb: int = 16):
    """A real ``size_mb`` MB file system at ``where/tmpfs``; skips without root or mount."""
    if os.geteuid() != 0:
        pytest.skip("a real full disk needs root: the test mounts a tmpfs")
    mnt = where / "tmpfs"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(mnt)], capture_output=True,
                       text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def fill(mnt: Path) -> Path:
    """Write zeros until the file system is full (ENOSPC); returns the filler."""
    path = Path(mnt) / "filler"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        for size in (1 << 20, 1 << 16, 1 << 12, 1):
            block = b"\0" * size
            with contextlib.suppress(OSError):
                while os.write(fd, block) == size:
                    pass
    finally:
        os.close(fd)
    st = os.statvfs(mnt)
    assert st.f_bavail * st.f_frsize < 4096, "the tmpfs is not full"
    return path


def poll(fn, what: str, timeout_s: float = 30.0, period_s: float = 0.05):
    """fn() until it returns something truthy, with a deadline (a condition on the daemon's state
    or its files, not a fixed sleep); returns that value."""
    deadline, wake = time.monotonic() + timeout_s, threading.Event()
    while not (got := fn()):
        assert time.monotonic() < deadline, f"no {what} within {timeout_s:g} s"
        wake.wait(period_s)
    return got
