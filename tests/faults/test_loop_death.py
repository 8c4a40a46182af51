"""The loop process killed (SIGKILL) or stopped (SIGSTOP) under a real daemon: the daemon stays up
(or exits 1 when told to), the output register reaches the safe 0 V through the recovery path,
the fault is published everywhere it is watched, commands never execute late, and ``reset``
starts a new loop."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from .harness import alive

LONG_RUN = {"kind": "trapezoid", "duration_s": 60.0}
SHORT_RUN = {"kind": "square", "duration_s": 0.05}


def start_long_run(d) -> str:
    run_id = d.run(LONG_RUN)["run_id"]
    d.wait_for_event(lambda e: e["kind"] == "run_started" and e["run_id"] == run_id)
    d.wait_output_live()
    return run_id


def hold_at(d, position_nm: float) -> None:
    """Streaming to position_nm, then holding there: a live output with no run (a run may start)."""
    assert d.cmd("stream")["ok"]
    d.put_setpoint({"schema": 1, "position_nm": position_nm})
    d.poll(lambda: d.status()["setpoint_nm"] == position_nm, 10.0, 0.01, "the streamed setpoint")
    assert d.cmd("hold")["ok"]
    d.wait_output_live()


def index_lines(d) -> list[dict]:
    path = d.dir / "runs" / d.axis / "index.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def test_kill9_of_the_loop_mid_run_ends_at_the_safe_output_and_reset_restarts_it(fault_daemon):
    d = fault_daemon(watchdog_usec=100_000)
    run_id = start_long_run(d)
    d.wait_notify("WATCHDOG=1", 5.0, after=time.monotonic())
    pid = d.loop_pid()
    os.kill(pid, signal.SIGKILL)
    killed = time.monotonic()
    at_safe = d.wait_output(0.0, timeout_s=10.0)
    t_fault, fault = d.wait_for_event(lambda e: e["kind"] == "state" and e.get("to") == "fault", after=killed)
    t_safe_ev, safe = d.wait_for_event(lambda e: e["kind"] == "output_safe", after=killed)
    print(f"\nkill -9 → register at 0 V in {1e3 * (at_safe - killed):.1f} ms, fault event in "
          f"{1e3 * (t_fault - killed):.1f} ms, output_safe event in {1e3 * (t_safe_ev - killed):.1f} ms")
    assert fault["fault"]["code"] == "loop_died" and fault["cause"] == "loop process died", fault
    assert safe["voltage_v"] == 0.0 and "recovery path" in safe["cause"], safe
    _, ended = d.wait_for_event(lambda e: e["kind"] == "run_ended" and e["run_id"] == run_id)
    assert ended["fault"]["code"] == "loop_died"
    st = d.status()
    assert st["state"] == "fault" and st["voltage_v"] == 0.0 and st["run"] is None, st
    assert st["fault"]["code"] == "loop_died" and "SIGKILL" in st["fault"]["why"], st["fault"]
    assert st["fault"]["recovery"] == "output brought to 0 V by the recovery path", st["fault"]
    assert st["loop"]["alive"] is False and d.proc.poll() is None
    # runs: ended by the loop's death, in the live registry and, once the logger closed it, on disk
    run = next(r for r in d.get("runs")["runs"] if r["run_id"] == run_id)
    assert run["outcome"].startswith("ended: the loop process ended (killed by SIGKILL)"), run
    closed, _ = d.poll(lambda: [doc for doc in index_lines(d) if doc["event"] == "ended"
                                and doc["run_id"] == run_id], 10.0, 0.02, "the run's ended line in the index")
    assert "SIGKILL" in closed[0]["outcome"] and "daemon shutdown" not in closed[0]["outcome"], closed
    # systemd: pings stop (the fault is published after the last one), STATUS= says fault
    with pytest.raises(AssertionError, match="no 'WATCHDOG=1'"):
        d.wait_notify("WATCHDOG=1", 0.6, after=t_fault)
    line = d.wait_status_line("STATUS=fault", 5.0, after=killed)
    assert "SIGKILL" in line and "recovery path" in line, line
    # reset: a new loop process, idle at the safe output, and a run works again
    reset = d.cmd("reset")
    assert reset["ok"] and reset["state"] == "idle", reset
    st = d.status()
    assert st["state"] == "idle" and st["fault"] is None and st["loop"]["alive"], st
    assert st["loop"]["pid"] != pid and alive(st["loop"]["pid"]) and not alive(pid)
    d.wait_notify("WATCHDOG=1", 5.0, after=time.monotonic())
    new_id = d.run(SHORT_RUN)["run_id"]
    _, done = d.wait_for_event(lambda e: e["kind"] in ("run_finished", "run_ended") and e["run_id"] == new_id)
    assert done["kind"] == "run_finished", done


def test_kill9_of_the_loop_with_on_loop_death_exit_exits_1_at_the_safe_output(fault_daemon):
    d = fault_daemon({"supervision": {"on_loop_death": "exit"}})
    start_long_run(d)
    os.kill(d.loop_pid(), signal.SIGKILL)
    assert d.proc.wait(timeout=15.0) == 1, d.log_text()[-2000:]
    assert d.output()["voltage_v"] == 0.0
    assert "output brought to 0 V by the recovery path" in d.log_text()


@pytest.mark.serial  # stalls of set lengths against the supervisor's limits
def test_a_run_posted_to_a_stopped_loop_is_cancelled_and_never_executes_after_sigcont(fault_daemon):
    d = fault_daemon({"supervision": {"loop_dead_s": 30.0}, "safety": {"stream_timeout_s": 30.0}})
    hold_at(d, 20.0)
    pid, _ = d.stop_loop()
    try:
        refusal = d.refused("run", {"schema": 1, "trajectory": SHORT_RUN})
        assert refusal["code"] in ("timeout", "in_fault"), refusal
        assert d.get("runs")["runs"] == []  # the refused run was taken out at once
    finally:
        d.cont_loop(pid)
    ticks = d.status()["loop"]["ticks"]
    d.poll(lambda: d.status()["loop"]["ticks"] > ticks + 2000, 20.0, 0.01, "2000 more ticks after SIGCONT")
    assert d.status()["loop"]["pid"] == pid
    # a later run is the first and only one the loop starts: the cancelled one never did
    state = d.status()["state"]
    if state == "fault":  # the resumed loop saw the gap: a stall while holding is a fault
        assert d.status()["fault"]["code"] == "loop_stall"
        assert d.cmd("reset")["ok"]
    new_id = d.run(SHORT_RUN)["run_id"]
    d.wait_for_event(lambda e: e["kind"] in ("run_finished", "run_ended") and e["run_id"] == new_id)
    started = d.events_of(lambda e: e["kind"] == "run_started")
    assert [e["run_id"] for e in started] == [new_id], started
    assert [r["run_id"] for r in d.get("runs")["runs"]] == [new_id]
    # the refused run's started line (written before the loop heard of it) is taken back by a withdrawn one
    lines = index_lines(d)
    withdrawn = {doc["run_id"] for doc in lines if doc["event"] == "withdrawn"}
    assert [doc["run_id"] for doc in lines if doc["event"] == "started" and doc["run_id"] not in withdrawn] == [new_id]
    assert new_id not in withdrawn


@pytest.mark.serial  # stalls of set lengths against the supervisor's limits
def test_estop_of_a_stopped_loop_answers_via_recovery_and_the_cancelled_run_never_executes(fault_daemon):
    d = fault_daemon({"supervision": {"loop_dead_s": 30.0}, "safety": {"stream_timeout_s": 30.0}})
    hold_at(d, 30.0)
    pid, _ = d.stop_loop()
    refusal = d.refused("run", {"schema": 1, "trajectory": SHORT_RUN})
    assert refusal["code"] in ("timeout", "in_fault"), refusal
    asked = time.monotonic()
    r = d.ask("cmd", {"schema": 1, "command": "estop"})
    answered = time.monotonic() - asked
    print(f"\nestop of a stopped loop answered in {1e3 * answered:.0f} ms: {r.doc}")
    assert r.ok and r.doc["ok"] and r.doc["via"].startswith("recovery") and r.doc["state"] == "fault", r
    # how fast: bench_faults measures it (tests assert no wall-clock time); that it came through the
    # recovery path, not the 1 s command timeout, is what the reply's "via" says
    assert d.output()["voltage_v"] == 0.0  # driven safe before the answer
    assert not alive(pid)
    st = d.status()
    assert st["state"] == "fault" and st["fault"]["code"] == "loop_died" and st["voltage_v"] == 0.0, st
    assert d.cmd("reset")["ok"]
    new_id = d.run(SHORT_RUN)["run_id"]
    d.wait_for_event(lambda e: e["kind"] in ("run_finished", "run_ended") and e["run_id"] == new_id)
    assert [e["run_id"] for e in d.events_of(lambda e: e["kind"] == "run_started")] == [new_id]
    assert [r["run_id"] for r in d.get("runs")["runs"]] == [new_id]


@pytest.mark.serial  # stalls of set lengths against the supervisor's limits
def test_a_stall_shorter_than_loop_dead_s_during_a_run_is_a_loop_stall_fault(fault_daemon):
    d = fault_daemon({"supervision": {"loop_dead_s": 5.0}})  # safety.max_gap_s: 0.1 s (default)
    run_id = start_long_run(d)
    pid, t_stop = d.stop_loop()
    time.sleep(0.5)  # the stall itself
    t_cont = d.cont_loop(pid)
    stopped_s = t_cont - t_stop
    _, fault = d.wait_for_event(lambda e: e["kind"] == "state" and e.get("to") == "fault", after=t_stop)
    assert fault["fault"]["code"] == "loop_stall" and fault["run_id"] == run_id, fault
    assert fault["gap_s"] >= stopped_s - 1e-3 and "no tick for" in fault["text"], (fault, stopped_s)
    print(f"\nSIGSTOP for {stopped_s * 1e3:.0f} ms: loop_stall with gap_s {fault['gap_s'] * 1e3:.1f} ms")
    _, ended = d.wait_for_event(lambda e: e["kind"] == "run_ended" and e["run_id"] == run_id)
    assert ended["fault"]["code"] == "loop_stall"
    d.wait_output(0.0, timeout_s=10.0)
    st = d.status()
    assert st["state"] == "fault" and st["fault"]["code"] == "loop_stall" and st["run"] is None, st
    assert st["loop"]["alive"] and st["loop"]["pid"] == pid  # not killed: it stalled for less than 5 s


@pytest.mark.serial  # stalls of set lengths against the supervisor's limits
def test_a_stall_longer_than_loop_dead_s_kills_the_loop(fault_daemon):
    d = fault_daemon({"supervision": {"loop_dead_s": 0.5}})
    run_id = start_long_run(d)
    pid, t_stop = d.stop_loop()
    t_fault, fault = d.wait_for_event(lambda e: e["kind"] == "state" and e.get("to") == "fault", after=t_stop)
    assert fault["fault"]["code"] == "loop_died", fault
    assert t_fault - t_stop >= 0.5
    d.poll(lambda: not alive(pid), 5.0, 0.01, "the stalled loop killed")
    d.wait_output(0.0, timeout_s=10.0)
    st = d.status()
    assert st["state"] == "fault" and st["fault"]["code"] == "loop_died" and "stalled" in st["fault"]["why"], st
    _, ended = d.wait_for_event(lambda e: e["kind"] == "run_ended" and e["run_id"] == run_id)
    assert ended["fault"]["code"] == "loop_died"
