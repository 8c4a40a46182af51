"""A test session killed in the middle leaves nothing running (tests/reaper.py). A real pytest runs
leftovers_inner.py: a daemon in the middle of a run, a router, and (root with iproute2) a lab
namespace with a process in it that ignores SIGTERM. Once they are up (the inner test says so on
a datagram socket) that pytest is killed — by SIGKILL to it alone, or, under xdist, by SIGTERM to
its whole process group as ``timeout`` does to ``make test`` — and within a bounded wait none of
those processes is alive, the namespaces are gone, the daemon's output register reads the safe
voltage (the loop went safe by itself: a SIGKILLed loop would leave the run's last voltage), the
inner session's reaper has finished and removed its registry, and it had no process left to
signal (every one died of its death signal; the reaper removed the namespaces, which nothing
else can)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from piezod.testing import start_time, tied_popen

ROOT = Path(__file__).resolve().parents[2]
INNER = Path(__file__).with_name("leftovers_inner.py")
READY_TIMEOUT_S = 180.0
GONE_TIMEOUT_S = 30.0  # the reaper's grace (5 s) and kill wait, and the machine being busy


def netns_names() -> set[str]:
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=30)
    return {line.split()[0] for line in r.stdout.splitlines() if line.split()} if r.returncode == 0 else set()


def running(pids: dict[str, int], started: dict[str, int | None]) -> dict[str, int]:
    """Those still alive (the same process: its start time unchanged; a zombie is not alive)."""
    return {k: p for k, p in pids.items() if started[k] is not None and start_time(p) == started[k]}


@pytest.mark.parametrize("how", ["sigkill", "xdist_sigterm_to_group"])
def test_a_killed_pytest_leaves_no_process_and_no_namespace(tmp_path, how):
    from piezod_sim import read_state

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "ready"))
    argv = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--basetemp={tmp_path / 'inner'}",
            str(INNER)]
    argv += ["-n", "1"] if how == "xdist_sigterm_to_group" else ["-p", "no:xdist"]
    log_path = tmp_path / "inner.log"
    env = {**os.environ, "PIEZOD_LEFTOVERS_SOCKET": str(tmp_path / "ready")}
    with log_path.open("w") as log:
        inner = tied_popen(argv, cwd=ROOT, env=env, own_group=True, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while True:
            sock.settimeout(max(0.01, min(1.0, deadline - time.monotonic())))
            try:
                ready = json.loads(sock.recv(65536))
                break
            except TimeoutError:
                pass
            assert inner.poll() is None, f"the inner pytest ended ({inner.returncode}):\n{log_path.read_text()}"
            assert time.monotonic() < deadline, f"not ready in {READY_TIMEOUT_S} s:\n{log_path.read_text()}"
        pids = {**ready["pids"], "reaper": ready["reaper"], "pytest": inner.pid}
        started = {k: start_time(p) for k, p in pids.items()}
        assert all(started.values()), (started, log_path.read_text())
        assert not ready["namespaces"] or set(ready["namespaces"]) <= netns_names()
        if how == "sigkill":
            os.kill(inner.pid, signal.SIGKILL)
        else:
            assert ready["pids"]["test_process"] != inner.pid  # the test ran in an xdist worker
            os.killpg(inner.pid, signal.SIGTERM)
        inner.wait(timeout=30)
        deadline = time.monotonic() + GONE_TIMEOUT_S
        while (left := running(pids, started)) or set(ready["namespaces"]) & netns_names() \
                or Path(ready["registry"]).exists():
            assert time.monotonic() < deadline, (
                f"{GONE_TIMEOUT_S} s after the kill: alive {left}, namespaces "
                f"{set(ready['namespaces']) & netns_names()}, registry left: {Path(ready['registry']).exists()}\n"
                f"{log_path.read_text()[-3000:]}")
            time.sleep(0.05)  # polling other processes' exits, with the deadline above
        assert read_state(ready["state_file"])["voltage_v"] == 0.0  # the loop drove the output safe itself
        # every process died of its death signal (or, the loop, by its own check): none was left
        # for the reaper to signal; it removed the namespaces, which nothing else can
        # (no summary at all: it found nothing left, every process gone before it looked)
        summary = [line for line in log_path.read_text().splitlines() if line.startswith("piezod test reaper:")]
        assert all(line.startswith("piezod test reaper: 0 processes signalled, ") for line in summary), summary
        if ready["namespaces"]:
            assert "in_namespace" in pids
            assert len(summary) == 1 and f"{len(ready['namespaces'])} network namespaces removed" in summary[0], summary
    finally:
        sock.close()
        if inner.poll() is None:
            os.killpg(inner.pid, signal.SIGKILL)
            inner.wait()
