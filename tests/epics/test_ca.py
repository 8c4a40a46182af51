"""Channel Access, with pyepics (EPICS base's libca): a real piezod on the sim, a real piezod-ioc
process, the acceptance of issue 31."""

from __future__ import annotations

import getpass
import time
from pathlib import Path

import pytest

pytest.importorskip("epics", reason="the epics extra: pip install 'piezod[epics]' (pyepics)")
pytest.importorskip("softioc", reason="the epics extra: pip install 'piezod[epics]'")

from pvharness import CA, INVALID, MAJOR, NO_ALARM, PVS, Monitor, pva_context, wait_for  # noqa: E402


def test_every_pv_is_served_with_units(axis):
    d, _, prefix = axis
    ca = CA(prefix)
    ca.ready()
    for name in PVS:
        ca.pv(name)
    lo, hi = d.status()["limits"]["position_nm"]
    assert ca.get("DRVH") == pytest.approx(hi, abs=1e-3) and ca.get("DRVL") == pytest.approx(lo, abs=1e-3)
    ctrl = ca.pv("RBV").get_ctrlvars(timeout=5)
    assert ctrl["units"] == "nm" and ctrl["precision"] == 3
    assert ca.pv("VOLT").get_ctrlvars(timeout=5)["units"] == "V"
    assert ca.text("STATE") == "idle"
    assert ca.pv("STATE").get_ctrlvars(timeout=5)["enum_strs"][:6] == (
        "idle", "running", "streaming", "holding", "fault", "stopping")


def test_caput_val_moves_dmov_0_then_1_rbv_within_tolerance(axis):
    d, _, prefix = axis
    ca = CA(prefix)
    ca.ready()
    dmov = Monitor(prefix + "DMOV")
    try:
        wait_for(lambda: dmov.values(), 5, "DMOV's first monitor update")
        assert ca.put("VAL", 50.0, wait=True) == 1  # the put callback completes when the move is done
        values = wait_for(lambda: (v := dmov.values()) and v[-1] == 1 and 0 in v and v, 10, "DMOV 0 then 1")
        assert values.index(0) < len(values) - 1, values
        assert ca.get("DMOV") == 1
        # DMOV went to 1 on a readback within RDBD: a move that did not settle says so in FAULT
        assert "move to" not in ca.text("FAULT"), ca.text("FAULT")
        # later readbacks: the target, give or take the sensor's noise (1/3 nm rms) and the loop's error
        tol = ca.get("RDBD")
        assert abs(ca.get("RBV") - 50.0) <= 3 * tol, (ca.get("RBV"), tol)
        assert ca.get("VAL") == 50.0 and ca.text("STATE") == "holding"
        assert abs(d.status()["position_nm"] - 50.0) <= 3 * tol
        # RUN_ID names the move's run, RUN_MSG its outcome
        wait_for(lambda: ca.text("RUN_MSG").startswith("finished"), 5, "RUN_MSG finished")
        assert ca.text("RUN_ID").startswith(d.axis)
    finally:
        dmov.close()


def test_stop_holds(axis):
    d, _, prefix = axis
    ca = CA(prefix)
    ca.ready()
    assert ca.put("VELO", 100.0) == 1  # 100 nm at 100 nm/s: a 1 s move
    assert ca.put("VAL", 100.0, wait=False) == 1
    wait_for(lambda: ca.get("MOVN") == 1 and ca.get("RBV") > 10.0, 10, "moving past 10 nm")
    assert ca.put("STOP", 1) == 1
    wait_for(lambda: ca.text("STATE") == "holding" and ca.get("DMOV") == 1, 5, "holding, DMOV 1")
    held = ca.get("RBV")
    assert 10.0 < held < 90.0, held
    # it stays where it stopped: the daemon's own readback over the next 0.3 s of telemetry
    st0 = d.status()
    wait_for(lambda: d.status()["loop"]["ticks"] > st0["loop"]["ticks"] + 300, 10, "300 more ticks")
    assert abs(d.status()["position_nm"] - held) < 2.0
    assert ca.get("MOVN") == 0 and ca.text("STATE") == "holding"
    assert "move to 100 nm: ended" in ca.text("FAULT")


