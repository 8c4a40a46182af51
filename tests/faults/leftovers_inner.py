"""Not collected on its own (the name does not start with test_): test_no_leftovers.py runs it in a
pytest of its own and kills that pytest. It starts what a real test session starts — a daemon in
the middle of a run, a router, and where namespaces can be made a lab host with a process in it
that ignores SIGTERM — says so on the outer test's datagram socket, and waits to be killed."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from piezod.testing import tied_popen

from .harness import free_port

BIN = Path(sys.executable).parent
STUBBORN = ("import signal, sys\n"
            "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
            "print('up', flush=True)\n"
            "signal.pause()\n")


def test_holds_a_daemon_a_router_and_a_namespace_until_killed(fault_daemon, tmp_path):
    d = fault_daemon()
    d.run({"kind": "sine", "amplitude_nm": 50.0, "frequency_hz": 5.0, "duration_s": 600.0})
    d.wait_output_live()
    config = tmp_path / "router.json5"
    config.write_text(json.dumps({"mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{free_port()}"]},
                                  "scouting": {"multicast": {"enabled": False}}}))
    router = tied_popen([str(BIN / "piezod-router"), str(config)], own_group=True, stdout=subprocess.PIPE,
                        stderr=subprocess.STDOUT, text=True)
    line = router.stdout.readline()
    assert "routing on" in line, line
    held = {"test_process": os.getpid(), "daemon": d.proc.pid, "loop": d.loop_pid(), "router": router.pid}
    namespaces = []
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "multihost"))
    from netns import Lab

    if Lab.unavailable() is None:
        lab = Lab()  # never closed: the kill comes first
        lab.add_host("h")
        p = lab.popen("h", [sys.executable, "-c", STUBBORN], stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "up"
        held["in_namespace"] = p.pid
        namespaces = [lab.switch, lab.ns("h")]
    ready = {"pids": held, "namespaces": namespaces, "state_file": str(d.state_file),
             "reaper": int(os.environ["PIEZOD_REAPER_PID"]), "registry": os.environ["PIEZOD_REAPER"]}
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.sendto(json.dumps(ready).encode(), os.environ["PIEZOD_LEFTOVERS_SOCKET"])
    # wait for the kill (no condition to poll: nothing here is meant to end); a bound, should it not come
    threading.Event().wait(600.0)
    pytest.fail("not killed within 600 s")
