"""What fails, fails with piezod's reason: a refusal (out of range, busy), an estop during a move,
a daemon that is not there."""

from __future__ import annotations

import threading
import time

import bluesky.plan_stubs as bps
import pytest
from integration.conftest import free_port
from ophyd_async.core import NotConnectedError, init_devices

from piezod.bluesky import PiezodAxis


def reason(exc: BaseException) -> str:
    """Every message in an error's chain, a failed status's own error included."""
    seen, out = set(), []
    todo: list[BaseException] = [exc]
    while todo:
        e = todo.pop()
        if id(e) in seen:
            continue
        seen.add(id(e))
        out.append(f"{type(e).__name__}: {e}")
        todo += [c for c in (e.__cause__, e.__context__) if c is not None]
        for a in e.args:
            inner = getattr(a, "exception", None)
            if callable(inner):
                try:
                    got = inner()
                except Exception:  # noqa: BLE001
                    got = None
                if isinstance(got, BaseException):
                    todo.append(got)
    return "\n".join(out)


def test_a_move_out_of_range_fails_the_plan_with_the_daemons_message(RE, axis, axis_daemon):
    x = axis()
    with pytest.raises(Exception) as ei:
        RE(bps.mv(x, 1000.0))
    text = reason(ei.value)
    assert "trajectory" in text and "above the limit" in text and "nm" in text, text
    assert axis_daemon.status()["state"] == "idle"  # nothing moved


def test_a_move_while_a_run_is_on_fails_busy_with_the_daemons_message(RE, axis, axis_daemon):
    x = axis()
    long_run = {"schema": 1, "trajectory": {"kind": "sine", "amplitude_nm": 10, "frequency_hz": 5, "duration_s": 30}}
    assert axis_daemon.get("run", long_run)["ok"]
    try:
        with pytest.raises(Exception) as ei:
            RE(bps.mv(x, 10.0))
        text = reason(ei.value)
        assert "busy" in text and "the daemon is running" in text, text
    finally:
        axis_daemon.cmd("stop")


def test_an_estop_during_a_move_fails_its_status_with_the_reason_and_leaves_the_axis_safe(RE, axis, axis_daemon):
    d = axis_daemon
    x = axis(speed_nm_per_s=100.0)  # 60 nm in 0.6 s: the estop comes mid-move

    def red_button():
        d.wait_event(lambda e: e["kind"] == "run_started")
        d.cmd("estop")

    t = threading.Thread(target=red_button)
    t.start()
    try:
        with pytest.raises(Exception) as ei:
            RE(bps.mv(x, 60.0))
    finally:
        t.join(30)
    text = reason(ei.value)
    assert "estop" in text and "ended before it arrived" in text, text
    st = d.wait_fault("estop")
    assert st["voltage_v"] == 0.0 and d.output()["voltage_v"] == 0.0


@pytest.mark.serial  # a bound on wall-clock time (a generous one)
def test_a_daemon_that_is_down_fails_connect_within_its_timeout(RE):
    port = free_port()
    t0 = time.monotonic()
    with pytest.raises(NotConnectedError) as ei:
        with init_devices(timeout=3.0):
            x = PiezodAxis(axis="nobody", connect=f"tcp/127.0.0.1:{port}", name="x")  # noqa: F841
    took = time.monotonic() - t0
    text = str(ei.value)
    assert f"piezod/nobody at tcp/127.0.0.1:{port}" in text and "cannot connect" in text, text
    assert took < 3.0 + 5.0, took
