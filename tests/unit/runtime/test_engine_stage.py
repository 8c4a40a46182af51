"""The engine of a stage of several axes, in-process with scripted drivers and a stepped clock:
one tick reads, computes and writes every axis; a fault on one axis brings every axis to its
safe ramp in that same tick; the ring publishes a tick with all its axes or not at all."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezod.config import DaemonConfig
from piezod.model.profile import load_profile
from piezod.runtime.clock import SteppedClock
from piezod.runtime.engine import Engine
from piezod.runtime.link import CommandRecord, Link
from piezod.runtime.ring import COLUMNS
from piezod.runtime.states import Command, Event, Fault, Refusal, State
from piezod.testing import NullController, ScriptedDriver, started

RATE = 10_000.0
DT = 1.0 / RATE
SLEW = 20_000.0
STEP_V = SLEW * DT  # 2 V a tick
PROFILE = load_profile("lab-plate")
U, V, STATE = COLUMNS.index("u_v_per_s"), COLUMNS.index("voltage_v"), COLUMNS.index("state")


class Tracking:
    """A controller that asks for a fixed rate [V/s] while tracking: something to see move."""

    name = "tracking"
    z = math.nan

    def __init__(self, rate_v_per_s: float) -> None:
        self.rate = rate_v_per_s

    def reset(self, x0_v, y0_nm, dt_s) -> None:
        pass

    def update(self, t_s, dt_s, y_nm, ym_nm, ym_next_nm, x_applied_v) -> float:
        return self.rate

    def describe(self) -> dict:
        return {"controller": self.name}


def make_stage(n_axes: int = 2, controllers=None):
    axes = {name: {} for name in "xyz"[:n_axes]}
    cfg = DaemonConfig.model_validate({"stage": "st", "axes": axes, "rate_hz": RATE, "realtime": {"clock": "stepped"},
                                       "safety": {"slew_v_per_s": SLEW, "max_bad_readings": 2,
                                                  "position_limits_nm": (-120.0, 120.0), "max_gap_s": 0.01}})
    link = Link(1 << 12, in_process=True, ref_samples=10_000, n_axes=n_axes)
    # readings that change every tick (a constant one would trip the staleness check)
    drivers = [started(ScriptedDriver(readings=lambda i, t, v: 0.01 * (i % 7))) for _ in range(n_axes)]
    ctls = controllers or [NullController() for _ in range(n_axes)]
    engine = Engine(cfg, link.loop_side(), drivers, ctls, [PROFILE] * n_axes, SteppedClock(DT))
    return engine, link, drivers


def run(engine, link, refs) -> Refusal:
    d = link.daemon
    for a, r in enumerate(refs):
        half = d.write_reference(np.asarray(r, dtype=float), a)
    seq = d.post(CommandRecord(Command.RUN, 1, half, len(refs[0])))
    while d.answered(seq) is None:
        engine.tick_once()
    return d.answered(seq)


def test_every_tick_is_published_with_every_axis():
    engine, link, drivers = make_stage(3)
    try:
        for _ in range(50):
            engine.tick_once()
        d = link.daemon
        assert d.sample_seq() == 50  # once per tick, not once per axis
        ticks = d.ticks(0, 50)
        assert ticks.shape == (50, 3, len(COLUMNS))
        for a in range(3):  # each axis's row of each tick is that tick's
            assert np.array_equal(ticks[:, a, COLUMNS.index("tick")], np.arange(50))
        assert all(drv.reads == 50 and len(drv.written) >= 50 for drv in drivers)
        st = d.status()
        assert len(st.axes) == 3 and st.fault_axis == 0
    finally:
        link.close()


def test_a_fault_on_one_axis_brings_every_axis_to_safe_in_the_same_tick():
    engine, link, drivers = make_stage(2, [Tracking(5_000.0), Tracking(-5_000.0)])
    try:
        assert run(engine, link, [np.zeros(2000), np.zeros(2000)]) is Refusal.OK
        for _ in range(12):  # both axes ramp their voltage away from 0 V: x up, y down (0.5 V a tick)
            engine.tick_once()
        start = link.daemon.sample_seq()
        drivers[1].readings = (math.nan,)  # y loses its sensor
        for _ in range(10):
            engine.tick_once()
        ticks = link.daemon.ticks(start, start + 10)
        k = 2  # the third bad reading trips (safety.max_bad_readings = 2)
        x_before, y_before = ticks[k - 1, 0, V], ticks[k - 1, 1, V]
        assert x_before > 2 * STEP_V and y_before < -2 * STEP_V
        # the trip tick: x ramps to safe too (its u is the ramp's, not its controller's +5000 V/s)
        assert ticks[k - 1, 0, U] == 5_000.0
        assert ticks[k, 0, U] == pytest.approx(-x_before / DT) and ticks[k, 0, V] == pytest.approx(x_before - STEP_V)
        assert ticks[k, 1, U] == pytest.approx(-y_before / DT) and ticks[k, 1, V] == pytest.approx(y_before + STEP_V)
        assert ticks[k + 1, 0, STATE] == State.FAULT and ticks[k + 1, 1, STATE] == State.FAULT
        st = link.daemon.status()
        assert st.state == State.FAULT and st.fault == Fault.SENSOR_NONFINITE and st.fault_axis == 2  # y: index 1 + 1
        ev = [e for e in link.daemon.new_events() if int(e[2]) == Event.STATE and int(e[4]) == State.FAULT]
        assert ev and int(ev[-1][10]) == 2  # the event names the axis
        for _ in range(20):
            engine.tick_once()
        assert link.daemon.status().axes[0][0] == 0.0 and link.daemon.status().axes[1][0] == 0.0
    finally:
        link.close()


def test_a_stage_wide_fault_names_no_axis_and_reset_clears_every_axis():
    engine, link, _ = make_stage(2)
    try:
        for _ in range(5):
            engine.tick_once()
        link.daemon.estop()
        engine.tick_once()
        st = link.daemon.status()
        assert st.fault == Fault.ESTOP and st.fault_axis == 0
        seq = link.daemon.post(CommandRecord(Command.RESET))
        while link.daemon.answered(seq) is None:
            engine.tick_once()
        assert link.daemon.answered(seq) is Refusal.OK
        st = link.daemon.status()
        assert st.state == State.IDLE and st.fault == Fault.NONE and all(c.fault == Fault.NONE for c in engine.cores)
    finally:
        link.close()


def test_streamed_setpoints_reach_each_axis_and_an_unnamed_axis_keeps_its_last():
    engine, link, _ = make_stage(2)
    try:
        seq = link.daemon.post(CommandRecord(Command.STREAM))
        while link.daemon.answered(seq) is None:
            engine.tick_once()
        link.daemon.put_setpoint([10.0, -20.0])
        engine.tick_once()
        link.daemon.put_setpoint([None, -5.0])
        engine.tick_once()
        st = link.daemon.status()
        assert [a[2] for a in st.axes] == [10.0, -5.0]
    finally:
        link.close()


def test_a_stage_needs_as_many_drivers_as_axes():
    cfg = DaemonConfig.model_validate({"axes": {"x": {}, "y": {}}, "realtime": {"clock": "stepped"}})
    link = Link(1 << 10, in_process=True, ref_samples=100, n_axes=2)
    try:
        with pytest.raises(ValueError, match="a stage of 2 axes"):
            Engine(cfg, link.loop_side(), [started(ScriptedDriver())], [NullController()], [PROFILE],
                   SteppedClock(DT))
    finally:
        link.close()