def test_estop_fault_state_volt_zero_then_reset(axis):
    d, _, prefix = axis
    ca = CA(prefix)
    ca.ready()
    assert ca.put("VAL", 40.0) == 1
    wait_for(lambda: abs(ca.get("VOLT")) > 0.5, 5, "a voltage on the output")
    assert ca.put("ESTOP", 1) == 1
    wait_for(lambda: ca.text("STATE") == "fault", 5, "STATE fault")
    wait_for(lambda: ca.get("VOLT") == 0.0, 5, "VOLT 0")
    assert ca.severity("STATE") == MAJOR  # a fault is a MAJOR alarm
    assert ca.text("FAULT").startswith("fault: estop")
    assert d.status()["voltage_v"] == 0.0
    # in fault a move is refused, with the reason, and VAL keeps its value
    assert ca.put("VAL", 20.0) == 1
    assert ca.get("VAL") == 40.0 and "in_fault" in ca.text("FAULT")
    assert ca.put("RESET", 1) == 1
    wait_for(lambda: ca.text("STATE") == "idle", 10, "STATE idle after RESET")
    assert ca.severity("STATE") == NO_ALARM


def test_val_beyond_drvh_is_refused_and_the_axis_does_not_move(axis):
    d, _, prefix = axis
    ca = CA(prefix)
    ca.ready()
    assert ca.put("VAL", 10.0) == 1
    before = d.status()
    hi, lo = ca.get("DRVH"), ca.get("DRVL")
    runs = len(d.get("runs")["runs"])
    for bad, word in ((hi + 10.0, "above DRVH"), (lo - 10.0, "below DRVL")):
        assert ca.put("VAL", bad) == 1  # CA has no refusal of a put: the record keeps its value
        assert ca.get("VAL") == 10.0
        assert word in ca.text("FAULT"), ca.text("FAULT")
        assert ca.get("DMOV") == 1
    after = d.status()
    assert after["run"] is None and after["state"] == before["state"] == "holding"
    assert len(d.get("runs")["runs"]) == runs  # no run was submitted: nothing clamped, nothing moved
    assert abs(after["setpoint_nm"] - 10.0) < 1e-9 and abs(after["position_nm"] - 10.0) < 2.0


def test_a_refusal_of_the_daemons_carries_its_reason(axis):
    d, _, prefix = axis
    ca = CA(prefix)
    ca.ready()
    assert d.cmd("stream")["ok"]  # another client streams: a move is busy
    try:
        assert ca.put("VAL", 30.0) == 1
        assert ca.get("VAL") == 0.0
        fault = ca.text("FAULT")
        assert "refused by piezod: busy" in fault, fault
    finally:
        d.cmd("hold")


@pytest.mark.serial  # a bound in wall-clock time (2 s): alone, as docs/testing.md says
def test_killed_daemon_invalid_within_2s_restart_clears(axis, daemons):
    d, _, prefix = axis
    ca = CA(prefix)
    ca.ready()
    names = ("VAL", "RBV", "DMOV", "STATE", "FAULT", "VOLT", "STOP", "ESTOP")
    for n in names:
        ca.pv(n)
    d.proc.kill()
    t0 = time.monotonic()
    wait_for(lambda: all(ca.severity(n) == INVALID for n in names), 2.0, "every PV INVALID", poll_s=0.05)
    assert time.monotonic() - t0 <= 2.0
    assert ca.pv("RBV").get_with_metadata(form="time", use_monitor=False)["status"] == 9  # COMM
    # meanwhile a move is refused, with the reason
    assert ca.put("VAL", 5.0) == 1 and ca.get("VAL") == 0.0 and "no_daemon" in ca.text("FAULT")
    d.proc.wait()
    daemons(axis=d.axis, endpoint=d.endpoint)  # the same axis on the same endpoint
    wait_for(lambda: all(ca.severity(n) == NO_ALARM for n in names), 60, "every PV without alarm", poll_s=0.1)
    assert ca.put("VAL", 20.0) == 1 and "move to" not in ca.text("FAULT")  # settled within RDBD
    assert abs(ca.get("RBV") - 20.0) <= 3 * ca.get("RDBD")  # a later readback: the noise on top


def test_run_a_named_trajectory(daemons, ioc_factory, tmp_path):
    (tmp_path / "wiggle.yaml").write_text(
        "kind: sine\noffset_nm: 0\namplitude_nm: 20\nfrequency_hz: 5\nduration_s: 0.4\n")
    d = daemons()
    ioc_factory(d, extra=["--trajectory-dir", str(tmp_path)])
    ca = CA(f"PIEZO:{d.axis}:")
    ca.ready()
    assert ca.put("RUN", "wiggle") == 1
    run_id = ca.text("RUN_ID")
    assert run_id.startswith(d.axis)
    wait_for(lambda: ca.text("RUN_MSG").startswith("finished"), 10, "RUN_MSG finished")
    assert ca.text("RUN_ID") == run_id
    assert ca.put("RUN", "../etc/passwd") == 1
    assert "not a trajectory name" in ca.text("FAULT")


