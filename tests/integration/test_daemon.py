"""The daemon as systemd runs it: a real piezod process, a real NOTIFY_SOCKET, real signals,
real Zenoh on loopback. Faults come from the simulated rig or from the envelope's own limits."""

import json
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from piezod.client import Client
from piezod.testing import tied_run

PIEZOD = Path(sys.executable).parent / "piezod"


def test_ready_watchdog_and_a_clean_sigterm(daemon_factory):
    d = daemon_factory(watchdog_usec=100_000)
    first = d.wait_notify("WATCHDOG=1", 5.0)
    d.wait_notify("WATCHDOG=1", 5.0, after=first)
    ready = [m.split("\n") for _, m in d.messages if "READY=1" in m.split("\n")]
    assert len(ready) == 1 and any(line.startswith("STATUS=idle") for line in ready[0]), ready
    assert d.terminate(timeout_s=10.0) == 0  # the 2 s goal: bench_faults (a busy machine is slower)
    final = d.output()
    assert final["voltage_v"] == 0.0  # the sim driver's own record of its last output
    assert "stopped: output at 0 V" in d.log_text()


def test_sigterm_during_a_run_brings_the_output_to_safe(daemon_factory):
    d = daemon_factory()
    r = d.get("run", {"schema": 1, "trajectory": {"kind": "trapezoid", "duration_s": 5.0}})
    assert r["ok"], r
    d.wait_event(lambda e: e["kind"] == "state" and e["to"] == "running")
    assert d.terminate(timeout_s=10.0) == 0  # the 2 s goal: bench_faults (a busy machine is slower)
    assert d.output()["voltage_v"] == 0.0


@pytest.mark.serial  # the watchdog's timing: a loop stalled on purpose, alone on the machine
def test_watchdog_stops_when_the_loop_stalls(daemon_factory):
    # WATCHDOG=1 every 50 ms while the loop ticks; the stalled loop is not killed while the test watches
    # (supervision.loop_dead_s: a busy machine can delay this test's own thread past the default)
    d = daemon_factory({"supervision": {"loop_dead_s": 30.0}}, watchdog_usec=100_000)
    loop_pid = d.status()["loop"]["pid"]
    d.wait_notify("WATCHDOG=1", 5.0)
    os.kill(loop_pid, signal.SIGSTOP)
    stopped = time.monotonic()
    try:
        # one more may come from ticks made between the last check and the stop
        try:
            last = d.wait_notify("WATCHDOG=1", 0.2, after=stopped)
        except AssertionError:
            last = stopped
        with pytest.raises(AssertionError, match="no 'WATCHDOG=1'"):
            d.wait_notify("WATCHDOG=1", 0.6, after=last)
    finally:
        os.kill(loop_pid, signal.SIGCONT)
    d.wait_notify("WATCHDOG=1", 5.0, after=time.monotonic())


def test_sensor_nan_faults_to_safe_with_a_reason(daemon_factory):
    d = daemon_factory({"driver_config": {"faults": [{"kind": "dropout", "start_s": 4.0, "duration_s": 0.05}]}})
    st = d.wait_fault("sensor_nonfinite")
    assert "no valid reading" in st["fault"]["text"]


def test_stuck_sensor_faults(daemon_factory):
    d = daemon_factory({"driver_config": {"faults": [{"kind": "stuck", "start_s": 4.0, "duration_s": 1.0}]}})
    d.wait_fault("sensor_stale")


def test_tracking_error_faults(daemon_factory):
    # open loop leaves the hysteresis error (~10 nm on the trapezoid): above a 3 nm limit
    d = daemon_factory({"controller": {"kind": "open"}, "safety": {"max_error_nm": 3.0}})
    assert d.get("run", {"schema": 1, "trajectory": {"kind": "trapezoid", "duration_s": 1.0}})["ok"]
    st = d.wait_fault("tracking_error")
    assert st["run"] is None  # the run ended with the fault


def test_streaming_watchdog_faults(daemon_factory):
    d = daemon_factory({"safety": {"stream_timeout_s": 0.05}})
    assert d.cmd("stream")["ok"]
    d.session.put(f"piezod/{d.axis}/setpoint", json.dumps({"schema": 1, "position_nm": 20.0}))
    st = d.wait_fault("stream_watchdog")
    assert st["setpoint_nm"] == 20.0  # the streamed setpoint had been taken


