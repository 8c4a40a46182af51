"""The supervisor's state machine, pure: every (situation, event) pair against an expectation
table written here by hand — not derived from ``supervisor.TABLE`` — and the sequences the
daemon's users rely on (a run armed then started, a cancelled arming, estop, reset, shutdown).

A situation is (state, armed, exiting). The expectation covers every situation reachable from
rest; a test walks the machine from ``Situation()`` and checks that it reaches exactly those.
"""

from __future__ import annotations

import pytest

from piezod.runtime.states import Refusal, State
from piezod.runtime.supervisor import Action, Decision, Ev, Situation, step

S, A, E, R = State, Action, Ev, Refusal


def ok(state: State, *actions: Action, armed: bool | None = None, exiting: bool | None = None):
    """Taken: the next state and the actions in order; armed/exiting None = unchanged."""
    return ("ok", state, actions, armed, exiting)


# (state, armed, exiting) → {event: ok(...) or the refusal}
EXPECT: dict[tuple[State, bool, bool], dict[Ev, tuple | Refusal]] = {
    (S.IDLE, False, False): {
        E.RUN: ok(S.IDLE, A.ARM, armed=True),
        E.STOP: ok(S.IDLE),
        E.HOLD: R.NOT_APPLICABLE,
        E.ESTOP: ok(S.FAULT, A.SAFE_NOW),
        E.RESET: R.NOT_APPLICABLE,
        E.STREAM: ok(S.STREAMING, A.HOLD_HERE),
        E.SHUTDOWN: ok(S.STOPPING, A.SAFE_RAMP, exiting=True),
        E.START_TIME: R.NOT_APPLICABLE,
        E.RUN_DONE: R.NOT_APPLICABLE,
        E.AT_SAFE: ok(S.IDLE),
        E.TRIP: ok(S.FAULT, A.SAFE_RAMP),
        E.STALL: ok(S.IDLE, A.WARN),  # the output is safe already: a warning only
    },
    (S.RUNNING, False, False): {
        E.RUN: R.BUSY,
        E.STOP: ok(S.STOPPING, A.END, A.SAFE_RAMP),
        E.HOLD: ok(S.HOLDING, A.END, A.HOLD_SETPOINT),
        E.ESTOP: ok(S.FAULT, A.END, A.SAFE_NOW),
        E.RESET: R.NOT_APPLICABLE,
        E.STREAM: R.BUSY,
        E.SHUTDOWN: ok(S.STOPPING, A.END, A.SAFE_RAMP, exiting=True),
        E.START_TIME: R.NOT_APPLICABLE,
        E.RUN_DONE: ok(S.HOLDING, A.FINISH, A.HOLD_SETPOINT),
        E.AT_SAFE: ok(S.RUNNING),
        E.TRIP: ok(S.FAULT, A.END, A.SAFE_RAMP),
        E.STALL: ok(S.FAULT, A.END, A.SAFE_RAMP),
    },
    (S.STREAMING, False, False): {
        E.RUN: R.BUSY,
        E.STOP: ok(S.STOPPING, A.SAFE_RAMP),
        E.HOLD: ok(S.HOLDING, A.HOLD_SETPOINT),
        E.ESTOP: ok(S.FAULT, A.SAFE_NOW),
        E.RESET: R.NOT_APPLICABLE,
        E.STREAM: R.BUSY,
        E.SHUTDOWN: ok(S.STOPPING, A.SAFE_RAMP, exiting=True),
        E.START_TIME: R.NOT_APPLICABLE,
        E.RUN_DONE: R.NOT_APPLICABLE,
        E.AT_SAFE: ok(S.STREAMING),
        E.TRIP: ok(S.FAULT, A.SAFE_RAMP),
        E.STALL: ok(S.FAULT, A.SAFE_RAMP),
    },
    (S.HOLDING, False, False): {
        E.RUN: ok(S.HOLDING, A.ARM, armed=True),
        E.STOP: ok(S.STOPPING, A.SAFE_RAMP),
        E.HOLD: R.NOT_APPLICABLE,
        E.ESTOP: ok(S.FAULT, A.SAFE_NOW),
        E.RESET: R.NOT_APPLICABLE,
        E.STREAM: ok(S.STREAMING, A.HOLD_HERE),
        E.SHUTDOWN: ok(S.STOPPING, A.SAFE_RAMP, exiting=True),
        E.START_TIME: R.NOT_APPLICABLE,
        E.RUN_DONE: R.NOT_APPLICABLE,
        E.AT_SAFE: ok(S.HOLDING),
        E.TRIP: ok(S.FAULT, A.SAFE_RAMP),
        E.STALL: ok(S.FAULT, A.SAFE_RAMP),
    },
    (S.STOPPING, False, False): {
        E.RUN: ok(S.STOPPING, A.ARM, armed=True),
        E.STOP: R.NOT_APPLICABLE,
        E.HOLD: R.NOT_APPLICABLE,
        E.ESTOP: ok(S.FAULT, A.SAFE_NOW),
        E.RESET: R.NOT_APPLICABLE,
        E.STREAM: R.BUSY,
        E.SHUTDOWN: ok(S.STOPPING, A.SAFE_RAMP, exiting=True),
        E.START_TIME: R.NOT_APPLICABLE,
        E.RUN_DONE: R.NOT_APPLICABLE,
        E.AT_SAFE: ok(S.IDLE),
        E.TRIP: ok(S.FAULT, A.SAFE_RAMP),
        E.STALL: ok(S.STOPPING, A.WARN),
    },
    (S.FAULT, False, False): {
        E.RUN: R.IN_FAULT,
        E.STOP: R.IN_FAULT,
        E.HOLD: R.IN_FAULT,
        E.ESTOP: ok(S.FAULT, A.SAFE_NOW),
        E.RESET: ok(S.IDLE, A.RECOVER, A.CLEAR, A.SAFE_RAMP),
        E.STREAM: R.IN_FAULT,
        E.SHUTDOWN: ok(S.FAULT, A.SAFE_RAMP, exiting=True),
        E.START_TIME: R.NOT_APPLICABLE,
        E.RUN_DONE: R.IN_FAULT,
        E.AT_SAFE: ok(S.FAULT),
        E.TRIP: ok(S.FAULT),
        E.STALL: ok(S.FAULT, A.WARN),
    },
    # a run armed (accepted, waiting for its start tick)
    (S.IDLE, True, False): {
        E.RUN: R.BUSY,
        E.STOP: ok(S.IDLE, A.CANCEL, armed=False),
        E.HOLD: R.NOT_APPLICABLE,
        E.ESTOP: ok(S.FAULT, A.CANCEL, A.SAFE_NOW, armed=False),
        E.RESET: R.NOT_APPLICABLE,
        E.STREAM: R.BUSY,
        E.SHUTDOWN: ok(S.STOPPING, A.CANCEL, A.SAFE_RAMP, armed=False, exiting=True),
        E.START_TIME: ok(S.RUNNING, A.START, armed=False),
        E.RUN_DONE: R.NOT_APPLICABLE,
        E.AT_SAFE: ok(S.IDLE),
        E.TRIP: ok(S.FAULT, A.CANCEL, A.SAFE_RAMP, armed=False),
        E.STALL: ok(S.IDLE, A.CANCEL, A.WARN, armed=False),
    },
    (S.HOLDING, True, False): {
        E.RUN: R.BUSY,
        E.STOP: ok(S.STOPPING, A.CANCEL, A.SAFE_RAMP, armed=False),
        E.HOLD: R.NOT_APPLICABLE,
        E.ESTOP: ok(S.FAULT, A.CANCEL, A.SAFE_NOW, armed=False),
        E.RESET: R.NOT_APPLICABLE,
        E.STREAM: R.BUSY,
        E.SHUTDOWN: ok(S.STOPPING, A.CANCEL, A.SAFE_RAMP, armed=False, exiting=True),
        E.START_TIME: ok(S.RUNNING, A.START, armed=False),
        E.RUN_DONE: R.NOT_APPLICABLE,
        E.AT_SAFE: ok(S.HOLDING),
        E.TRIP: ok(S.FAULT, A.CANCEL, A.SAFE_RAMP, armed=False),
        E.STALL: ok(S.FAULT, A.CANCEL, A.SAFE_RAMP, armed=False),
    },
    (S.STOPPING, True, False): {
        E.RUN: R.BUSY,
        E.STOP: ok(S.STOPPING, A.CANCEL, armed=False),  # the ramp goes on; the armed run is dropped
        E.HOLD: R.NOT_APPLICABLE,
        E.ESTOP: ok(S.FAULT, A.CANCEL, A.SAFE_NOW, armed=False),
        E.RESET: R.NOT_APPLICABLE,
        E.STREAM: R.BUSY,
        E.SHUTDOWN: ok(S.STOPPING, A.CANCEL, A.SAFE_RAMP, armed=False, exiting=True),
        E.START_TIME: ok(S.RUNNING, A.START, armed=False),
        E.RUN_DONE: R.NOT_APPLICABLE,
        E.AT_SAFE: ok(S.IDLE),  # still armed: it starts from idle on its tick
        E.TRIP: ok(S.FAULT, A.CANCEL, A.SAFE_RAMP, armed=False),
        E.STALL: ok(S.STOPPING, A.CANCEL, A.WARN, armed=False),
    },
    # exiting (after shutdown): nothing new starts; the loop exits once the output is safe
    (S.IDLE, False, True): {
        E.RUN: R.BUSY,
        E.STOP: ok(S.IDLE),
        E.HOLD: R.NOT_APPLICABLE,
        E.ESTOP: ok(S.FAULT, A.SAFE_NOW),
        E.RESET: R.NOT_APPLICABLE,
        E.STREAM: R.BUSY,
        E.SHUTDOWN: ok(S.STOPPING, A.SAFE_RAMP),
        E.START_TIME: R.NOT_APPLICABLE,
        E.RUN_DONE: R.NOT_APPLICABLE,
        E.AT_SAFE: ok(S.IDLE, A.EXIT),
        E.TRIP: ok(S.FAULT, A.SAFE_RAMP),
        E.STALL: ok(S.IDLE, A.WARN),
    },
    (S.STOPPING, False, True): {
        E.RUN: R.BUSY,
        E.STOP: R.NOT_APPLICABLE,
        E.HOLD: R.NOT_APPLICABLE,
        E.ESTOP: ok(S.FAULT, A.SAFE_NOW),
        E.RESET: R.NOT_APPLICABLE,
        E.STREAM: R.BUSY,
        E.SHUTDOWN: ok(S.STOPPING, A.SAFE_RAMP),
        E.START_TIME: R.NOT_APPLICABLE,
        E.RUN_DONE: R.NOT_APPLICABLE,
        E.AT_SAFE: ok(S.IDLE, A.EXIT),
        E.TRIP: ok(S.FAULT, A.SAFE_RAMP),
        E.STALL: ok(S.STOPPING, A.WARN),
    },
    (S.FAULT, False, True): {
        E.RUN: R.IN_FAULT,
        E.STOP: R.IN_FAULT,
        E.HOLD: R.IN_FAULT,
        E.ESTOP: ok(S.FAULT, A.SAFE_NOW),
        E.RESET: ok(S.IDLE, A.RECOVER, A.CLEAR, A.SAFE_RAMP),  # still exiting: exits once safe
        E.STREAM: R.IN_FAULT,
        E.SHUTDOWN: ok(S.FAULT, A.SAFE_RAMP),
        E.START_TIME: R.NOT_APPLICABLE,
        E.RUN_DONE: R.IN_FAULT,
        E.AT_SAFE: ok(S.FAULT, A.EXIT),
        E.TRIP: ok(S.FAULT),
        E.STALL: ok(S.FAULT, A.WARN),
    },
}

