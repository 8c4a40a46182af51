"""What an EPICS put means for a piezod axis, without EPICS: the checks a ``VAL`` put passes before
anything is sent, the run a move is, and when the move is done (``DMOV``). Pure: the IOC
(piezod/epics/ioc.py) calls these with what it last heard from the daemon."""

from __future__ import annotations

import math
from dataclasses import dataclass

# the daemon's states in the telemetry's code order (docs/protocol.md, column `state`): STATE's values
STATES = ("idle", "running", "streaming", "holding", "fault", "stopping")
FAULT_STATE = STATES.index("fault")
RUNNING_STATE = STATES.index("running")
MIN_MOVE_S = 0.005  # a move lasts at least this long: every run is at least a few ticks


def target_refusal(target_nm: float, limits_nm: tuple[float, float] | None) -> str | None:
    """Why a ``VAL`` of target_nm is refused before the daemon is asked, or None. limits_nm: the
    daemon's position envelope (status ``limits.position_nm``: DRVL, DRVH); None while unknown.
    A value outside is refused, never clamped."""
    if not math.isfinite(target_nm):
        return f"VAL {target_nm!r} refused: a finite position [nm] is needed"
    if limits_nm is None:
        return f"VAL {target_nm:g} nm refused: the axis's limits are not known yet (no status from the daemon)"
    lo, hi = limits_nm
    if target_nm > hi:
        return f"VAL {target_nm:g} nm refused: above DRVH {hi:.3f} nm (the daemon's position limits)"
    if target_nm < lo:
        return f"VAL {target_nm:g} nm refused: below DRVL {lo:.3f} nm (the daemon's position limits)"
    return None


def move_spec(from_nm: float, to_nm: float, velocity_nm_per_s: float) -> dict:
    """The run a move is: a linear ramp from where the axis is to the target at velocity_nm_per_s
    (a table trajectory, docs/protocol.md), then the daemon holds the target. The daemon validates
    it on its own samples (reach, slew, limits) and refuses it with its reason if it must."""
    if not (math.isfinite(velocity_nm_per_s) and velocity_nm_per_s > 0):
        raise ValueError(f"velocity_nm_per_s must be a positive number, got {velocity_nm_per_s!r}")
    duration_s = max(MIN_MOVE_S, abs(to_nm - from_nm) / velocity_nm_per_s)
    return {"kind": "table", "points": [[0.0, float(from_nm)], [float(duration_s), float(to_nm)]],
            "interpolation": "linear"}


@dataclass
class Move:
    """One accepted ``VAL`` put, from the daemon's accept until DMOV says done."""

    target_nm: float
    run_id: str
    duration_s: float
    accepted_at: float  # monotonic [s]
    settle_s: float  # after the run finished: how long the readback may take to come within tolerance
    finished_at: float | None = None  # monotonic [s]: the run_finished event
    done: bool = False
    outcome: str = ""  # how it ended: "done", "stopped: …", "not settled: …"

    def on_event(self, ev: dict, now: float) -> None:
        """The daemon's event (docs/protocol.md, Events) for this move's run."""
        if ev.get("run_id") != self.run_id or self.done:
            return
        kind = ev.get("kind")
        if kind == "run_finished":
            self.finished_at = now
        elif kind == "run_ended":
            self.end(f"ended: {ev.get('cause') or 'the run ended before the target'}")

    def check(self, position_nm: float, tolerance_nm: float, now: float, state: int | None) -> None:
        """Advance with the newest readback: done when the run finished and the readback is within
        tolerance_nm of the target; done anyway (outcome says so) when it does not settle within
        settle_s, or when the axis is in fault, or the run never reported its end."""
        if self.done:
            return
        if state == FAULT_STATE:
            self.end("ended: the axis is in fault")
            return
        if self.finished_at is not None:
            if math.isfinite(position_nm) and abs(position_nm - self.target_nm) <= tolerance_nm:
                self.end("done")
            elif now - self.finished_at > self.settle_s:
                self.end(f"not settled: RBV {position_nm:.3f} nm is more than RDBD {tolerance_nm:g} nm from "
                         f"{self.target_nm:g} nm {self.settle_s:g} s after the run finished")
        elif now - self.accepted_at > self.duration_s + self.settle_s + 5.0:
            self.end(f"ended: no end event from the daemon for run {self.run_id}")

    def end(self, outcome: str) -> None:
        self.done, self.outcome = True, outcome
