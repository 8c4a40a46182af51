"""The supervisor: the daemon's state machine as ONE table and a pure ``step`` function.

``step(situation, event) → Decision(situation, actions, refusal)`` decides; it touches nothing.
The engine (piezod/runtime/engine.py) feeds it commands and what the loop core observed, and
carries out the actions on the driver, the controller and the clock it was given. Everything a
user can see of the state machine — which command is taken in which state, what each does to
the output — is in ``TABLE``; docs/architecture.md prints it.

A ``Situation`` is the state plus two facts the table needs: a run is *armed* (accepted, waiting
for its start tick — a second run is then refused ``busy``, and ``stop``/``estop``/a trip cancel
it) and the daemon is *exiting* (after shutdown: exit once the output is safe).

Actions, carried out in order:

=============== ==================================================================
ARM             keep the run; it starts on its start tick (START_TIME)
CANCEL          drop the armed run (it never starts; reported ended)
START           begin tracking the armed run from its start tick
END             end the run in progress before its end (stopped, held, faulted)
FINISH          the run reached its last sample
HOLD_SETPOINT   closed-loop hold of the current setpoint
HOLD_HERE       closed-loop hold where the plate is (streaming starts there)
SAFE_RAMP       no control; the output moves to the safe voltage at the slew limit
SAFE_NOW        no control; the safe voltage written at once (estop)
RECOVER         the driver's recover(): clear what the device latched, output safe
CLEAR           forget the fault and the sensor checks' history
WARN            report (an event), change nothing
EXIT            leave the loop (the driver is closed, which drives the safe output)
=============== ==================================================================
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace

from piezod.runtime.states import Command, Refusal, State


class Ev(enum.IntEnum):
    """What the supervisor decides on: the commands (same codes as ``Command``) and what the loop saw."""

    RUN = Command.RUN
    STOP = Command.STOP
    HOLD = Command.HOLD
    ESTOP = Command.ESTOP
    RESET = Command.RESET
    STREAM = Command.STREAM
    SHUTDOWN = Command.SHUTDOWN
    START_TIME = 20  # the armed run's start tick has come
    RUN_DONE = 21  # the trajectory's last sample was the tick's reference
    AT_SAFE = 22  # the output reached the safe voltage
    TRIP = 23  # a safety check failed (the fault says which)
    STALL = 24  # the loop had no tick for longer than safety.max_gap_s


class Action(enum.IntEnum):
    ARM = 1
    CANCEL = 2
    START = 3
    END = 4
    FINISH = 5
    HOLD_SETPOINT = 6
    HOLD_HERE = 7
    SAFE_RAMP = 8
    SAFE_NOW = 9
    RECOVER = 10
    CLEAR = 11
    WARN = 12
    EXIT = 13


@dataclass(frozen=True)
class Situation:
    state: State = State.IDLE
    armed: bool = False
    exiting: bool = False


@dataclass(frozen=True)
class Decision:
    situation: Situation
    actions: tuple[Action, ...] = ()
    refusal: Refusal = Refusal.OK

    @property
    def taken(self) -> bool:
        return self.refusal is Refusal.OK


S, A = State, Action
ACTIVE = (S.RUNNING, S.STREAMING, S.HOLDING)
_ALL = tuple(State)

# (state, event) → (next state, actions) or a Refusal. Missing pairs are NOT_APPLICABLE
# (IN_FAULT in fault). ``armed``/``exiting`` refine a few rows in ``step``.
TABLE: dict[tuple[State, Ev], tuple[State, tuple[Action, ...]] | Refusal] = {}


def _row(states, ev: Ev, outcome) -> None:
    for st in states:
        TABLE[(st, ev)] = outcome(st) if callable(outcome) else outcome


# runs and streams start from rest or from a hold; a run is armed first, then starts on its tick
_row((S.IDLE, S.HOLDING, S.STOPPING), Ev.RUN, lambda st: (st, (A.ARM,)))
_row((S.RUNNING, S.STREAMING), Ev.RUN, Refusal.BUSY)
_row((S.IDLE, S.HOLDING, S.STOPPING), Ev.START_TIME, (S.RUNNING, (A.START,)))
_row((S.IDLE, S.HOLDING), Ev.STREAM, (S.STREAMING, (A.HOLD_HERE,)))
_row((S.RUNNING, S.STREAMING, S.STOPPING), Ev.STREAM, Refusal.BUSY)
_row((S.RUNNING,), Ev.RUN_DONE, (S.HOLDING, (A.FINISH, A.HOLD_SETPOINT)))
# hold, stop
_row((S.RUNNING,), Ev.HOLD, (S.HOLDING, (A.END, A.HOLD_SETPOINT)))
_row((S.STREAMING,), Ev.HOLD, (S.HOLDING, (A.HOLD_SETPOINT,)))
_row((S.IDLE,), Ev.STOP, (S.IDLE, ()))
_row((S.RUNNING,), Ev.STOP, (S.STOPPING, (A.END, A.SAFE_RAMP)))
_row((S.STREAMING, S.HOLDING), Ev.STOP, (S.STOPPING, (A.SAFE_RAMP,)))
_row((S.STOPPING,), Ev.AT_SAFE, (S.IDLE, ()))
# emergency stop: taken in every state, behind nothing
_row((S.RUNNING,), Ev.ESTOP, (S.FAULT, (A.END, A.SAFE_NOW)))
_row((S.IDLE, S.STREAMING, S.HOLDING, S.STOPPING, S.FAULT), Ev.ESTOP, (S.FAULT, (A.SAFE_NOW,)))
# safety trips and stalls
_row((S.RUNNING,), Ev.TRIP, (S.FAULT, (A.END, A.SAFE_RAMP)))
_row((S.IDLE, S.STREAMING, S.HOLDING, S.STOPPING), Ev.TRIP, (S.FAULT, (A.SAFE_RAMP,)))
_row((S.FAULT,), Ev.TRIP, (S.FAULT, ()))
_row((S.RUNNING,), Ev.STALL, (S.FAULT, (A.END, A.SAFE_RAMP)))
_row((S.STREAMING, S.HOLDING), Ev.STALL, (S.FAULT, (A.SAFE_RAMP,)))
_row((S.IDLE, S.STOPPING, S.FAULT), Ev.STALL, lambda st: (st, (A.WARN,)))  # the output is (going) safe already
# reset leaves a fault only
_row((S.FAULT,), Ev.RESET, (S.IDLE, (A.RECOVER, A.CLEAR, A.SAFE_RAMP)))
# shutdown (SIGTERM): the output to safe, then exit
_row((S.RUNNING,), Ev.SHUTDOWN, (S.STOPPING, (A.END, A.SAFE_RAMP)))
_row((S.IDLE, S.STREAMING, S.HOLDING, S.STOPPING), Ev.SHUTDOWN, (S.STOPPING, (A.SAFE_RAMP,)))
_row((S.FAULT,), Ev.SHUTDOWN, (S.FAULT, (A.SAFE_RAMP,)))
# at safe outside stopping: nothing to do
_row((S.IDLE, S.RUNNING, S.STREAMING, S.HOLDING, S.FAULT), Ev.AT_SAFE, lambda st: (st, ()))

_CANCELS = {Ev.STOP, Ev.ESTOP, Ev.TRIP, Ev.STALL, Ev.SHUTDOWN}


def step(s: Situation, ev: Ev) -> Decision:
    """The supervisor's decision on ``ev`` in situation ``s`` (pure: no side effects)."""
    st = s.state
    if ev in (Ev.RUN, Ev.STREAM) and (s.armed or s.exiting):  # after shutdown nothing new starts
        return Decision(s, (), Refusal.IN_FAULT if st is S.FAULT else Refusal.BUSY)
    if ev is Ev.START_TIME and not s.armed:
        return Decision(s, (), Refusal.NOT_APPLICABLE)
    if ev is Ev.STOP and st is S.STOPPING and s.armed:  # stop cancels a run armed while stopping
        return Decision(replace(s, armed=False), (A.CANCEL,))
    out = TABLE.get((st, ev))
    if out is None:
        return Decision(s, (), Refusal.IN_FAULT if st is S.FAULT else Refusal.NOT_APPLICABLE)
    if isinstance(out, Refusal):
        return Decision(s, (), out)
    to, actions = out
    armed = s.armed
    if ev is Ev.RUN:
        armed = True
    elif ev is Ev.START_TIME:
        armed = False
    elif armed and ev in _CANCELS:
        actions = (A.CANCEL, *actions)
        armed = False
    exiting = s.exiting or ev is Ev.SHUTDOWN
    if ev is Ev.AT_SAFE and exiting:
        actions = (*actions, A.EXIT)
    if ev is Ev.RESET:
        exiting = s.exiting
    return Decision(Situation(to, armed, exiting), actions)
