"""Clocks pace the loop; this is the only module that reads the wall clock.

``wait()`` blocks until the next tick is due and returns its time t [s] (t = k·dt from the
clock's start). ``lateness_s`` is how late the tick started; ``missed`` counts skipped ticks.
The tick counter is a float (exact to 2**53 ticks, 14 000 years at 20 kHz): a Python int above
256 is a new object every increment, and the loop allocates nothing per tick.

* ``SteppedClock``: tick k at k·dt, at once — lockstep simulation as fast as the CPU allows,
  through the same loop code.
* ``RealTimeClock``: absolute deadlines t0 + k·dt on CLOCK_MONOTONIC; sleeps until ``spin_us``
  before the deadline, then spins (docs/science.md#timing-on-the-development-vm: plain sleep is
  ~100 µs late, pure spinning under SCHED_FIFO trips RT throttling). A deadline missed by more
  than a period is skipped, not caught up in a burst: the clock jumps to the next future deadline
  and counts the ticks it skipped; a wake more than a period late (the sleep overslept: preempted,
  or the host stalled) runs the newest deadline due, so a tick's t is never more than a period
  behind the wall clock, and the deadlines slept through are counted at once.
* ``DriverClock``: paced by the driver's sample clock (``wait_tick()``), for hardware-timed DAQs.

Every missed deadline of the real-time clock is put in one class (docs/daemon.md#missed-deadlines),
from what the clock measures when it finds deadlines gone — the CPU time the previous tick's work
took (the thread's own clock, CLOCK_THREAD_CPUTIME_ID) and how many deadlines went by:

* ``overrun``: as many of the deadlines as that work alone would have missed — a tick that
  starts ``lateness`` after its deadline and computes for cpu_s, not preempted, leaves
  floor((lateness + cpu_s) / dt) − 1 deadlines behind it — the tick's own work is too long;
* ``host_stall``: the deadlines gone beyond those, when more than ``STALL_PERIODS`` — the whole
  process (a VM: the whole machine) was not running;
* ``late_wake``: the rest — the loop was preempted, or woke late from its sleep, by up to
  ``STALL_PERIODS`` periods.

A stall that catches the loop inside a tick that overran is thus a few overruns and a stall, not
thousands of overruns: the CPU the thread used explains only the deadlines it covers.
"""

from __future__ import annotations

import math
import time

STALL_PERIODS = 10  # more deadlines than this gone at once, without an overrun: the host stalled


def wall_minus_perf_s(tries: int = 8) -> float:
    """time.time() − time.perf_counter() [s], read as a tight pair: a pair the scheduler split
    (the process preempted between the two reads, milliseconds on a busy machine) is read again,
    and the tightest of ``tries`` is kept."""
    best_spread, best = math.inf, 0.0
    for _ in range(tries):
        a = time.perf_counter()
        w = time.time()
        b = time.perf_counter()
        if b - a < best_spread:
            best_spread, best = b - a, w - 0.5 * (a + b)
        if best_spread < 5e-6:
            break
    return best


class SteppedClock:
    def __init__(self, dt_s: float) -> None:
        self.t0_unix = time.time()
        self.dt_s = dt_s
        self.tick = 0.0
        self.lateness_s = 0.0
        self.missed = 0
        self.missed_overrun = self.missed_late_wake = self.missed_host_stall = 0

    def wait(self) -> float:
        t = self.tick * self.dt_s
        self.tick += 1.0
        return t


class RealTimeClock:
    def __init__(self, dt_s: float, spin_us: float = 60.0) -> None:
        self.dt_s = dt_s
        self.spin_s = spin_us * 1e-6
        self.tick = 0.0
        self.lateness_s = 0.0
        self.missed = 0
        self._t0 = time.perf_counter()
        self.t0_perf = self._t0  # perf_counter time of t = 0: tick k is due at t0_perf + k·dt
        self.t0_unix = time.time() - (time.perf_counter() - self._t0)  # unix time of t = 0
        self.missed_overrun = self.missed_late_wake = self.missed_host_stall = 0  # by class (module docstring)
        self._woke_cpu_s = time.thread_time()

    def wait(self) -> float:
        dt = self.dt_s
        deadline = self._t0 + self.tick * dt
        now = time.perf_counter()
        if now - deadline > dt:  # missed: skip to the next deadline still ahead
            deadline = self._skip(now, deadline, time.thread_time() - self._woke_cpu_s)
        sleep_for = deadline - now - self.spin_s
        if sleep_for > 0:
            time.sleep(sleep_for)
        while True:
            now = time.perf_counter()
            if now >= deadline:
                break
        if now - deadline > dt:  # woke more than a period late: the deadlines slept through are
            deadline = self._skip(now, deadline, 0.0)  # missed now, this tick the newest due
        self.lateness_s = now - deadline
        self._woke_cpu_s = time.thread_time()
        t = self.tick * dt
        self.tick += 1.0
        return t

    def _skip(self, now: float, deadline: float, work_cpu_s: float) -> float:
        """Count the deadlines gone by ``now`` as missed, in their class (module docstring), skip
        the ticks past them; the newest deadline due. ``work_cpu_s`` [s] is the CPU time the work
        since the last wake used (0 for a wake late from the sleep). Only on a tick that missed."""
        dt = self.dt_s
        skip = int((now - deadline) / dt)
        self.missed += skip
        # what the work alone, from the tick's own late start, would have missed
        overrun = min(skip, max(0, int((self.lateness_s + work_cpu_s) / dt) - 1))
        self.missed_overrun += overrun
        rest = skip - overrun  # the periods the thread was not running
        if rest > STALL_PERIODS:
            self.missed_host_stall += rest
        else:
            self.missed_late_wake += rest
        self.tick += skip
        return deadline + skip * dt


class DriverClock:
    def __init__(self, driver, dt_s: float) -> None:
        self.driver = driver
        self.dt_s = dt_s
        self.t0_unix = time.time()
        self.lateness_s = 0.0
        self.missed = 0
        self.missed_overrun = self.missed_late_wake = self.missed_host_stall = 0

    def wait(self) -> float:
        return self.driver.wait_tick()
