"""piezod.epics.moves and piezod.epics.net: a put's checks, a move's run, DMOV's rule, the network
variables — in-process, no EPICS, no daemon."""

from __future__ import annotations

import math

import pytest

from piezod.epics.moves import FAULT_STATE, STATES, Move, move_spec, target_refusal
from piezod.epics.net import LOOPBACK, loopback_defaults, ports_env

LIMITS = (-151.8, 151.8)


def test_states_are_the_telemetry_codes():
    assert STATES == ("idle", "running", "streaming", "holding", "fault", "stopping")
    assert STATES[FAULT_STATE] == "fault"


@pytest.mark.parametrize("target,word", [(151.9, "above DRVH"), (-152.0, "below DRVL"), (math.nan, "finite"),
                                         (math.inf, "finite")])
def test_targets_outside_are_refused_never_clamped(target, word):
    why = target_refusal(target, LIMITS)
    assert why is not None and word in why


def test_targets_inside_and_on_the_limits_pass():
    for t in (0.0, 151.8, -151.8, 50.0):
        assert target_refusal(t, LIMITS) is None


def test_unknown_limits_refuse():
    assert "not known" in (target_refusal(10.0, None) or "")


def test_move_is_a_ramp_at_the_velocity():
    spec = move_spec(10.0, 60.0, 100.0)
    assert spec["kind"] == "table" and spec["interpolation"] == "linear"
    assert spec["points"] == [[0.0, 10.0], [0.5, 60.0]]
    assert move_spec(5.0, 5.0, 100.0)["points"][1][0] > 0  # never a zero-length run
    with pytest.raises(ValueError):
        move_spec(0.0, 1.0, 0.0)


def _move(**kw) -> Move:
    return Move(target_nm=50.0, run_id="x-1", duration_s=0.1, accepted_at=0.0, settle_s=0.5, **kw)


def test_dmov_after_the_run_finished_and_within_tolerance():
    m = _move()
    m.check(49.0, 0.5, 0.05, 1)
    assert not m.done  # still running
    m.on_event({"kind": "run_finished", "run_id": "x-1"}, 0.1)
    m.check(49.0, 0.5, 0.15, 3)
    assert not m.done  # finished, not within 0.5 nm yet
    m.check(49.7, 0.5, 0.2, 3)
    assert m.done and m.outcome == "done"


def test_not_settled_within_settle_s_is_done_and_says_so():
    m = _move()
    m.on_event({"kind": "run_finished", "run_id": "x-1"}, 0.1)
    m.check(40.0, 0.5, 0.7, 3)
    assert m.done and m.outcome.startswith("not settled")


def test_ended_runs_faults_and_silence_end_the_move():
    m = _move()
    m.on_event({"kind": "run_ended", "run_id": "other"}, 0.05)
    assert not m.done  # another run's event
    m.on_event({"kind": "run_ended", "run_id": "x-1", "cause": "command hold"}, 0.05)
    assert m.done and m.outcome == "ended: command hold"
    f = _move()
    f.check(10.0, 0.5, 0.02, FAULT_STATE)
    assert f.done and "fault" in f.outcome
    s = _move()
    s.check(10.0, 0.5, 100.0, 1)
    assert s.done and "no end event" in s.outcome


def test_network_defaults_are_loopback_and_leave_the_sites_alone():
    env = {"EPICS_CA_ADDR_LIST": "10.0.0.255"}
    added = loopback_defaults(env)
    assert env["EPICS_CA_ADDR_LIST"] == "10.0.0.255" and "EPICS_CA_ADDR_LIST" not in added
    assert env["EPICS_CAS_INTF_ADDR_LIST"] == "127.0.0.1" and env["EPICS_CA_AUTO_ADDR_LIST"] == "NO"
    assert env["EPICS_CAS_AUTO_BEACON_ADDR_LIST"] == "NO" and env["EPICS_PVAS_INTF_ADDR_LIST"] == "127.0.0.1"
    full = ports_env(1, 2, 3, 4)
    assert set(LOOPBACK) <= set(full)
    assert (full["EPICS_CA_SERVER_PORT"], full["EPICS_CA_REPEATER_PORT"], full["EPICS_PVA_SERVER_PORT"],
            full["EPICS_PVA_BROADCAST_PORT"]) == ("1", "2", "3", "4")


@pytest.mark.parametrize(("args", "needle"), [
    (["--rbv-rate-hz", "0"], "--rbv-rate-hz must be positive"),
    (["--tolerance-nm", "nan"], "--tolerance-nm must be positive"),
    (["--axis", "x", "--prefix", "A B:"], "is not a PV prefix"),
    (["--axis", "x", "--axis", "y", "--prefix", "P:"], "several axes need {axis}"),
    (["--axis", "x=P:", "--axis", "y=P:"], "two axes have the same PV prefix"),
    (["--axis", "x", "--access-security", "/nonexistent/piezod.acf"], "no such access security file"),
])
def test_a_bad_invocation_exits_2_in_one_line(args, needle):
    """Before any EPICS or Zenoh: one line on stderr naming the flag, exit 2 (as piezoctl, piezocal)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "piezod.epics", *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("piezod-ioc: ") and needle in lines[0], r.stderr
