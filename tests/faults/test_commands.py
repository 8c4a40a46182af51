"""Runs that hold the axis: an armed run refuses the next one and is cancelled by ``stop``; a run
asked for during a run is refused ``busy`` before its trajectory is validated."""

from __future__ import annotations

import time

from .harness import vm_hwm_kb

SHORT_RUN = {"kind": "square", "duration_s": 0.05}


def test_an_armed_run_holds_the_axis_and_stop_cancels_it_before_it_starts(fault_daemon):
    d = fault_daemon()
    armed = d.run(SHORT_RUN, start_at=time.time() + 20.0)
    st = d.status()
    assert st["armed"] == armed["run_id"] and st["state"] == "idle" and st["run"] is None, st
    busy = d.refused("run", {"schema": 1, "trajectory": SHORT_RUN})
    assert busy["code"] == "busy" and "armed" in busy["message"], busy
    stop = d.cmd("stop")
    assert stop["ok"], stop
    _, ended = d.wait_for_event(lambda e: e["kind"] == "run_ended" and e["run_id"] == armed["run_id"])
    assert ended["cause"] == "command stop", ended
    assert d.status()["armed"] is None
    # another one armed close ahead and cancelled: its start time passes and it does not start
    start_at = time.time() + 1.5
    soon = d.run(SHORT_RUN, start_at=start_at)
    assert d.status()["armed"] == soon["run_id"]
    assert d.cmd("stop")["ok"]
    d.wait_for_event(lambda e: e["kind"] == "run_ended" and e["run_id"] == soon["run_id"])
    # the axis is free: a run now starts at once; by its end the cancelled start time has long passed
    d.poll(lambda: time.time() > start_at + 0.5, 5.0, 0.05, "the cancelled run's start time passed")
    now = d.run(SHORT_RUN)
    _, done = d.wait_for_event(lambda e: e["kind"] in ("run_finished", "run_ended") and e["run_id"] == now["run_id"])
    assert done["kind"] == "run_finished", done
    started = [e["run_id"] for e in d.events_of(lambda e: e["kind"] == "run_started")]
    assert started == [now["run_id"]], started
    outcomes = {r["run_id"]: r["outcome"] for r in d.get("runs")["runs"]}
    assert outcomes[armed["run_id"]] == outcomes[soon["run_id"]] == "ended: command stop", outcomes


def test_a_run_during_a_run_is_refused_busy_before_validation(fault_daemon):
    """A 3600 s sine takes seconds and ~1 GB to validate (36 M samples); busy comes first."""
    d = fault_daemon()
    run_id = d.run({"kind": "trapezoid", "duration_s": 60.0})["run_id"]
    d.wait_for_event(lambda e: e["kind"] == "run_started" and e["run_id"] == run_id)
    hour = {"schema": 1, "trajectory": {"kind": "sine", "amplitude_nm": 50.0, "frequency_hz": 10.0,
                                        "duration_s": 3600.0}}
    hwm0 = vm_hwm_kb(d.proc.pid)
    missed0 = d.status()["loop"]["missed"]
    asked = time.monotonic()
    refusal = d.refused("run", hour)
    took = time.monotonic() - asked
    missed = d.status()["loop"]["missed"] - missed0
    print(f"\nbusy in {1e3 * took:.1f} ms; loop missed {missed} ticks meanwhile")
    assert refusal["code"] == "busy", refusal
    assert missed <= 2000  # ticks: 0.2 s of loop time, a stall the validation would have caused
    assert took < 2.0  # validation alone takes ~4 s here
    assert vm_hwm_kb(d.proc.pid) - hwm0 < 100 * 1024  # 36 M samples were never built (~290 MB each array)
    st = d.status()
    assert st["state"] == "running" and st["run"]["run_id"] == run_id, st


def test_the_estop_reply_gives_the_state_after_the_estop(fault_daemon):
    """The loop publishes its status before it acknowledges the estop: the reply (which reads the
    status once acknowledged) is never the state from before (it was in 2-5 of 100, on 2 busy cores)."""
    d = fault_daemon({"safety": {"stream_timeout_s": 30.0}})
    stale = []
    for i in range(100):
        assert d.cmd("stream")["ok"]
        r = d.ask("cmd", {"schema": 1, "command": "estop"})
        assert r.ok and r.doc["via"] == "loop", r
        if r.doc["state"] != "fault":
            stale.append((i, r.doc["state"]))
        assert d.status()["state"] == "fault"
        assert d.cmd("reset")["ok"]
    assert stale == [], f"{len(stale)} of 100 estop replies gave a stale state: {stale}"