SHIPPED_ACF = Path(__file__).resolve().parents[2] / "tools" / "epics" / "piezod.acf"


@pytest.mark.parametrize("shipped", [False, True], ids=["minimal", "tools-epics-piezod-acf"])
def test_access_security_who_may_put(daemons, ioc_factory, tmp_path, shipped):
    """Only a group's users may put its PVs; anyone may ESTOP (the test's user is in no group)."""
    acf = tmp_path / "piezo.acf"
    acf.write_text('UAG(operators) {nobody_of_this_test}\n'
                   'ASG(DEFAULT) {RULE(1, READ)}\n'
                   'ASG(PIEZO_CONTROL) {RULE(1, READ) RULE(1, WRITE) {UAG(operators)}}\n'
                   'ASG(PIEZO_ESTOP) {RULE(1, READ) RULE(1, WRITE)}\n')
    if shipped:
        assert getpass.getuser() not in ("alice", "bob")
        acf = SHIPPED_ACF
    d = daemons()
    ioc_factory(d, extra=["--access-security", str(acf)])
    ca = CA(f"PIEZO:{d.axis}:")
    ca.ready()
    assert not ca.pv("VAL").write_access and not ca.pv("STOP").write_access
    assert ca.pv("ESTOP").write_access  # anyone may stop the axis
    with pytest.raises(Exception):  # noqa: B017 - pyepics refuses a put without write access
        ca.put("VAL", 30.0)
    assert d.status()["run"] is None
    assert ca.put("ESTOP", 1) == 1
    wait_for(lambda: ca.text("STATE") == "fault", 5, "STATE fault")


@pytest.mark.serial
def test_rbv_monitor_at_10hz_no_gap_over_30s(axis):
    """A camonitor on RBV (CA) and a pvAccess monitor at once, 30 s: every update within 2.5
    periods of the one before, by its telemetry timestamp and by its arrival."""
    p4p_thread = pytest.importorskip("p4p.client.thread")
    d, _, prefix = axis
    ca = CA(prefix)
    ca.ready()
    ctx = pva_context(p4p_thread)
    pva: list[tuple[float, float]] = []
    sub = ctx.monitor(prefix + "RBV", lambda v: pva.append((v.timestamp, time.monotonic())))
    mon = Monitor(prefix + "RBV")
    try:
        wait_for(lambda: len(mon.values()) > 3 and len(pva) > 3, 10, "first RBV updates")
        t_start = time.monotonic()
        wait_for(lambda: time.monotonic() - t_start >= 30.0, 40, "30 s", poll_s=0.2)
        with mon.lock:
            ups = [u for u in mon.updates if u[2] >= t_start]
        pv_ups = [u for u in pva if u[1] >= t_start]
    finally:
        sub.close()
        ctx.close()
        mon.close()
    for label, stamps, arrivals in (("CA", [u[1] for u in ups], [u[2] for u in ups]),
                                    ("PVA", [u[0] for u in pv_ups], [u[1] for u in pv_ups])):
        assert len(stamps) >= 0.95 * 300, (label, len(stamps))
        gaps_t = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
        gaps_a = [b - a for a, b in zip(arrivals, arrivals[1:], strict=False)]
        assert min(gaps_t) > 0, f"{label}: RBV timestamps not increasing"
        assert max(gaps_t) <= 0.25, f"{label}: a {max(gaps_t):.3f} s gap between RBV's timestamps"
        assert max(gaps_a) <= 0.25, f"{label}: a {max(gaps_a):.3f} s gap between RBV updates"


def test_a_stage_daemon_is_refused_never_shown_as_one_axis(daemons, ioc_factory, tmp_path):
    """A daemon ticking a stage of several axes publishes one telemetry stream for all of them:
    the IOC does not serve it as an axis (its PVs stay INVALID, FAULT says why) and moves nothing."""
    axes = {a: {"driver_config": {"sensor": {"seed": i + 1}, "state_file": str(tmp_path / f"{a}.bin")}}
            for i, a in enumerate(("x", "y"))}
    d = daemons(axes=axes)
    assert list(d.status()["axes"]) == ["x", "y"]
    ioc_factory(d)
    ca = CA(f"PIEZO:{d.axis}:")
    fault = wait_for(lambda: "unsupported" in (t := ca.text("FAULT")) and t, 15, "FAULT naming the stage")
    assert "stage of 2 axes (x, y)" in fault
    assert ca.severity("RBV") == INVALID and ca.severity("DMOV") == INVALID
    before = d.status()["axes"]["x"]["setpoint_nm"]
    ca.put("VAL", before + 20.0)
    assert d.status()["state"] == "idle" and d.status()["axes"]["x"]["setpoint_nm"] == before
