"""Clocks pace the loop. The only module that may read the wall clock (the real-time clock,
with the daemon). ``wait()`` returns the time [s] of the tick that is due."""

from __future__ import annotations


class SteppedClock:
    """Tick k is at t = k·dt, returned at once: lockstep simulation as fast as the CPU allows,
    through the same loop code the real-time clock drives."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self.tick = 0

    def wait(self) -> float:
        t = self.tick * self.dt_s
        self.tick += 1
        return t

    lateness_s = 0.0