CASES = [(key, ev, out) for key, row in EXPECT.items() for ev, out in row.items()]


def situation_id(key) -> str:
    st, armed, exiting = key
    return f"{st.name}{'+armed' if armed else ''}{'+exiting' if exiting else ''}"


def case_id(key, ev: Ev) -> str:
    return f"{situation_id(key)}-{ev.name}"


def test_the_expectation_names_every_event_in_every_situation():
    for key, row in EXPECT.items():
        assert set(row) == set(Ev), situation_id(key)


def test_the_expectation_covers_exactly_the_situations_reachable_from_rest():
    seen = {Situation()}
    todo = [Situation()]
    while todo:
        s = todo.pop()
        for ev in Ev:
            d = step(s, ev)
            if d.situation not in seen:
                seen.add(d.situation)
                todo.append(d.situation)
    assert {(s.state, s.armed, s.exiting) for s in seen} == set(EXPECT)


@pytest.mark.parametrize(("key", "ev", "out"), CASES, ids=[case_id(k, e) for k, e, _ in CASES])
def test_step(key, ev, out):
    st, armed, exiting = key
    s = Situation(st, armed, exiting)
    d = step(s, ev)
    assert isinstance(d, Decision)
    if isinstance(out, Refusal):
        assert d.refusal is out
        assert not d.taken
        assert d.actions == ()
        assert d.situation == s  # a refusal changes nothing
    else:
        _, to, actions, next_armed, next_exiting = out
        assert d.refusal is R.OK and d.taken
        assert d.actions == actions
        assert d.situation == Situation(to, armed if next_armed is None else next_armed,
                                        exiting if next_exiting is None else next_exiting)


