"""The engine in-process, no daemon: an in-process link, the lab-plate profile, the FL controller
the daemon builds, a scripted driver closing the loop through a Bouc-Wen plant, and a stepped
clock, ticked one ``tick_once`` at a time. Commands go through the link's daemon side exactly as
the daemon posts them (reference into the arena, ``post``, tick until ``answered``), estops
through ``DaemonSide.estop()``.

Every command and every safety trip, with what it does to the output: the state, the fault, the
events the daemon reads (with their causes), and the voltage the driver was given tick by tick —
a ramp to the safe voltage moves at the slew limit, an emergency stop writes it at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from piezod.config import DaemonConfig
from piezod.driver import OK, Reason, Status, error, fault
from piezod.model import kernels
from piezod.model.profile import load_profile
from piezod.runtime.clock import SteppedClock
from piezod.runtime.engine import (
    CAUSE_ARMED_START,
    CAUSE_AT_SAFE,
    CAUSE_COMMAND_BASE,
    CAUSE_FAULT,
    CAUSE_RUN_DONE,
    CAUSE_STALL,
    Engine,
    build_controller,
)
from piezod.runtime.link import CommandRecord, Link
from piezod.runtime.states import Command, Event, Fault, Refusal, State
from piezod.testing import NullController, ScriptedDriver, started

RATE = 10_000.0
DT = 1.0 / RATE
SLEW = 2_000.0  # [V/s]: 0.2 V a tick, so a ramp to safe takes a visible number of ticks
STEP = SLEW * DT
SAFE = 0.0
T0_UNIX = 1_700_000_000.0  # the test clock's t = 0 on the wall clock
NOISE_NM = 0.02
PROFILE = load_profile("lab-plate")
MAX_GAP_TICKS = 100  # safety.max_gap_s = 0.01 s
STREAM_TIMEOUT_TICKS = 100  # safety.stream_timeout_s = 0.01 s
GRACE_TICKS, MAX_ERROR_TICKS = 100, 20  # the defaults: grace_s = 0.01 s, max_error_s = 0.002 s


def cmd(c: Command) -> int:
    return CAUSE_COMMAND_BASE + int(c)


class Plant:
    """The lab plate as the FL controller's model sees it (y = αk·x + (1 − α)Dk·z, z stepped
    exactly over the applied voltage), plus seeded white sensor noise."""

    def __init__(self, seed: int = 1) -> None:
        p = PROFILE.params
        self.p = p.as_array()
        self.ky, self.kz = p.alpha * p.k, (1.0 - p.alpha) * p.D * p.k
        self.z = 0.0
        self.x = SAFE
        self.rng = np.random.default_rng(seed)
        self.clean_nm = 0.0

    def __call__(self, i: int, t: float, voltage_v: float) -> float:
        self.z = kernels.advance(self.p, self.z, voltage_v - self.x, 1e-8)
        self.x = voltage_v
        self.clean_nm = self.ky * voltage_v + self.kz * self.z
        return self.clean_nm + NOISE_NM * self.rng.standard_normal()


class TestClock(SteppedClock):
    """A stepped clock whose t = 0 is at a known unix time, and that can stall: the next wait
    skips ``ticks`` deadlines and counts them as missed (what the real-time clock does after a
    host stall)."""

    __test__ = False

    def __init__(self, dt_s: float, t0_unix: float = T0_UNIX) -> None:
        super().__init__(dt_s)
        self.t0_unix = t0_unix
        self._stall = 0

    def stall(self, ticks: int) -> None:
        self._stall = ticks

    def wait(self) -> float:
        if self._stall:
            self.tick += self._stall
            self.missed += self._stall
            self._stall = 0
        return super().wait()


@dataclass
class Rig:
    engine: Engine
    link: Link
    driver: ScriptedDriver
    clock: TestClock
    plant: Plant
    notes: list[str] = field(default_factory=list)
    log: list[np.ndarray] = field(default_factory=list)  # every event row read so far
    runs: int = 0

    @property
    def d(self):
        return self.link.daemon

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.engine.tick_once()

    def tick_until(self, pred, max_ticks: int) -> int:
        for n in range(1, max_ticks + 1):
            self.engine.tick_once()
            if pred():
                return n
        raise AssertionError(f"not reached within {max_ticks} ticks (state {self.state.name})")

    def command(self, rec: CommandRecord, max_ticks: int = 2) -> Refusal:
        """As the daemon does: post, then (here: tick) until the loop answers."""
        seq = self.d.post(rec)
        for _ in range(max_ticks):
            self.engine.tick_once()
            if (res := self.d.answered(seq)) is not None:
                return res
        raise AssertionError(f"{rec.kind.name} not answered within {max_ticks} ticks")

    def simple(self, c: Command) -> Refusal:
        return self.command(CommandRecord(c))

    def run(self, ref: np.ndarray, start_at: float = math.nan) -> Refusal:
        """As the daemon's submit_run: the reference into the arena's free half, then RUN."""
        self.runs += 1
        half = self.d.write_reference(ref)
        return self.command(CommandRecord(Command.RUN, self.runs, half, ref.size, start_at))

    def events(self) -> list[np.ndarray]:
        new = self.d.new_events()
        self.log.extend(new)
        return new

    def of(self, kind: Event, rows=None) -> list[np.ndarray]:
        self.events()
        return [r for r in (self.log if rows is None else rows) if int(r[2]) == kind]

    @property
    def status(self):
        return self.d.status()

    @property
    def state(self) -> State:
        return State(self.status.state)

    @property
    def written(self) -> list[float]:
        return self.driver.written

    def columns(self) -> dict[str, np.ndarray]:
        return self.link.blocks.ring.columns()


@pytest.fixture
def make_rig():
    links = []

    def make(controller: str = "fl", clock: TestClock | None = None, **safety) -> Rig:
        cfg = DaemonConfig(rate_hz=RATE, realtime={"clock": "stepped"},
                           safety={"slew_v_per_s": SLEW, "max_gap_s": 0.01, "stream_timeout_s": 0.01,
                                   "position_limits_nm": (-120.0, 120.0), **safety})
        link = Link(1 << 14, in_process=True, ref_samples=100_000)
        links.append(link)
        plant = Plant()
        driver = started(ScriptedDriver(plant, safe_voltage_v=SAFE))
        ctl = build_controller(cfg, PROFILE, DT) if controller == "fl" else NullController()
        clock = clock or TestClock(DT)
        rig = Rig(None, link, driver, clock, plant)
        rig.engine = Engine(cfg, link.loop_side(), driver, ctl, PROFILE, clock, notes=rig.notes.append)
        return rig

    yield make
    for link in links:
        link.close()


def ramp(y0: float, y1: float, n_ramp: int = 200, n_hold: int = 50) -> np.ndarray:
    return np.concatenate([np.linspace(y0, y1, n_ramp), np.full(n_hold, float(y1))])


def hold_at(rig: Rig, y_nm: float) -> None:
    """A run to y_nm, finished: the rig holds there in closed loop."""
    assert rig.run(ramp(rig.status.setpoint_nm if rig.state is State.HOLDING else 0.0, y_nm)) is Refusal.OK
    rig.tick_until(lambda: rig.state is State.HOLDING, 400)
    rig.tick(20)
    assert abs(rig.status.position_nm - y_nm) < 1.0


ROUNDING_TICKS = 25  # the last step x + ((safe − x)/dt)·dt can leave ~1e-19 V that decays to 0 over ticks


def assert_ramps_to_safe(volts: list[float], x_from: float) -> int:
    """volts: the writes from the first tick of the ramp on; x_from: the output before it. Full
    slew steps towards safe, then safe and nothing else. Returns the ticks until exactly safe."""
    v = np.array([x_from, *volts])
    n = math.ceil(abs(x_from - SAFE) / STEP - 1e-9)
    assert len(volts) >= n, "the ramp did not reach safe in the ticks given"
    steps = np.diff(v[: n + 1])
    np.testing.assert_allclose(np.abs(steps[:-1]), STEP, rtol=1e-9)  # at the slew limit, not slower
    assert np.all(np.sign(steps) == np.sign(SAFE - x_from))
    assert abs(steps[-1]) <= STEP * (1 + 1e-12)
    assert abs(v[n] - SAFE) < 1e-12  # there, up to rounding
    at = np.flatnonzero(v == SAFE)
    assert at.size and n <= at[0] <= n + ROUNDING_TICKS
    assert np.all(v[at[0]:] == SAFE)  # exactly safe from then on
    assert np.all(np.abs(v[n:] - SAFE) < 1e-12)
    return int(at[0])


# -- a run -------------------------------------------------------------------------------------
def test_a_run_runs_finishes_and_holds_with_its_events(make_rig):
    rig = make_rig()
    ref = ramp(0.0, 60.0)
    rig.tick(5)
    assert rig.run(ref) is Refusal.OK
    st = rig.status
    assert (State(st.state), st.armed) == (State.IDLE, 1)  # armed: it starts on the next tick
    k_taken = int(round(st.t_s / DT))
    rig.tick()
    assert rig.state is State.RUNNING and rig.status.run == 1
    rig.tick_until(lambda: rig.state is State.HOLDING, ref.size)
    rig.tick(50)
    st = rig.status
    assert (st.run, st.armed, st.fault, st.setpoint_nm) == (0, 0, Fault.NONE, ref[-1])
    assert abs(st.position_nm - ref[-1]) < 0.5

    (started_ev,) = rig.of(Event.RUN_STARTED)
    assert int(started_ev[6]) == 1 and int(started_ev[5]) == CAUSE_ARMED_START
    assert started_ev[1] == pytest.approx((k_taken + 1) * DT) and started_ev[8] == pytest.approx(
        T0_UNIX + (k_taken + 1) * DT)
    (finished,) = rig.of(Event.RUN_FINISHED)
    assert int(finished[6]) == 1 and int(finished[5]) == CAUSE_RUN_DONE
    states = [(State(int(r[3])), State(int(r[4])), int(r[5]), int(r[6])) for r in rig.of(Event.STATE)]
    assert states == [(State.IDLE, State.RUNNING, CAUSE_ARMED_START, 1),
                      (State.RUNNING, State.HOLDING, CAUSE_RUN_DONE, 1)]
    assert rig.of(Event.RUN_ENDED) == [] and rig.of(Event.OUTPUT_SAFE) == []

    cols = rig.columns()
    mine = cols["run"] == 1
    assert mine.sum() == ref.size - 1  # one tick per sample, the last one is the rate's end
    np.testing.assert_array_equal(cols["setpoint_nm"][mine], ref[:-1])
    np.testing.assert_array_equal(np.diff(cols["tick"][mine]), 1)
    assert cols["tick"][mine][0] == k_taken + 1
    assert np.all(cols["state"][mine] == State.RUNNING)
    assert np.max(np.abs((cols["position_nm"] - cols["setpoint_nm"])[mine])) < 1.0  # FL tracks
    assert np.all(np.abs(np.diff(rig.written)) <= STEP * (1 + 1e-12))


def test_hold_ends_the_run_and_holds_its_setpoint(make_rig):
    rig = make_rig()
    assert rig.run(ramp(0.0, 80.0, n_ramp=400)) is Refusal.OK
    rig.tick(150)
    assert rig.simple(Command.HOLD) is Refusal.OK
    st = rig.status
    assert State(st.state) is State.HOLDING and st.run == 0
    held = st.setpoint_nm
    assert 20.0 < held < 60.0  # mid-ramp
    n = len(rig.written)
    rig.tick(300)
    cols = rig.columns()
    tail = cols["setpoint_nm"][-300:]
    assert np.all(tail == held)
    assert abs(rig.status.position_nm - held) < 0.5
    assert min(rig.written[n:]) > 1.0  # closed-loop hold: the output is not ramped to safe
    (ended,) = rig.of(Event.RUN_ENDED)
    assert (int(ended[5]), int(ended[6]), int(ended[7])) == (cmd(Command.HOLD), 1, 0)
    assert rig.of(Event.RUN_FINISHED) == []
    assert rig.simple(Command.HOLD) is Refusal.NOT_APPLICABLE  # already holding


def test_stop_ramps_to_safe_at_the_slew_limit_then_idles(make_rig):
    rig = make_rig()
    hold_at(rig, 100.0)
    x0 = rig.written[-1]
    assert x0 > 5.0
    n = len(rig.written)
    rig.events()
    assert rig.simple(Command.STOP) is Refusal.OK  # taken after the tick: the ramp starts on the next
    assert rig.state is State.STOPPING
    ticks = rig.tick_until(lambda: rig.state is State.IDLE, 100)
    rig.tick(30)
    took = assert_ramps_to_safe(rig.written[n + 1:], rig.written[n])
    assert ticks == took
    st = rig.status
    assert (State(st.state), st.fault, st.voltage_v) == (State.IDLE, Fault.NONE, SAFE)
    states = [(State(int(r[3])), State(int(r[4])), int(r[5])) for r in rig.of(Event.STATE)][-2:]
    assert states == [(State.HOLDING, State.STOPPING, cmd(Command.STOP)), (State.STOPPING, State.IDLE, CAUSE_AT_SAFE)]
    (safe,) = rig.of(Event.OUTPUT_SAFE)
    assert safe[9] == SAFE


def test_stop_during_a_run_ends_it(make_rig):
    rig = make_rig()
    assert rig.run(ramp(0.0, 80.0)) is Refusal.OK
    rig.tick(100)
    assert rig.simple(Command.STOP) is Refusal.OK
    (ended,) = rig.of(Event.RUN_ENDED)
    assert (int(ended[5]), int(ended[6])) == (cmd(Command.STOP), 1)
    rig.tick_until(lambda: rig.state is State.IDLE, 100)
    assert rig.of(Event.RUN_FINISHED) == []
    assert rig.simple(Command.STOP) is Refusal.OK  # stop while idle: nothing to do
    assert rig.status.voltage_v == SAFE


# -- emergency stop, reset --------------------------------------------------------------------
def into(rig: Rig, state: State) -> None:
    if state is State.IDLE:
        rig.tick(10)
    elif state is State.RUNNING:
        assert rig.run(ramp(0.0, 100.0, n_ramp=400)) is Refusal.OK
        rig.tick(300)
    elif state is State.STREAMING:
        hold_at(rig, 100.0)
        assert rig.simple(Command.STREAM) is Refusal.OK
        rig.tick(5)
    elif state is State.HOLDING:
        hold_at(rig, 100.0)
    elif state is State.STOPPING:
        hold_at(rig, 100.0)
        assert rig.simple(Command.STOP) is Refusal.OK
        rig.tick(3)
    elif state is State.FAULT:  # still ramping to safe
        hold_at(rig, 100.0)
        rig.driver.results = [error(Reason.SENSOR_SATURATED)]
        rig.tick(5)
    assert rig.state is state


@pytest.mark.parametrize("state", list(State), ids=[s.name for s in State])
def test_estop_writes_the_safe_voltage_in_the_same_tick_in_every_state(make_rig, state):
    rig = make_rig()
    into(rig, state)
    was_fault = rig.status.fault
    x_before = rig.written[-1]
    assert (x_before != SAFE) == (state is not State.IDLE)
    rig.events()
    seen_before = len(rig.log)
    n = len(rig.written)
    k = rig.clock.tick
    nth = rig.d.estop()
    rig.tick()
    assert rig.d.estop_acked(nth)
    assert rig.written[n:] == [SAFE, SAFE]  # at once (the estop), then the tick's own write
    st = rig.status
    assert State(st.state) is State.FAULT and st.voltage_v == SAFE
    assert st.fault == (was_fault if state is State.FAULT else Fault.ESTOP)  # the first fault stands
    rig.events()
    new = rig.log[seen_before:]
    transitions = [r for r in new if int(r[2]) == Event.STATE]
    assert [(State(int(r[3])), int(r[5]), int(r[7])) for r in transitions] == [
        (state, cmd(Command.ESTOP), Fault.ESTOP)]
    if state is State.RUNNING:
        (ended,) = rig.of(Event.RUN_ENDED, new)
        assert (int(ended[5]), int(ended[7])) == (cmd(Command.ESTOP), Fault.ESTOP)
    (safe,) = rig.of(Event.OUTPUT_SAFE, new)
    assert safe[1] == pytest.approx(k * DT) and safe[9] == SAFE  # in the estop's own tick
    rig.tick(20)
    assert set(rig.written[n:]) == {SAFE}
    assert len(rig.of(Event.OUTPUT_SAFE, rig.log[seen_before:])) == 1  # once


def test_reset_recovers_the_driver_and_idles(make_rig):
    rig = make_rig()
    into(rig, State.FAULT)
    assert rig.simple(Command.RUN) is Refusal.IN_FAULT  # a bare record: the loop refuses it in fault
    assert rig.driver.recovers == 0
    out_before = len(rig.driver.output_v)
    assert rig.simple(Command.RESET) is Refusal.OK
    assert rig.driver.recovers == 1
    # the reset tick's own write (still ramping), then the safe output recover() drove itself
    assert rig.driver.output_v[out_before] > 1.0 and rig.driver.output_v[out_before + 1] == SAFE
    st = rig.status
    assert (State(st.state), st.fault, st.voltage_v) == (State.IDLE, Fault.NONE, SAFE)
    (last,) = rig.of(Event.STATE)[-1:]
    assert (State(int(last[3])), State(int(last[4])), int(last[5])) == (State.FAULT, State.IDLE,
                                                                         cmd(Command.RESET))
    rig.tick(50)
    assert rig.state is State.IDLE  # the sensor checks start afresh: no trip from the old history
    hold_at(rig, 50.0)
    assert rig.simple(Command.RESET) is Refusal.NOT_APPLICABLE
    assert rig.driver.recovers == 1


def test_a_reset_gives_the_sensor_checks_a_fresh_history(make_rig):
    rig = make_rig()
    hold_at(rig, 110.0)
    plant = rig.plant
    rig.driver.readings = lambda i, t, v: math.nan  # a dropout …
    rig.tick(60)  # … trips; the output ramps to safe while the plate moves unseen
    assert rig.status.fault == Fault.SENSOR_NONFINITE and rig.status.voltage_v == SAFE
    assert rig.simple(Command.RESET) is Refusal.OK  # the sensor still out
    rig.tick(3)  # three more bad readings: the count started again from zero
    rig.driver.readings = plant  # back, more than max_jump_nm from its last reading before the dropout
    rig.tick(50)
    assert rig.state is State.IDLE and rig.status.fault == Fault.NONE
    assert abs(rig.status.position_nm - 110.0) > 100.0
    rig.driver.readings = lambda i, t, v: math.nan  # out again
    taken = rig.tick_until(lambda: rig.state is State.FAULT, 20)
    assert taken == 6 and rig.status.fault == Fault.SENSOR_NONFINITE


def test_a_reset_the_device_refuses_stays_in_fault_and_says_why(make_rig):
    rig = make_rig()
    into(rig, State.FAULT)
    rig.driver.recover_error = RuntimeError("amplifier latched")
    assert rig.simple(Command.RESET) is Refusal.FAILED
    assert rig.state is State.FAULT and rig.status.fault == Fault.SENSOR_SATURATED
    assert rig.notes[-1] == "driver: recover failed: RuntimeError: amplifier latched"
    rig.driver.recover_error = None
    assert rig.simple(Command.RESET) is Refusal.OK
    assert rig.state is State.IDLE


# -- streaming --------------------------------------------------------------------------------
def test_stream_follows_the_newest_setpoint_and_coalesces(make_rig):
    rig = make_rig()
    rig.tick(20)
    rig.d.put_setpoint(77.0)  # before the stream: not applied (a stream starts from the next one)
    assert rig.simple(Command.STREAM) is Refusal.OK
    assert rig.state is State.STREAMING
    (tr,) = rig.of(Event.STATE)
    assert (State(int(tr[3])), State(int(tr[4])), int(tr[5])) == (State.IDLE, State.STREAMING,
                                                                   cmd(Command.STREAM))
    rig.tick(10)
    assert abs(rig.status.setpoint_nm) < 0.2  # held where the plate was
    seq0 = rig.d.sample_seq()
    for k in range(12):
        rig.d.put_setpoint(30.0 + k)  # two between ticks: only the newest is applied
        rig.d.put_setpoint(40.0 + k)
        rig.tick(50)  # within the watchdog's 100 ticks
    cols = rig.columns()
    sp = cols["setpoint_nm"][-(rig.d.sample_seq() - seq0):]
    applied = set(np.unique(sp[1:]))
    assert applied == {40.0 + k for k in range(12)}
    assert rig.state is State.STREAMING and rig.status.fault == Fault.NONE
    assert abs(rig.status.position_nm - 51.0) < 0.5
    assert rig.simple(Command.RUN) is Refusal.BUSY
    assert rig.simple(Command.STREAM) is Refusal.BUSY
    assert rig.simple(Command.HOLD) is Refusal.OK
    rig.tick(200)  # no setpoints while holding: no watchdog
    assert rig.state is State.HOLDING and rig.status.setpoint_nm == 51.0


# -- the safety trips -------------------------------------------------------------------------
def offset_from_plant(rig: Rig, offset_nm: float):
    return lambda i, t, v: rig.plant(i, t, v) + offset_nm


def frozen_at(rig: Rig, offset_nm: float):
    """A reading stuck near the hold setpoint + offset: the plate no longer answers."""
    y = rig.status.setpoint_nm + offset_nm
    rng = np.random.default_rng(5)
    return lambda i, t, v: y + NOISE_NM * rng.standard_normal()


# name: (fault, inject(rig) before the tick it acts on, ticks until the trip (the trip tick
# included), whether the ramp starts in the trip tick itself)
TRIPS = {
    "nonfinite": (Fault.SENSOR_NONFINITE, lambda r: setattr(r.driver, "readings", lambda i, t, v: math.nan),
                  6, True),  # max_bad_readings = 5: the sixth NaN in a row
    "stale": (Fault.SENSOR_STALE, lambda r: setattr(r.driver, "readings", [r.status.setpoint_nm + 0.01]),
              202, True),  # stale_ticks = 200: the first, then 201 repeats
    "out_of_range": (Fault.SENSOR_OUT_OF_RANGE, lambda r: setattr(r.driver, "readings", offset_from_plant(r, 25.0)),
                     1, True),  # 125 nm, outside (-120, 120); a jump of 25 nm only
    "jump": (Fault.SENSOR_JUMP, lambda r: setattr(r.driver, "readings", offset_from_plant(r, -101.0)),
             1, True),  # max_jump_nm = 100, the reading still in range
    "saturation": (Fault.SENSOR_SATURATED,
                   lambda r: setattr(r.driver, "results", [error(Reason.SENSOR_SATURATED)]),
                   1, True),
    "driver_fault": (Fault.DRIVER_FAULT,
                     lambda r: setattr(r.driver, "results", [fault(Reason.DEVICE_FAULT)]),
                     1, True),
    "tracking": (Fault.TRACKING_ERROR, lambda r: setattr(r.driver, "readings", frozen_at(r, -30.0)),
                 MAX_ERROR_TICKS + 1, True),  # past the grace (the run's): above 20 nm for more than 20 ticks
    "stream_watchdog": (Fault.STREAM_WATCHDOG, lambda r: r.simple(Command.STREAM),
                        STREAM_TIMEOUT_TICKS + 1, False),  # checked after the tick's write
    "stall": (Fault.LOOP_STALL, lambda r: r.clock.stall(MAX_GAP_TICKS + 50), 1, True),  # before the tick
}


@pytest.mark.parametrize("name", list(TRIPS))
def test_a_safety_trip_faults_and_ramps_to_safe_at_the_slew_limit(make_rig, name):
    code, inject, ticks_to_trip, same_tick = TRIPS[name]
    rig = make_rig()
    hold_at(rig, 100.0)
    rig.events()
    seen = len(rig.log)
    inject(rig)
    n = len(rig.written)
    taken = rig.tick_until(lambda: rig.state is State.FAULT, ticks_to_trip + 5)
    assert taken == ticks_to_trip
    assert rig.status.fault == code
    # the ramp: from the trip tick's write on (or the next tick's, for a check made after the write)
    first = n + ticks_to_trip - (1 if same_tick else 0)
    rig.tick(60)
    ramp_ticks = assert_ramps_to_safe(rig.written[first:], rig.written[first - 1])
    assert rig.written[first - 1] > 5.0 and ramp_ticks > 20
    st = rig.status
    assert (State(st.state), st.fault, st.voltage_v) == (State.FAULT, code, SAFE)
    rig.events()
    new = rig.log[seen:]
    (tr,) = [r for r in new if int(r[2]) == Event.STATE and int(r[4]) == State.FAULT]
    assert State(int(tr[3])) is (State.STREAMING if name == "stream_watchdog" else State.HOLDING)
    assert int(tr[7]) == code
    assert int(tr[5]) == (CAUSE_STALL if name == "stall" else CAUSE_FAULT)
    if name == "stall":
        assert tr[9] == pytest.approx((MAX_GAP_TICKS + 50 + 1) * DT)  # the gap [s] in the event's arg
    (safe,) = rig.of(Event.OUTPUT_SAFE, new)  # once, when the output got there
    t_safe = rig.columns()["t_s"][rig.columns()["voltage_v"] == SAFE]
    assert safe[9] == SAFE and int(safe[7]) == code
    assert safe[1] == pytest.approx(t_safe[t_safe > tr[1] - 1e-12].min())
    if name == "driver_fault":
        assert rig.notes == ["driver: scripted device fault"]
    assert rig.simple(Command.HOLD) is Refusal.IN_FAULT


def test_fewer_bad_readings_than_the_limit_do_not_trip(make_rig):
    rig = make_rig()
    hold_at(rig, 100.0)
    plant = rig.plant
    rig.driver.readings = lambda i, t, v: math.nan if rig.driver.reads <= bad_until else plant(i, t, v)
    bad_until = rig.driver.reads + 5  # five NaN readings: max_bad_readings
    rig.tick(100)
    assert rig.state is State.HOLDING and rig.status.fault == Fault.NONE


def test_the_same_reading_up_to_stale_ticks_does_not_trip(make_rig):
    rig = make_rig()
    hold_at(rig, 100.0)
    rig.driver.readings = [rig.status.setpoint_nm + 0.01]
    rig.tick(201)  # the first, then 200 repeats
    assert rig.state is State.HOLDING
    rig.tick()
    assert rig.status.fault == Fault.SENSOR_STALE


def test_a_jump_at_the_limit_does_not_trip_the_jump_check(make_rig):
    rig = make_rig()
    hold_at(rig, 100.0)
    rig.driver.readings = offset_from_plant(rig, -99.0)
    rig.tick()
    assert rig.state is State.HOLDING


def test_the_tracking_check_waits_for_the_grace_period_of_a_run(make_rig):
    rig = make_rig()
    rig.driver.readings = frozen_at(rig, 0.0)  # the plate does not move
    assert rig.run(np.full(1000, 30.0)) is Refusal.OK  # 30 nm away from the start
    taken = rig.tick_until(lambda: rig.state is State.FAULT, 400)
    assert taken == GRACE_TICKS + MAX_ERROR_TICKS + 1  # the run's first tick is the second tick here
    assert rig.status.fault == Fault.TRACKING_ERROR
    (ended,) = rig.of(Event.RUN_ENDED)
    assert (int(ended[5]), int(ended[6]), int(ended[7])) == (CAUSE_FAULT, 1, Fault.TRACKING_ERROR)


def test_a_trip_during_a_run_ends_it_with_the_fault(make_rig):
    rig = make_rig()
    assert rig.run(ramp(0.0, 100.0, n_ramp=400)) is Refusal.OK
    rig.tick(200)
    rig.driver.results = [error(Reason.SENSOR_SATURATED)]
    rig.tick()
    assert rig.state is State.FAULT
    (ended,) = rig.of(Event.RUN_ENDED)
    assert (int(ended[5]), int(ended[6]), int(ended[7])) == (CAUSE_FAULT, 1, Fault.SENSOR_SATURATED)
    assert rig.status.run == 0


def test_a_stall_during_a_run_ends_it_and_faults_with_the_gap(make_rig):
    rig = make_rig()
    assert rig.run(ramp(0.0, 100.0, n_ramp=400)) is Refusal.OK
    rig.tick(200)
    rig.clock.stall(300)
    rig.tick()
    st = rig.status
    assert (State(st.state), st.fault) == (State.FAULT, Fault.LOOP_STALL)
    (ended,) = rig.of(Event.RUN_ENDED)
    assert (int(ended[5]), int(ended[7])) == (CAUSE_STALL, Fault.LOOP_STALL)
    (tr,) = rig.of(Event.STATE)[-1:]
    assert (int(tr[5]), int(tr[7]), tr[9]) == (CAUSE_STALL, Fault.LOOP_STALL, pytest.approx(301 * DT))
    assert rig.of(Event.STALL) == []


def test_a_stall_in_idle_is_a_warning_only(make_rig):
    rig = make_rig()
    rig.tick(10)
    rig.clock.stall(MAX_GAP_TICKS)  # not longer than max_gap_s: nothing
    rig.tick()
    assert rig.of(Event.STALL) == []
    rig.clock.stall(MAX_GAP_TICKS + 1)
    rig.tick()
    (stall,) = rig.of(Event.STALL)
    assert stall[9] == pytest.approx((MAX_GAP_TICKS + 2) * DT)
    assert int(stall[5]) == CAUSE_STALL and int(stall[7]) == Fault.LOOP_STALL
    st = rig.status
    assert (State(st.state), st.fault) == (State.IDLE, Fault.NONE)
    assert rig.of(Event.STATE) == []
    assert rig.status.missed == 2 * MAX_GAP_TICKS + 1


# -- commands the daemon cancelled, armed runs, shutdown --------------------------------------
def test_a_command_the_daemon_cancelled_never_executes(make_rig):
    rig = make_rig()
    hold_at(rig, 100.0)
    rig.events()
    seq = rig.d.post(CommandRecord(Command.STOP))
    assert rig.d.cancel()  # the daemon gave up waiting before the loop took it
    rig.tick(20)
    assert rig.d.answered(seq) is None
    assert rig.state is State.HOLDING and rig.events() == []
    half = rig.d.write_reference(ramp(100.0, 50.0))
    seq = rig.d.post(CommandRecord(Command.RUN, 9, half, 250))
    assert rig.d.cancel()
    rig.tick(300)
    assert rig.d.answered(seq) is None
    assert rig.state is State.HOLDING and rig.status.armed == 0 and rig.events() == []
    assert rig.simple(Command.STOP) is Refusal.OK  # the next command is taken as usual


def test_a_run_armed_for_a_start_time_starts_on_its_tick(make_rig):
    rig = make_rig()
    assert rig.engine.unix_of_tick(0) == T0_UNIX
    hold_at(rig, 20.0)
    k_start = 1000  # 0.1 s after the clock's t = 0
    assert rig.clock.tick < k_start - 100
    assert rig.run(ramp(20.0, 40.0), start_at=T0_UNIX + k_start * DT) is Refusal.OK
    st = rig.status
    assert (State(st.state), st.armed, st.run) == (State.HOLDING, 2, 0)
    assert rig.run(ramp(20.0, 40.0)) is Refusal.BUSY  # a second run while one is armed
    assert rig.simple(Command.STREAM) is Refusal.BUSY
    rig.tick_until(lambda: rig.state is State.RUNNING, k_start)
    (started_ev,) = rig.of(Event.RUN_STARTED)[1:]
    assert int(started_ev[6]) == 2
    assert started_ev[1] == pytest.approx(k_start * DT) and started_ev[8] == pytest.approx(T0_UNIX + k_start * DT)
    cols = rig.columns()
    assert cols["tick"][cols["run"] == 2][0] == k_start
    assert np.all(cols["state"][(cols["tick"] < k_start) & (cols["tick"] > 400)] == State.HOLDING)


def test_stop_cancels_an_armed_run(make_rig):
    rig = make_rig()
    rig.tick(10)
    assert rig.run(ramp(0.0, 40.0), start_at=T0_UNIX + 0.05) is Refusal.OK
    assert rig.status.armed == 1
    assert rig.simple(Command.STOP) is Refusal.OK
    assert rig.status.armed == 0 and rig.state is State.IDLE
    (ended,) = rig.of(Event.RUN_ENDED)
    assert (int(ended[5]), int(ended[6])) == (cmd(Command.STOP), 1)
    rig.tick(1000)  # past its start time: it never starts
    assert rig.of(Event.RUN_STARTED) == [] and rig.state is State.IDLE
    assert not np.any(rig.columns()["run"] == 1)


def test_an_estop_cancels_an_armed_run(make_rig):
    rig = make_rig()
    hold_at(rig, 50.0)
    assert rig.run(ramp(50.0, 40.0), start_at=T0_UNIX + 0.2) is Refusal.OK
    rig.d.estop()
    rig.tick()
    (ended,) = rig.of(Event.RUN_ENDED)[-1:]
    assert (int(ended[6]), int(ended[7])) == (2, Fault.ESTOP)
    assert rig.status.armed == 0
    rig.tick(2000)
    assert [int(r[6]) for r in rig.of(Event.RUN_STARTED)] == [1]


def test_shutdown_ramps_to_safe_refuses_new_work_and_exits_once_safe(make_rig):
    rig = make_rig()
    hold_at(rig, 100.0)
    n = len(rig.written)
    assert rig.simple(Command.SHUTDOWN) is Refusal.OK
    assert rig.state is State.STOPPING and not rig.engine.exit
    assert rig.run(ramp(100.0, 50.0)) is Refusal.BUSY
    assert rig.simple(Command.STREAM) is Refusal.BUSY
    rig.tick_until(lambda: rig.engine.exit, 100)
    assert rig.state is State.IDLE and rig.status.voltage_v == SAFE
    x_from = rig.written[n]
    assert_ramps_to_safe(rig.written[n + 1:], x_from)
    assert x_from > 5.0
    states = [(State(int(r[3])), State(int(r[4])), int(r[5])) for r in rig.of(Event.STATE)][-2:]
    assert states == [(State.HOLDING, State.STOPPING, cmd(Command.SHUTDOWN)),
                      (State.STOPPING, State.IDLE, CAUSE_AT_SAFE)]


def test_the_null_controller_holds_still_in_closed_loop(make_rig):
    rig = make_rig(controller="null")
    assert rig.simple(Command.STREAM) is Refusal.OK
    rig.d.put_setpoint(50.0)
    rig.tick(50)
    assert set(rig.written) == {SAFE} and rig.state is State.STREAMING


def test_the_scripted_driver_follows_its_scripts():
    d = started(ScriptedDriver([1.0, 2.0], results=[OK, error(Reason.SENSOR_DROPOUT)]))
    got = [(d.read(k * DT, DT).status, d.position_nm) for k in range(3)]
    assert got == [(Status.OK, 1.0), (Status.ERROR, 2.0), (Status.OK, 2.0)]  # the last reading repeats
    d.readings = lambda i, t, v: 10.0 * i + v  # i counts from the new script
    d.results = [fault(Reason.DEVICE_FAULT)]
    d.write(0.0, DT, 0.5)
    assert d.read(0.0, DT).status is Status.FAULT and d.position_nm == 0.5
    assert d.last_error == "scripted device fault"
    assert d.read(0.0, DT).status is Status.OK and d.position_nm == 10.5 and d.reads == 5
    d.recover()
    assert d.recovers == 1 and d.output_v[-1] == SAFE and d.last_error == ""
    d.recover_error = OSError("gone")
    with pytest.raises(OSError, match="gone"):
        d.recover()
    assert d.recovers == 2
