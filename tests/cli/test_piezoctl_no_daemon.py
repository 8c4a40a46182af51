"""Every piezoctl subcommand that needs a daemon names a missing one as status does: ``no_daemon``,
exit 2, within the status timeout — never ``no_telemetry`` after the run's wait (issue 33)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

from piezod.testing import free_port, tied_run

PIEZOCTL = Path(sys.executable).parent / "piezoctl"
TIMEOUT_S = 2.0
# the process's own start (Python, zenoh) on a loaded machine, beyond the status timeout(s) it waits
SLACK_S = 20.0


@pytest.mark.parametrize("axis", [None, "x"], ids=["any-daemon", "named-axis"])
@pytest.mark.parametrize("argv", [["status"], ["run", "trapezoid", "--follow"], ["calibrate"], ["profile", "list"],
                                  ["export", "x-20261214T101010-0001", "--format", "csv", "--out", "OUT"]],
                         ids=["status", "run-follow", "calibrate", "profile", "export"])
def test_no_daemon_is_named_the_same_way(argv, axis, tmp_path):
    argv = [str(tmp_path / "out.csv") if a == "OUT" else a for a in argv]
    pick = ["--axis", axis] if axis else []
    t0 = time.monotonic()
    r = tied_run([str(PIEZOCTL), *pick, "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", str(TIMEOUT_S),
                  *argv], capture_output=True, text=True, timeout=120)
    took = time.monotonic() - t0
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert r.stderr.startswith("piezoctl: no_daemon: "), r.stderr
    assert "Traceback" not in r.stderr and "no_telemetry" not in r.stderr
    assert took < 2 * TIMEOUT_S + SLACK_S, took
