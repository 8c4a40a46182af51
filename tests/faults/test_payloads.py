"""Hostile payloads on the daemon's keys: deep nesting, huge integers, a message above the
transport's limit, loose types, a sine the loop cannot represent. Each is refused with its code,
the thread serving the key goes on, and an estop during a long run still brings the output to 0 V."""

from __future__ import annotations

import json
import time

import pytest

from .harness import FaultDaemon, vm_hwm_kb

LONG_RUN = {"kind": "trapezoid", "duration_s": 60.0}
DEEP = "[" * 1000 + "]" * 1000  # 2000 bytes, 1000 levels
HUGE = "7" * 400  # a 400-digit integer literal


def estop_during_a_long_run_works(d, run_id: str) -> None:
    """estop while the 60 s run goes on: answered by the loop, fault/estop, the register at 0 V."""
    st = d.status()
    assert st["state"] == "running" and st["run"]["run_id"] == run_id, st
    r = d.ask("cmd", {"schema": 1, "command": "estop"})
    assert r.ok and r.doc["ok"] and r.doc["via"] == "loop" and r.doc["state"] == "fault", r
    d.wait_output(0.0, timeout_s=10.0)
    st = d.status()
    assert st["state"] == "fault" and st["fault"]["code"] == "estop" and st["voltage_v"] == 0.0, st
    _, ended = d.wait_for_event(lambda e: e["kind"] == "run_ended" and e["run_id"] == run_id)
    assert ended["fault"]["code"] == "estop"


def start_long_run(d) -> str:
    run_id = d.run(LONG_RUN)["run_id"]
    d.wait_for_event(lambda e: e["kind"] == "run_started" and e["run_id"] == run_id)
    d.wait_output_live()
    return run_id