def test_step_is_pure():
    s = Situation(S.HOLDING, armed=True)
    first = [step(s, ev) for ev in Ev]
    assert [step(s, ev) for ev in Ev] == first
    assert s == Situation(S.HOLDING, armed=True)


# -- sequences ---------------------------------------------------------------------------------
def run(s: Situation, *events: Ev) -> tuple[Situation, list[Decision]]:
    out = []
    for ev in events:
        d = step(s, ev)
        out.append(d)
        s = d.situation
    return s, out


@pytest.mark.parametrize("start", [S.IDLE, S.HOLDING, S.STOPPING])
def test_a_run_is_armed_first_and_starts_on_its_start_time(start):
    s, (arm, begin) = run(Situation(start), E.RUN, E.START_TIME)
    assert arm.taken and arm.actions == (A.ARM,) and arm.situation == Situation(start, armed=True)
    assert begin.actions == (A.START,)
    assert s == Situation(S.RUNNING)


@pytest.mark.parametrize("start", [S.IDLE, S.HOLDING, S.STOPPING])
def test_a_second_run_while_one_is_armed_is_busy(start):
    s, (_, second) = run(Situation(start), E.RUN, E.RUN)
    assert second.refusal is R.BUSY
    assert s == Situation(start, armed=True)


@pytest.mark.parametrize("start", [S.IDLE, S.HOLDING, S.STOPPING])
@pytest.mark.parametrize("ev", [E.STOP, E.ESTOP, E.TRIP, E.STALL, E.SHUTDOWN])
def test_stop_estop_trip_stall_and_shutdown_cancel_an_armed_run(start, ev):
    s, (_, d) = run(Situation(start), E.RUN, ev)
    assert d.taken and d.actions[0] is A.CANCEL and A.START not in d.actions
    assert not s.armed
    after = step(s, E.START_TIME)  # the start time comes: nothing starts
    assert after.refusal is R.NOT_APPLICABLE and after.situation == s


