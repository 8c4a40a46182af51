"""Helpers of the run-log tests: record in a child process and SIGKILL it after a flush (what a
killed daemon leaves: no footer); copy a recording; fill a file system."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from piezod.testing import tied_popen, tied_run

CHILD = Path(__file__).with_name("record_child.py")
BYTES_PER_SAMPLE = 211  # measured (README "Run recordings"); used only to size the files


@dataclass
class Killed:
    path: Path
    ticks: int  # ticks recorded and flushed before the kill
    flushed_bytes: int


def record_and_kill(path: Path, n_samples: int, seed: int = 0) -> Killed:
    """Record ``n_samples`` in a child, wait for its last flush (a pipe message), SIGKILL it."""
    proc = tied_popen([sys.executable, str(CHILD), str(path), str(n_samples), str(seed)],
                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if line.startswith("done"):
                _, ticks, nbytes = line.split()
                break
        else:
            raise AssertionError(f"the recording child ended before its last flush (exit {proc.wait()})")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    return Killed(path, int(ticks), int(nbytes))


def record_and_close(path: Path, n_samples: int, seed: int = 0) -> int:
    """Record ``n_samples`` in a child that closes the recording (footer written); returns the ticks."""
    out = tied_run([sys.executable, str(CHILD), str(path), str(n_samples), str(seed), "--close"],
                   capture_output=True, text=True, check=True, timeout=300)
    return int(out.stdout.splitlines()[-1].split()[1])


def copy_to(src: Killed, dest_dir: Path, run_id: str | None = None) -> Path:
    dest = dest_dir / (f"{run_id}.rrd" if run_id else src.path.name)
    shutil.copyfile(src.path, dest)
    return dest


def fill(directory: Path) -> Path:
    """Fill the file system of ``directory`` to the last byte; returns the filler file."""
    filler = directory / "filler"
    with open(filler, "wb", buffering=0) as fh:
        for block in (b"\0" * 65_536, b"\0"):
            while True:
                try:
                    fh.write(block)
                except OSError:
                    break
    return filler