CASES = {
    # name: (cmd payload, run payload, setpoint payload, code, field of the run refusal, setpoint warning text)
    "nested_1000_deep": (
        '{"schema":1,"command":' + DEEP + "}",
        '{"schema":1,"trajectory":{"kind":"sine","amplitude_nm":' + DEEP + "}}",
        '{"schema":1,"position_nm":' + DEEP + "}",
        "too_large", None, "nesting depth 1001 exceeds the limit of 32"),
    "integer_of_400_digits": (
        '{"schema":1,"command":' + HUGE + "}",
        '{"schema":1,"trajectory":{"kind":"sine","amplitude_nm":' + HUGE + "}}",
        '{"schema":1,"position_nm":' + HUGE + "}",
        "bad_field", "trajectory.amplitude_nm", "an integer of 400 digits exceeds the limit of 20 digits"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_hostile_payloads_are_refused_and_estop_still_works(fault_daemon, case):
    cmd_payload, run_payload, sp_payload, code, run_field, sp_text = CASES[case]
    assert len(cmd_payload) < 4096  # under the cmd limit: the depth is what is refused, not the size
    d = fault_daemon({"safety": {"stream_timeout_s": 30.0}})
    # setpoint (a put, no reply): ignored with a warning naming the limit; the subscriber goes on
    assert d.cmd("stream")["ok"]
    d.put_setpoint(sp_payload)
    _, warning = d.wait_for_event(lambda e: e["kind"] == "warning" and "setpoint ignored" in e["text"])
    assert sp_text in warning["text"], warning
    d.put_setpoint({"schema": 1, "position_nm": 12.5})
    d.poll(lambda: d.status()["setpoint_nm"] == 12.5, 10.0, 0.01, "the setpoint after the hostile one")
    assert d.cmd("hold")["ok"]
    run_id = start_long_run(d)
    for _ in range(2):  # the second one shows the serving threads went on after the first
        refusal = d.refused("cmd", cmd_payload)
        assert refusal["code"] == code, refusal
        refusal = d.refused("run", run_payload)
        assert refusal["code"] == code and refusal["field"] == run_field, refusal
    if case == "integer_of_400_digits":
        refusal = d.refused("run", '{"schema":1,"trajectory":{"kind":"square"},"start_at":' + HUGE + "}")
        assert refusal["code"] == "bad_field" and refusal["field"] == "start_at", refusal
        assert "400 digits" in refusal["message"]
    assert d.refused("cmd", {"schema": 1, "command": "selfdestruct"})["code"] == "unknown_command"
    assert d.refused("run", {"schema": 1, "trajectory": {"kind": "square"}})["code"] == "busy"
    estop_during_a_long_run_works(d, run_id)
    assert d.proc.poll() is None


def test_a_100_mb_run_payload_is_dropped_and_the_daemon_goes_on(fault_daemon):
    """Above the transport's 64 MiB message limit: no reply (or an error), nothing taken in."""
    from piezod.bus.session import open_session

    d = fault_daemon()
    run_id = start_long_run(d)
    hwm0 = vm_hwm_kb(d.proc.pid)
    points = b"[0,0]," * (100 * 1024 * 1024 // 6)
    payload = b'{"schema":1,"trajectory":{"kind":"table","points":[' + points + b"[1,0]]}}"
    del points
    assert len(payload) > 100 * 1024 * 1024
    big = open_session(connect=[d.endpoint])  # its own session: the daemon may drop that link
    try:
        replies = d.query("run", payload, timeout_s=3.0, session=big)
    finally:
        big.close()
    del payload
    for r in replies:  # an answer, if any, is a refusal (zenoh's own Timeout is not JSON)
        assert not r.ok and (r.doc is None or r.doc["ok"] is False), r
    # Zenoh reassembles up to its 64 MiB limit before it drops the message: a bounded cost, reported
    print(f"\n100 MB run payload: daemon peak RSS +{(vm_hwm_kb(d.proc.pid) - hwm0) / 1024:.0f} MiB, replies {replies}")
    assert d.refused("run", {"schema": 1, "trajectory": {"kind": "square"}})["code"] == "busy"
    estop_during_a_long_run_works(d, run_id)


@pytest.fixture(scope="module")
def idle_daemon():
    """One idle daemon for the refusals that leave it as it was."""
    d = FaultDaemon()
    yield d
    d.close()


@pytest.mark.parametrize("frequency_hz", [10e3, 1e6])
def test_a_sine_above_nyquist_is_refused_naming_frequency_hz(idle_daemon, frequency_hz):
    d = idle_daemon
    refusal = d.refused("run", {"schema": 1, "trajectory": {"kind": "sine", "amplitude_nm": 150.0,
                                                            "frequency_hz": frequency_hz, "duration_s": 0.1}})
    assert refusal["code"] == "trajectory" and refusal["field"] == "trajectory.frequency_hz", refusal
    assert "frequency_hz" in refusal["message"] and "Nyquist" in refusal["message"]
    assert d.status()["state"] == "idle" and d.events_of(lambda e: e["kind"] == "run_started") == []


@pytest.mark.parametrize(("leaf", "doc", "code", "field"), [
    # a trajectory's fields are typed by trajectory validation: code trajectory (docs/protocol.md)
    ("run", {"schema": 1, "trajectory": {"kind": "sine", "amplitude_nm": "50"}}, "trajectory",
     "trajectory.amplitude_nm"),
    ("run", {"schema": 1, "trajectory": {"kind": "sine"}, "start_at": str(int(time.time()))}, "bad_field",
     "start_at"),
    ("run", {"schema": True, "trajectory": {"kind": "sine"}}, "schema", "schema"),
    ("run", {"schema": 1.0, "trajectory": {"kind": "sine"}}, "schema", "schema"),
    ("cmd", {"schema": True, "command": "stream"}, "schema", "schema"),
    ("cmd", {"schema": 1, "command": True}, "bad_field", "command"),
])
def test_loose_types_are_refused(idle_daemon, leaf, doc, code, field):
    d = idle_daemon
    refusal = d.refused(leaf, doc)
    assert refusal["code"] == code and refusal["field"] == field, refusal
    assert d.status()["state"] == "idle"


def test_a_loosely_typed_setpoint_is_ignored(idle_daemon):
    d = idle_daemon
    for doc, needle in (({"schema": 1, "position_nm": "50"}, "position_nm: a number is needed"),
                        ({"schema": True, "position_nm": 50}, "schema true is not supported")):
        after = time.monotonic()
        d.put_setpoint(json.dumps(doc))
        _, ev = d.wait_for_event(lambda e: e["kind"] == "warning", after=after)
        assert needle in ev["text"], ev
    assert d.proc.poll() is None and d.status()["state"] == "idle"
