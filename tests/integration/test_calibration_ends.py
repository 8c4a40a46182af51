"""A calibration ends in an event whatever ends it (docs/calibration.md#how-a-calibration-ends),
and ``piezoctl calibrate`` returns at once with the reason: SIGTERM to the daemon while the worker
identifies, the worker's death, a fault during the excitation, a full disk. Real daemon, real
worker process, real signals. A calibration's recording loads with ``piezod.runs.load``."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from piezod import runs as piezod_runs
from piezod.client import Client
from piezod.testing import tied_popen

from .conftest import RunningDaemon
from .disk import fill, poll, small_tmpfs

PIEZOCTL = Path(sys.executable).parent / "piezoctl"
STARVED_OK = {"safety": {"max_gap_s": 2.0}, "supervision": {"loop_dead_s": 10.0}}
SMALL = {"points": 200, "cycles": 1}  # ~0.4 s of excitation at the default 1 kHz
END = ("calibration_done", "calibration_rejected", "calibration_failed", "calibration_cancelled")


def piezoctl_calibrate(d: RunningDaemon) -> subprocess.Popen:
    return tied_popen([str(PIEZOCTL), "--axis", d.axis, "--connect", d.endpoint, "--json", "calibrate",
                       "--points", str(SMALL["points"]), "--cycles", str(SMALL["cycles"])],
                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def until(events: queue.Queue, pred, timeout_s: float = 90.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        ev = events.get(timeout=max(deadline - time.monotonic(), 0.01))
        if pred(ev):
            return ev


def identifying(run_id: str | None = None):
    return lambda e: (e["kind"] == "calibration" and e.get("phase") == "identifying"
                      and (run_id is None or e["run_id"] == run_id))


def worker_pid(daemon_pid: int, loop_pid: int) -> int:
    """The calibration worker: the daemon's child that is neither the loop nor multiprocessing's tracker."""
    kids = [k for task in Path(f"/proc/{daemon_pid}/task").iterdir()  # children are per thread
            for k in (task / "children").read_text().split()]
    for pid in map(int, kids):
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        if pid != loop_pid and "resource_tracker" not in cmd and "multiprocessing" in cmd:
            return pid
    raise AssertionError(f"no calibration worker among {kids}")


def test_sigterm_while_identifying_ends_the_calibration_with_an_event_and_piezoctl_returns_at_once():
    d = RunningDaemon(STARVED_OK)
    try:
        events: queue.Queue = queue.Queue()
        with Client(d.axis, connect=[d.endpoint]) as c:
            c.on_events(events.put)
            ctl = piezoctl_calibrate(d)
            ev = until(events, identifying())
            d.proc.send_signal(signal.SIGTERM)
            end = until(events, lambda e: e["kind"] in END and e["run_id"] == ev["run_id"])
        assert end["kind"] == "calibration_cancelled" and "shutting down" in end["text"], end
        out, err = ctl.communicate(timeout=30)  # it returns on the event, not on a timeout
        assert ctl.returncode == 1, err
        assert json.loads(out)["kind"] == "calibration_cancelled"
        assert d.proc.wait(timeout=30) == 0
        assert d.output()["voltage_v"] == 0.0
    finally:
        d.close()


def test_the_workers_death_is_a_failed_calibration_and_the_axis_stays_up():
    d = RunningDaemon(STARVED_OK)
    try:
        events: queue.Queue = queue.Queue()
        with Client(d.axis, connect=[d.endpoint]) as c:
            c.on_events(events.put)
            acc = c.calibrate(**SMALL)
            until(events, identifying(acc["run_id"]))
            st = c.status()
            os.kill(worker_pid(st["pid"], st["loop"]["pid"]), signal.SIGKILL)
            end = until(events, lambda e: e["kind"] in END and e["run_id"] == acc["run_id"])
            assert end["kind"] == "calibration_failed" and "exit code -9" in end["text"], end
            st = c.status()
            assert st["calibration"] is None and st["fault"] is None and st["loop"]["alive"]
            # the excitation's recording reads back: its reference is the voltage it played
            table = piezod_runs.load(acc["run_id"], index=c.runs())
            meta = piezod_runs.properties(table)
            assert meta["reference"] == "voltage_v" and meta["trajectory"]["kind"] == "calibration"
            v = table.column("voltage_v").to_numpy()
            lo, hi = meta["trajectory"]["range_v"]
            # the whole excitation is there, to its last tick (a busy machine misses ticks: fewer rows)
            t = table.column("t_s").to_numpy()
            assert t[-1] >= acc["duration_s"] - 2e-3, (t[-1], acc["duration_s"])
            assert np.all((v >= lo - 1e-9) & (v <= hi + 1e-9))
            assert np.ptp(v) > 0.9 * (hi - lo)  # the excitation swept the range
    finally:
        d.close()


def test_a_fault_during_the_excitation_is_a_failed_calibration():
    d = RunningDaemon(STARVED_OK)
    try:
        events: queue.Queue = queue.Queue()
        with Client(d.axis, connect=[d.endpoint]) as c:
            c.on_events(events.put)
            acc = c.calibrate(cycles=5, points=2000)  # long enough to be interrupted
            until(events, lambda e: e["kind"] == "run_started" and e["run_id"] == acc["run_id"])
            c.estop()
            end = until(events, lambda e: e["kind"] in END and e["run_id"] == acc["run_id"])
        assert end["kind"] == "calibration_failed" and "did not finish" in end["text"], end
        assert "estop" in end["text"]
    finally:
        d.close()


def test_a_disk_full_during_the_excitation_is_a_failed_calibration(tmp_path):
    with small_tmpfs(tmp_path, 16) as mnt:
        d = RunningDaemon({**STARVED_OK, "runs_dir": str(mnt), "rerun": {"min_free_mb": 1, "flush_s": 0.2}})
        try:
            events: queue.Queue = queue.Queue()
            with Client(d.axis, connect=[d.endpoint]) as c:
                c.on_events(events.put)
                acc = c.calibrate(cycles=3, points=4000)  # 47 s at 1 kHz: the disk fills long before its end
                assert acc["duration_s"] > 40
                until(events, lambda e: e["kind"] == "run_started" and e["run_id"] == acc["run_id"])
                rrd = Path(acc["file"])
                poll(lambda: rrd.is_file() and rrd.stat().st_size > 100_000, "the excitation's first samples on disk")
                fill(mnt)
                seen: list[dict] = []
                end = until(events, lambda e: seen.append(e) or (e["kind"] in END and e["run_id"] == acc["run_id"]))
                assert end["kind"] == "calibration_failed" and "recording is not complete" in end["text"], end
                assert "the excitation was stopped there" in end["text"], end
                st = c.status()
                assert st["calibration"] is None
                # stopped at once, not played on for its 47 s with nothing recorded: the run ended by
                # the stop, the loop's clock far short of the excitation's end
                ended = [e for e in seen if e.get("run_id") == acc["run_id"] and e["kind"].startswith("run_")
                         and e["kind"] != "run_started"]
                assert ended and ended[-1]["kind"] != "run_finished", ended
                assert st["loop"]["ticks"] / 10_000 < 0.5 * acc["duration_s"], st["loop"]
                warned = [e["text"] for e in seen if e["kind"] == "warning" and e.get("run_id") == acc["run_id"]]
                assert any("the calibration stops its excitation" in w for w in warned), warned
                assert st["state"] in ("holding", "idle", "stopping"), st["state"]
        finally:
            d.close()
