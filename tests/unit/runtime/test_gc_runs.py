"""The loop counts the garbage collections that pause it: ``QuietCollector`` (what ``loop_main``
runs the loop under) turns automatic collection off and writes every collection that runs anyway
to the link's ``gc_runs``, which the daemon reads for status ``loop.gc_runs``.

In-process, as tests/unit/runtime/test_engine.py drives the engine: a stepped engine over a
``ScriptedDriver`` whose reading, on the ticks the test asks for, calls ``gc.collect()`` — a
collection inside a running tick. The loop's side of the link once had no ``get``, so the count's
``link.get("gc_runs") + 1`` raised inside the gc callback, where Python swallows exceptions, and
the count stayed 0 whatever happened. tests/integration/test_loop_gc_runs.py checks the same
through a real loop process."""

from __future__ import annotations

import gc

import pytest

from piezod.config import DaemonConfig
from piezod.model.profile import load_profile
from piezod.runtime.clock import SteppedClock
from piezod.runtime.engine import Engine
from piezod.runtime.link import Link
from piezod.runtime.rt import QuietCollector
from piezod.testing import NullController, ScriptedDriver, started

RATE = 10_000.0


class CollectingReadings:
    """A reading script (``ScriptedDriver(readings=...)``): 0 nm, and a ``gc.collect()`` in each of
    the next ``collect`` reads."""

    def __init__(self) -> None:
        self.collect = 0

    def __call__(self, i: int, t: float, voltage_v: float) -> float:
        if self.collect:
            self.collect -= 1
            gc.collect()
        return 0.0


@pytest.fixture
def rig():
    readings = CollectingReadings()
    driver = started(ScriptedDriver(readings=readings))
    cfg = DaemonConfig(rate_hz=RATE, realtime={"clock": "stepped"})
    link = Link(1 << 10, in_process=True, ref_samples=16)
    engine = Engine(cfg, link.loop_side(), driver, NullController(), load_profile("lab-plate"),
                    SteppedClock(1.0 / RATE))
    collector = QuietCollector(link.loop_side())
    was_enabled = gc.isenabled()
    collector.start()
    try:
        yield engine, link, readings, collector
    finally:
        collector.stop()
        assert gc.isenabled() == was_enabled  # the collector is given back as it was found


def tick(engine: Engine, n: int) -> None:
    for _ in range(n):
        engine.tick_once()


def test_a_collection_inside_a_running_tick_is_counted_in_gc_runs(rig):
    engine, link, readings, _ = rig
    tick(engine, 100)
    assert not gc.isenabled()
    assert link.daemon.get("gc_runs") == 0  # no automatic collection while the loop runs
    readings.collect = 1
    tick(engine, 10)
    assert link.daemon.get("gc_runs") == 1  # what status() reports as loop.gc_runs
    readings.collect = 2
    tick(engine, 10)
    assert link.daemon.get("gc_runs") == 3
    assert link.daemon.get("heartbeat") == 120  # the loop went on ticking


def test_once_stopped_a_collection_is_no_longer_counted(rig):
    engine, link, readings, collector = rig
    readings.collect = 1
    tick(engine, 2)
    collector.stop()
    collector.stop()  # idempotent
    readings.collect = 1
    tick(engine, 2)
    assert link.daemon.get("gc_runs") == 1
