"""The CLIs' thread defaults (piezod/cli/__init__.py, docs/identify.md#threads): a process started
from any CLI of piezod has one OpenBLAS thread and OpenMP threads that sleep, unless its
environment says otherwise. Each case is a fresh interpreter with the two variables removed (or
set), counting its own threads once numpy is loaded."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

VARS = ("OPENBLAS_NUM_THREADS", "OMP_WAIT_POLICY")
PROBE = ("import {mod}, os; print(len(os.listdir('/proc/self/task')), os.environ.get('OPENBLAS_NUM_THREADS'), "
         "os.environ.get('OMP_WAIT_POLICY'))")


def probe(mod: str, **env: str) -> tuple[int, str | None, str | None]:
    clean = {k: v for k, v in os.environ.items() if k not in VARS}
    out = subprocess.run([sys.executable, "-c", PROBE.format(mod=mod)], env={**clean, **env}, capture_output=True,
                         text=True, timeout=120, check=True).stdout.split()
    return int(out[0]), (None if out[1] == "None" else out[1]), (None if out[2] == "None" else out[2])


@pytest.mark.parametrize("cli", ["piezod.cli.piezod", "piezod.cli.piezocal", "piezod.cli.piezoctl"])
def test_every_cli_loads_numpy_with_one_blas_thread(cli):
    assert probe(cli) == (1, "1", "PASSIVE")


def test_numpy_alone_would_start_a_blas_thread_per_core():
    """The case the default is for (and the probe's own check: it does see OpenBLAS's threads)."""
    cores = len(os.sched_getaffinity(0))
    if cores < 2:
        pytest.skip("one core: OpenBLAS starts no thread of its own")
    assert probe("numpy")[0] == min(cores, 64)


def test_the_environment_still_decides():
    threads, blas, wait = probe("piezod.cli.piezocal", OPENBLAS_NUM_THREADS="2", OMP_WAIT_POLICY="ACTIVE")
    assert (blas, wait) == ("2", "ACTIVE")
    if len(os.sched_getaffinity(0)) > 1:  # numpy's OpenBLAS and scipy's each start one more
        assert threads > 1
