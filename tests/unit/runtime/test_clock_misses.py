"""Every missed deadline of the real-time clock in one class (piezod.runtime.clock): the tick's own
work overran, the loop woke late, or the host stalled. The clock's time sources are replaced by a
FakeTime the test advances, so each case is exactly the situation it names."""

from __future__ import annotations

import pytest

from piezod.runtime import clock as clock_mod
from piezod.runtime.clock import STALL_PERIODS, RealTimeClock

DT = 1e-4  # 10 kHz


class FakeTime:
    """perf_counter (wall), thread_time (this thread's CPU), sleep (wall passes, no CPU), time."""

    def __init__(self) -> None:
        self.wall = 100.0
        self.cpu = 5.0

    def perf_counter(self) -> float:
        self.wall += 1e-7  # each read takes a little wall time and CPU: a spin loop ends
        self.cpu += 1e-7
        return self.wall

    def thread_time(self) -> float:
        return self.cpu

    def sleep(self, s: float) -> None:
        self.wall += s

    def time(self) -> float:
        return 1.8e9 + self.wall

    def work(self, s: float) -> None:
        """The tick computes for s: wall and CPU both pass."""
        self.wall += s
        self.cpu += s

    def away(self, s: float) -> None:
        """Preempted or stalled for s: wall passes, the thread's CPU does not."""
        self.wall += s


@pytest.fixture
def fake(monkeypatch):
    ft = FakeTime()
    monkeypatch.setattr(clock_mod, "time", ft)
    return ft


def classes(c: RealTimeClock) -> tuple[int, int, int]:
    return c.missed_overrun, c.missed_late_wake, c.missed_host_stall


def test_on_time_ticks_miss_nothing(fake):
    c = RealTimeClock(DT, spin_us=20)
    for _ in range(100):
        c.wait()
        fake.work(0.3 * DT)
    assert c.missed == 0 and classes(c) == (0, 0, 0)


# a tick that starts on its deadline and is held for x periods (x not whole) leaves floor(x) − 1
# deadlines behind it: the next tick runs on the last one, late by the fraction
def test_a_tick_whose_own_work_takes_four_periods_is_an_overrun(fake):
    c = RealTimeClock(DT, spin_us=20)
    c.wait()
    fake.work(4.5 * DT)
    c.wait()
    assert c.missed == 3 and classes(c) == (3, 0, 0)


def test_a_tick_preempted_for_four_periods_is_a_late_wake(fake):
    c = RealTimeClock(DT, spin_us=20)
    c.wait()
    fake.work(0.2 * DT)
    fake.away(4.3 * DT)  # descheduled: the wall clock runs, the thread's CPU does not
    c.wait()
    assert c.missed == 3 and classes(c) == (0, 3, 0)


def test_more_than_stall_periods_gone_without_an_overrun_is_a_host_stall(fake):
    c = RealTimeClock(DT, spin_us=20)
    c.wait()
    fake.away((STALL_PERIODS + 6.5) * DT)
    c.wait()
    assert c.missed == STALL_PERIODS + 5 and classes(c) == (0, 0, STALL_PERIODS + 5)


def test_exactly_stall_periods_gone_is_still_a_late_wake(fake):
    c = RealTimeClock(DT, spin_us=20)
    c.wait()
    fake.away((STALL_PERIODS + 1.5) * DT)
    c.wait()
    assert classes(c) == (0, STALL_PERIODS, 0)


def test_a_stall_that_catches_a_tick_overrunning_is_a_few_overruns_and_a_stall(fake):
    """SIGSTOP landing inside a tick whose work took 2.5 periods of CPU (the CI failure of
    e003869: a 0.5 s stop counted as ~5 000 overruns): the work alone would have missed one
    deadline; the other 499 gone while the thread did not run are the host's."""
    c = RealTimeClock(DT, spin_us=20)
    c.wait()
    fake.work(2.5 * DT)
    fake.away(499 * DT)
    c.wait()  # 501.5 periods after the tick's start: the tick runs on the 501st, 500 missed
    assert c.missed == 500 and classes(c) == (1, 0, 499)


def test_a_short_overrun_then_a_preemption_is_split_by_the_cpu_it_used(fake):
    c = RealTimeClock(DT, spin_us=20)
    c.wait()
    fake.work(3.5 * DT)  # alone: two deadlines missed, the tick after it half a period late
    fake.away(2.0 * DT)
    c.wait()  # 5.5 periods: 4 missed, two of them the work's, two the preemption's
    assert c.missed == 4 and classes(c) == (2, 2, 0)


def test_the_classes_add_up_to_the_missed_deadlines(fake):
    import random

    rng = random.Random(7)
    c = RealTimeClock(DT, spin_us=20)
    for _ in range(2000):
        c.wait()
        r = rng.random()
        if r < 0.05:
            fake.work(rng.uniform(1.1, 4) * DT)
        elif r < 0.10:
            fake.away(rng.uniform(1.1, 30) * DT)
        else:
            fake.work(0.3 * DT)
    assert c.missed > 0 and sum(classes(c)) == c.missed
    assert all(n > 0 for n in classes(c))


class OversleepingTime(FakeTime):
    """sleep() returns `extra` s late once (the process preempted or stopped while it slept)."""

    extra = 0.0

    def sleep(self, s: float) -> None:
        self.wall += s + self.extra
        self.extra = 0.0


def test_a_wake_late_by_a_stall_is_a_host_stall_and_the_tick_runs_at_the_newest_deadline(monkeypatch):
    ft = OversleepingTime()
    monkeypatch.setattr(clock_mod, "time", ft)
    c = RealTimeClock(DT, spin_us=20)
    c.wait()
    ft.work(0.3 * DT)
    ft.extra = 0.05  # stopped for 500 periods in the sleep (SIGSTOP, a VM descheduled)
    t = c.wait()  # woke at 500.8 periods for the deadline at 1: 499 slept through
    assert c.missed == 499 and classes(c) == (0, 0, 499)
    assert c.lateness_s < DT and abs(t - 500 * DT) < 1e-12  # the newest deadline due, not the old one
    ft.work(5.5 * DT)  # the next tick's own work then overruns: counted as that, apart from the stall
    c.wait()
    assert classes(c) == (5, 0, 499)
