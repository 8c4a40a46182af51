"""The loop's steady state should allocate nothing (it does not yet: the mark below): the
engine's tick (read, sensor checks, reference, FL, clamp, write, ring row, status) over the real
sim driver, traced by tracemalloc for thousands of ticks of a run, leaves no memory behind and
allocates no block per tick — so the collector, which the loop process disables after freezing
what set-up made, has nothing to collect."""

from __future__ import annotations

import gc
import itertools
import tracemalloc

import numpy as np
import pytest

from piezod.config import DaemonConfig
from piezod.driver import create_driver
from piezod.model.profile import load_profile
from piezod.runtime.clock import SteppedClock
from piezod.runtime.engine import Engine, build_controller
from piezod.runtime.link import CommandRecord, Link
from piezod.runtime.states import Command, State

RATE = 10_000.0
DT = 1.0 / RATE


def traced(tick, n: int) -> tuple[int, int]:
    """Bytes still allocated after n calls of tick, and the most any one call held above what was
    allocated before it (tracemalloc's peak, reset before each call)."""
    reset, memory = tracemalloc.reset_peak, tracemalloc.get_traced_memory
    start = memory()[0]
    worst = 0
    for _ in itertools.repeat(None, n):
        before = memory()[0]
        reset()
        tick()
        held = memory()[1] - before
        if held > worst:
            worst = held
    return memory()[0] - start, worst


@pytest.mark.xfail(strict=True, reason=(
    "issue 19, open: a running tick holds ~290-340 B for a moment and leaves ~200 B per 20 000 ticks "
    "(fl_step's boxed return and numba's dispatch, Python floats around the kernels); the whole tick as "
    "one compiled call is the fix. strict: once it passes, this mark must go"))
def test_a_running_tick_allocates_nothing_in_steady_state():
    cfg = DaemonConfig(rate_hz=RATE, realtime={"clock": "stepped"}, safety={"max_error_nm": None})
    profile = load_profile("lab-plate")
    link = Link(1 << 14, in_process=True, ref_samples=100_000)
    driver = create_driver("sim")
    driver.open({"sensor": {"seed": 3}})
    driver.start()
    try:
        engine = Engine(cfg, link.loop_side(), driver, build_controller(cfg, profile, DT), profile,
                        SteppedClock(DT), notes=lambda text: None)
        ref = 40.0 + 30.0 * np.sin(2 * np.pi * 50.0 * np.arange(60_000) * DT)  # 6 s, a run in steady state
        d = link.daemon
        seq = d.post(CommandRecord(Command.RUN, 1, d.write_reference(ref), ref.size))
        while d.answered(seq) is None:
            engine.tick_once()
        for _ in range(3000):  # warm up: numba's kernels compiled, every branch of the tick taken
            engine.tick_once()
        assert link.daemon.status().state == int(State.RUNNING)
        gc.collect()
        gc.freeze()
        collections = []
        gc.callbacks.append(cb := lambda phase, info: collections.append(phase))
        tracemalloc.start()
        try:
            for _ in range(500):
                engine.tick_once()
            # the measurement's own allocations (its tuples and ints) are measured on a tick that does nothing
            noop_left, noop_peak = traced(lambda: None, 2000)
            left, peak = traced(engine.tick_once, 20_000)
        finally:
            tracemalloc.stop()
            gc.callbacks.remove(cb)
            gc.unfreeze()
        print(f"\ntraced over 20 000 ticks: {left} B left, {peak} B the most one tick held "
              f"(a tick that does nothing: {noop_left} B, {noop_peak} B)")
        assert link.daemon.status().state == int(State.RUNNING)
        assert left <= noop_left  # 20 000 ticks leave nothing behind
        assert peak <= noop_peak  # and no tick allocates, even for a moment
        assert collections == []  # nothing made garbage for the collector to collect
    finally:
        driver.close()
        link.close()