def test_estop_then_reset_returns_to_idle(daemon_factory):
    d = daemon_factory()
    assert d.cmd("stream")["ok"]
    assert d.cmd("estop")["state"] == "fault"
    assert d.status()["fault"]["code"] == "estop" and d.status()["voltage_v"] == 0.0
    refused = d.cmd("stream")
    assert not refused["ok"] and refused["code"] == "in_fault"
    assert d.cmd("reset")["state"] == "idle"
    assert d.status()["fault"] is None


@pytest.mark.parametrize(("text", "needle"), [
    ("rate_hz: -5\n", "rate_hz"),
    ("safety:\n  slew_v_per_sec: 10\n", "safety.slew_v_per_sec: unknown field (did you mean 'slew_v_per_s'?)"),
    ("controller:\n  kind: pid\n", "controller.kind"),
    ("profile: no-such-profile\n", "no-such-profile"),
])
def test_a_bad_config_exits_2_naming_the_field(tmp_path, text, needle):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    r = tied_run([str(PIEZOD), "--config", str(cfg)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert needle in r.stderr and str(cfg) in r.stderr


@pytest.mark.serial  # how missed deadlines are classed: a busy machine adds overruns of its own
def test_a_stopped_loop_process_counts_its_missed_deadlines_as_a_host_stall(daemon_factory):
    """The loop process frozen for 0.5 s (SIGSTOP: it does not run, as when a host deschedules a
    VM): the ~5000 deadlines it missed are a host stall, not an overrun or a late wake
    (docs/daemon.md#missed-deadlines); and the classes add up to at least what status says missed."""
    d = daemon_factory({"safety": {"max_gap_s": 5.0}, "supervision": {"loop_dead_s": 10.0}})
    loop = d.status()["loop"]
    before = loop["missed_by_class"]
    assert set(before) == {"overrun", "late_wake", "host_stall"}
    os.kill(loop["pid"], signal.SIGSTOP)
    try:
        time.sleep(0.5)  # the fault injected: half a second in which the loop does not run
    finally:
        os.kill(loop["pid"], signal.SIGCONT)
    deadline = time.monotonic() + 30
    while (cls := d.status()["loop"]["missed_by_class"])["host_stall"] - before["host_stall"] < 4000:
        assert time.monotonic() < deadline, (before, cls)
    st = d.status()["loop"]
    assert sum(st["missed_by_class"].values()) >= st["missed"]
    assert st["missed_by_class"]["overrun"] - before["overrun"] < 1000  # the stall was not the tick's own work


def cpus_allowed(pid: int) -> dict[int, str]:
    """Each thread of a process → its Cpus_allowed_list (/proc/PID/task/TID/status)."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            text = open(f"/proc/{pid}/task/{tid}/status").read()
        except FileNotFoundError:  # a thread that ended meanwhile
            continue
        out[int(tid)] = next(ln.split(":")[1].strip() for ln in text.splitlines() if ln.startswith("Cpus_allowed_list"))
    return out


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs: one for the loop, one for the rest")
def test_with_a_dedicated_loop_core_every_thread_of_the_daemon_runs_elsewhere(daemon_factory):
    cpus = sorted(os.sched_getaffinity(0))
    loop_cpu = cpus[-1]
    rest = ",".join(map(str, cpus[:-1])) if len(cpus) > 2 else str(cpus[0])
    d = daemon_factory({"realtime": {"cpu": loop_cpu}})
    with Client(d.axis, connect=[d.endpoint]) as c:  # a run: the logger's and Rerun's threads are up
        c.run_and_wait({"kind": "trapezoid", "duration_s": 0.05})
    # the collector never paused the loop during the run: a count that does rise at a collection
    # (tests/integration/test_loop_gc_runs.py), so 0 means none ran
    assert d.status()["loop"]["gc_runs"] == 0
    daemon_threads = cpus_allowed(d.proc.pid)
    assert len(daemon_threads) > 5  # Zenoh's, the bus's, the logger's, Rerun's …
    assert set(daemon_threads.values()) == {rest}, daemon_threads
    loop = cpus_allowed(d.status()["loop"]["pid"])
    assert set(loop.values()) == {str(loop_cpu)}, loop