@pytest.mark.parametrize("key", list(EXPECT), ids=[situation_id(k) for k in EXPECT])
def test_estop_is_taken_in_every_situation_and_writes_the_safe_voltage_at_once(key):
    d = step(Situation(*key), E.ESTOP)
    assert d.taken
    assert d.situation.state is S.FAULT and not d.situation.armed
    assert d.actions[-1] is A.SAFE_NOW and A.SAFE_RAMP not in d.actions


@pytest.mark.parametrize("key", list(EXPECT), ids=[situation_id(k) for k in EXPECT])
def test_reset_is_taken_only_in_fault(key):
    d = step(Situation(*key), E.RESET)
    if key[0] is S.FAULT:
        assert d.actions == (A.RECOVER, A.CLEAR, A.SAFE_RAMP)
        assert d.situation.state is S.IDLE and d.situation.exiting == key[2]
    else:
        assert d.refusal is R.NOT_APPLICABLE


@pytest.mark.parametrize("start", [S.IDLE, S.RUNNING, S.STREAMING, S.HOLDING, S.STOPPING, S.FAULT])
def test_shutdown_brings_the_output_to_safe_then_exits(start):
    s, (down,) = run(Situation(start), E.SHUTDOWN)
    assert s.exiting and A.SAFE_RAMP in down.actions and A.EXIT not in down.actions
    s, (at_safe,) = run(s, E.AT_SAFE)
    assert at_safe.actions[-1] is A.EXIT
    assert s.state in (S.IDLE, S.FAULT)


def test_shutdown_while_armed_cancels_the_run_and_a_run_after_it_is_busy():
    s, (down, again, stream) = run(Situation(S.IDLE, armed=True), E.SHUTDOWN, E.RUN, E.STREAM)
    assert down.actions == (A.CANCEL, A.SAFE_RAMP)
    assert again.refusal is R.BUSY and stream.refusal is R.BUSY
    assert s == Situation(S.STOPPING, exiting=True)


def test_a_reset_during_shutdown_stays_exiting_and_exits_at_safe():
    s, (_, _, reset, at_safe) = run(Situation(S.HOLDING), E.SHUTDOWN, E.TRIP, E.RESET, E.AT_SAFE)
    assert reset.situation == Situation(S.IDLE, exiting=True)
    assert at_safe.actions == (A.EXIT,)


def test_a_stall_is_a_fault_while_the_output_is_driven_and_a_warning_otherwise():
    for st in (S.RUNNING, S.STREAMING, S.HOLDING):
        d = step(Situation(st), E.STALL)
        assert d.situation.state is S.FAULT and d.actions[-1] is A.SAFE_RAMP
    for st in (S.IDLE, S.STOPPING, S.FAULT):
        d = step(Situation(st), E.STALL)
        assert d.situation == Situation(st) and d.actions == (A.WARN,)


def test_a_trip_ends_a_run_and_ramps_to_safe():
    s, (_, _, trip) = run(Situation(), E.RUN, E.START_TIME, E.TRIP)
    assert trip.actions == (A.END, A.SAFE_RAMP)
    assert s == Situation(S.FAULT)
    assert step(s, E.RUN).refusal is R.IN_FAULT
    s, (reset,) = run(s, E.RESET)
    assert s == Situation(S.IDLE)
