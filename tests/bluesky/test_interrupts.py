"""Pausing and resuming the RunEngine mid-scan, and Ctrl-C (SIGINT, as a user at the terminal
presses it) during a move: the axis is held, where it was."""

from __future__ import annotations

import os
import queue
import signal
import threading

import bluesky.plans as bp
import numpy as np
import pytest
from bluesky.utils import RunEngineInterrupted

from piezod.client import Client


def nth_run_started(d, n: int) -> dict:
    seen = 0
    while True:
        ev = d.wait_event(lambda e: e["kind"] == "run_started")
        seen += 1
        if seen == n:
            return ev


def assert_scan(docs, n: int = 6, tol_nm: float = 2.0) -> None:
    events = docs.events("primary")
    assert [e["data"]["x-setpoint"] for e in events] == list(np.linspace(0, 50, n))
    for e in events:
        assert abs(e["data"]["x"] - e["data"]["x-setpoint"]) <= tol_nm, e["data"]


def test_an_immediate_pause_mid_move_holds_the_axis_and_resume_finishes_the_scan(RE, docs, axis, axis_daemon):
    d = axis_daemon
    x = axis(speed_nm_per_s=20.0)  # 10 nm steps take 0.5 s: the pause comes mid-move, even on a busy machine
    held: list[dict] = []

    def pause_in_third_move():
        run = nth_run_started(d, 3)
        RE.request_pause(defer=False)
        held.append(d.wait_event(lambda e: e.get("run_id") == run["run_id"] and e["kind"].startswith("run_")))

    t = threading.Thread(target=pause_in_third_move)
    t.start()
    with pytest.raises(RunEngineInterrupted):
        RE(bp.scan([x], x, 0, 50, 6))
    t.join(30)
    assert RE.state == "paused"
    assert held and held[0]["kind"] == "run_ended" and "hold" in held[0]["cause"], held
    st = d.status()
    assert st["state"] == "holding" and 10.0 < st["setpoint_nm"] < 20.0, st  # held on the way from 10 to 20 nm
    RE.resume()
    assert RE.state == "idle"
    (stop,) = docs.of("stop")
    assert stop["exit_status"] == "success"
    assert_scan(docs)


def test_a_deferred_pause_stops_at_the_next_point_and_resume_finishes_the_scan(RE, docs, axis, axis_daemon):
    x = axis()
    second = threading.Event()

    def after_second_event(name, doc):  # on the RunEngine's loop: request_pause must come from elsewhere
        if name == "event" and doc["seq_num"] == 2:
            second.set()

    def pause_after_second_event():
        if second.wait(60):
            RE.request_pause(defer=True)

    token = RE.subscribe(after_second_event)
    t = threading.Thread(target=pause_after_second_event)
    t.start()
    with pytest.raises(RunEngineInterrupted):
        RE(bp.scan([x], x, 0, 50, 6))
    t.join(30)
    RE.unsubscribe(token)
    assert RE.state == "paused" and 2 <= len(docs.events("primary")) < 6
    assert axis_daemon.status()["state"] == "holding"
    RE.resume()
    assert_scan(docs)


def test_ctrl_c_twice_during_a_move_holds_the_axis_where_it_was(RE, docs, axis, axis_daemon):
    """Bluesky's SIGINT handler: the first Ctrl-C asks for a pause at the next checkpoint, a second
    one (at least 0.1 s later, as a person presses it) pauses at once — and the RunEngine stops
    (holds) every axis it moved. The move is slow (10 nm in 2.5 s) and the second press comes a
    fifth of the way in, so the hold has 2 s to reach the daemon before the move would end: on a
    loaded machine the RunEngine's stop took more than the 0.25 s an earlier version left it."""
    d = axis_daemon
    x = axis(speed_nm_per_s=4.0)  # 10 nm in 2.5 s
    batches: queue.Queue = queue.Queue()
    pressed: list[dict] = []

    def press_ctrl_c_twice(c: Client):
        run = nth_run_started(d, 2)  # the move from 0 to 10 nm
        os.kill(os.getpid(), signal.SIGINT)
        while True:  # the second press: a fifth of the way (0.5 s later)
            b = batches.get(timeout=30)
            if b.n and b["setpoint_nm"][-1] >= 2.0:
                break
        os.kill(os.getpid(), signal.SIGINT)
        pressed.append(d.wait_event(lambda e: e.get("run_id") == run["run_id"] and e["kind"].startswith("run_")))

    with Client(d.axis, connect=[d.endpoint]) as c:
        c.on_telemetry(batches.put)
        t = threading.Thread(target=press_ctrl_c_twice, args=(c,))
        t.start()
        with pytest.raises(RunEngineInterrupted):
            RE(bp.scan([x], x, 0, 50, 6))
        t.join(30)
    assert pressed and pressed[0]["kind"] == "run_ended" and "hold" in pressed[0]["cause"], pressed
    st = d.status()
    assert st["state"] == "holding" and 2.0 <= st["setpoint_nm"] < 10.0, st
    RE.abort("Ctrl-C")
    (stop,) = docs.of("stop")
    assert stop["exit_status"] == "abort"
    assert d.status()["state"] == "holding"  # still held: abort does not move it
