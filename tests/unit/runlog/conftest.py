"""Fixtures of the run-log tests: real recordings from a SIGKILLed child, a small real tmpfs."""

from __future__ import annotations

import os
import subprocess

import pytest

from .helpers import BYTES_PER_SAMPLE, Killed, record_and_kill


@pytest.fixture(scope="session")
def killed_small(tmp_path_factory) -> Killed:
    """~4 MB: 20 000 samples, killed after its last flush."""
    return record_and_kill(tmp_path_factory.mktemp("small") / "x-small.rrd", 20_000, seed=1)


@pytest.fixture(scope="session")
def killed_large(tmp_path_factory):
    """~400 MB: large enough that a repair holding the file in memory would show in its RSS."""
    killed = record_and_kill(tmp_path_factory.mktemp("large") / "x-large.rrd", 400_000_000 // BYTES_PER_SAMPLE, seed=2)
    yield killed
    killed.path.unlink(missing_ok=True)  # pytest keeps the temporary directories of its last runs


@pytest.fixture
def scratch(tmp_path):
    """tmp_path, its recordings deleted afterwards (no copies of the large file left behind)."""
    yield tmp_path
    for p in tmp_path.rglob("*.rrd*"):
        p.unlink(missing_ok=True)


@pytest.fixture
def small_tmpfs(tmp_path):
    """A real 8 MB file system (tmpfs) to fill up: needs root (mount)."""
    if os.geteuid() != 0:
        pytest.skip("a real full disk needs root: the test mounts an 8 MB tmpfs (not run as root here)")
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (root, but: {r.stderr.strip()})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)
