"""``piezoctl replay --web`` as a real process: it serves the run's files and Rerun's viewer page on
127.0.0.1, sits idle while it waits for a browser (Rerun's own file server spins a core:
piezod/runlog/webview.py), and a SIGTERM — how the panel ends it — ends it and its viewer."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from piezod.runlog.index import RunIndex
from piezod.testing import free_port, tied_popen

PIEZOCTL = Path(sys.executable).parent / "piezoctl"
IDLE_WINDOW_S = 2.0
# CPU [s] the whole process tree may use in the window while idle: Rerun's gRPC file server took
# ~2 s of CPU in such a window (one core, all of it); idle, piezoctl and the viewer's page server
# take a few ms. Far from both, so a loaded machine moves neither across it.
IDLE_CPU_LIMIT_S = 0.5


def tree(pid: int) -> list[int]:
    """pid and its descendants (/proc/PID/task/TID/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for tid in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{tid}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except (FileNotFoundError, ProcessLookupError):
            pass
    return out


def cpu_s(pids: list[int]) -> float:
    total = 0.0
    for p in pids:
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (FileNotFoundError, ProcessLookupError):
            pass
    return total


def start_replay(tmp_path: Path, run_id: str):
    """``piezoctl replay --web`` of a small recorded run: (process, rrd, web port, data port, log)."""
    index = RunIndex(tmp_path / "runs", "x")
    index.started(run_id, "x", {"kind": "square"}, 0.1, {})
    rrd = index.rrd_path(run_id)
    rrd.write_bytes(b"RRF2" + os.urandom(4096))
    web, data = free_port(), free_port()
    log = tmp_path / "replay.log"
    proc = tied_popen([str(PIEZOCTL), "replay", run_id, "--runs-dir", str(tmp_path / "runs"), "--web",
                       "--web-port", str(web), "--data-port", str(data)],
                      own_group=True, stdout=open(os.devnull, "w"), stderr=log.open("w"))
    return proc, rrd, web, data, log


def wait_page(proc, web: int, log: Path) -> None:
    deadline = time.monotonic() + 60
    while True:
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=5).read()
            return
        except OSError:
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)


def test_replay_web_serves_the_run_idles_and_ends_with_its_viewer_on_sigterm(tmp_path):
    proc, rrd, web, data, log = start_replay(tmp_path, "x-20261224T090000-0001")
    try:
        deadline = time.monotonic() + 60
        while not re.search(r"on (http://\S+) \(Ctrl-C ends it\)", log.read_text()):
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)
        url = re.search(r"on (http://\S+) \(Ctrl-C ends it\)", log.read_text()).group(1)
        while True:  # the viewer's page server is a child that starts after the line is printed
            try:
                page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=5).read()
                break
            except OSError:
                assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
                time.sleep(0.05)
        assert b"<html" in page.lower()
        assert url == f"http://127.0.0.1:{web}/?url=http%3A%2F%2F127.0.0.1%3A{data}%2F{rrd.name}"
        assert urllib.request.urlopen(f"http://127.0.0.1:{data}/{rrd.name}", timeout=5).read() == rrd.read_bytes()
        pids = tree(proc.pid)
        assert len(pids) >= 2, pids  # piezoctl and the viewer's page server
        before = cpu_s(pids)
        time.sleep(IDLE_WINDOW_S)  # the window observed, not a wait for something
        used = cpu_s(pids) - before
        assert used < IDLE_CPU_LIMIT_S, f"{used:.2f} s of CPU in {IDLE_WINDOW_S} s idle"
        os.kill(proc.pid, signal.SIGTERM)  # the panel's stop
        assert proc.wait(timeout=30) == 0, log.read_text()
        for p in pids[1:]:  # the viewer ended with it (or is a zombie no longer running)
            try:
                with open(f"/proc/{p}/stat") as f:
                    assert f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X"), p
            except FileNotFoundError:
                pass
        assert "Traceback" not in log.read_text()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_a_data_port_already_taken_is_said_with_the_port_and_exit_1(tmp_path):
    index = RunIndex(tmp_path / "runs", "x")
    run_id = "x-20261224T090000-0002"
    index.started(run_id, "x", {"kind": "square"}, 0.1, {})
    index.rrd_path(run_id).write_bytes(b"RRF2")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = tied_popen([str(PIEZOCTL), "replay", run_id, "--runs-dir", str(tmp_path / "runs"), "--web",
                           "--web-port", str(free_port()), "--data-port", str(port)],
                          stdout=open(os.devnull, "w"), stderr=(tmp_path / "err").open("w"))
        assert proc.wait(timeout=60) == 1
    err = (tmp_path / "err").read_text()
    assert "cannot serve the web viewer" in err and f"--data-port {port}" in err and "Traceback" not in err


def running(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except (FileNotFoundError, ProcessLookupError):
        return False


def test_a_replay_killed_with_sigkill_takes_its_viewer_with_it(tmp_path):
    """kill -9 of piezoctl (no handler runs): the viewer's page server gets its death signal."""
    proc, _, web, _, log = start_replay(tmp_path, "x-20261224T090000-0003")
    try:
        wait_page(proc, web, log)
        kids = tree(proc.pid)[1:]
        assert kids, "no viewer child"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 30
        while any(running(k) for k in kids):
            assert time.monotonic() < deadline, f"the viewer {kids} outlived piezoctl"
            time.sleep(0.05)
        with pytest.raises(OSError):
            urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
