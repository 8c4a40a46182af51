"""The loop's steady state allocates nothing: the engine's tick (read, sensor checks, reference,
FL, clamp, write, ring row, status) over the real sim driver, traced by tracemalloc for
thousands of ticks of a run, allocates no block — not even for the length of a tick — and leaves
nothing behind, so the collector, which the loop process disables after freezing what set-up
made, has nothing to collect. At 10 and 20 kHz, and on a two-axis stage whose sims are
cross-coupled (its loops over the axes).

What this needed (piezod.runtime.loop's docstring): the kernels compiled without numba's runtime
(a call wrapped each array argument in a 48-byte record), the tick's counters as floats (an int
above 256 is a new object), arrays read by kernels or float memoryviews (``a[i]`` makes a numpy
scalar), no ``for`` over a list, ``min`` or enum member read from its class on the tick path,
and the sim's noise drawn in compiled code (piezod_sim/noise.py).

Each measurement runs in a fresh interpreter (this file run as a script): tracemalloc counts every
thread's allocations, and a test process's other threads — the xdist worker's link, whatever an
earlier test left running — allocated a few hundred bytes in every window on a busy CI worker."""

from __future__ import annotations

import gc
import json
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from piezod.config import DaemonConfig, axis_configs
from piezod.driver import create_driver
from piezod.model.profile import load_profile
from piezod.runtime.clock import SteppedClock
from piezod.runtime.engine import Engine, build_controller
from piezod.runtime.link import CommandRecord, Link
from piezod.runtime.states import Command, State


def build(rate_hz: float, axes: dict | None):
    """An engine over real sim drivers (one, or one per axis of a stage), stepped."""
    data = {"rate_hz": rate_hz, "realtime": {"clock": "stepped"}, "safety": {"max_error_nm": None}}
    if axes:
        data.update(stage="st", axes=axes)
    cfg = DaemonConfig.model_validate(data)
    named = axis_configs(cfg)
    link = Link(1 << 14, in_process=True, ref_samples=250_000, n_axes=len(named))
    drivers, ctls, profiles = [], [], []
    for _, acfg in named:
        drv = create_driver("sim")
        drv.open({"sensor": {"seed": 3}, **acfg.driver_config})
        drv.start()
        profile = load_profile("lab-plate")
        drivers.append(drv)
        profiles.append(profile)
        ctls.append(build_controller(acfg, profile, 1.0 / rate_hz))
    engine = Engine(cfg, link.loop_side(), drivers, ctls, profiles, SteppedClock(1.0 / rate_hz),
                    notes=lambda text: None)
    return engine, link, drivers


STAGE = {"x": {"driver": "sim", "driver_config": {"coupling": {"y": 0.01}}},
         "y": {"driver": "sim", "driver_config": {"coupling": {"x": -0.01}}}}


def measure(rate_hz: float, axes: dict | None) -> dict:
    """The figures of one engine's steady state (in this process: run it in a fresh one)."""
    from conftest import traced  # tests/conftest.py, on sys.path when run as a script

    engine, link, drivers = build(rate_hz, axes)
    try:
        dt = 1.0 / rate_hz
        n = int(12.0 * rate_hz)  # 12 s: a run in steady state for every window below
        ref = 40.0 + 30.0 * np.sin(2 * np.pi * 50.0 * np.arange(n) * dt)
        d = link.daemon
        half = d.write_reference(ref)
        if axes:
            d.write_reference(0.5 * ref, axis=1)
        seq = d.post(CommandRecord(Command.RUN, 1, half, ref.size))
        while d.answered(seq) is None:
            engine.tick_once()
        # warm up: numba's kernels compiled, every branch of the tick taken, and the interpreter's free
        # lists (the floats and argument tuples it keeps for reuse) grown to what the tick needs: without
        # this a window still sees a tuple or two made once, that then stays on its free list
        for _ in range(60_000):
            engine.tick_once()
        running_before = link.daemon.status().state == int(State.RUNNING)
        gc.collect()
        gc.freeze()
        collections: list[str] = []
        gc.callbacks.append(cb := lambda phase, info: collections.append(phase))
        tracemalloc.start()
        try:
            for _ in range(500):
                engine.tick_once()
            # the measurement's own allocations (its tuples and ints) are measured on a tick that does nothing
            noop_left, noop_peak = traced(lambda: None, 2000)
            # three windows of 15 000 ticks, the least of each figure: a tick's own allocation shows in
            # every window
            left, peak = traced(engine.tick_once, 15_000, rounds=3)
        finally:
            tracemalloc.stop()
            gc.callbacks.remove(cb)
            gc.unfreeze()
        return {"running_before": running_before, "running_after": link.daemon.status().state == int(State.RUNNING),
                "left": left, "peak": peak, "noop_left": noop_left, "noop_peak": noop_peak,
                "collections": collections}
    finally:
        for drv in drivers:
            drv.close()
        link.close()


@pytest.mark.parametrize(("rate_hz", "axes"), [(10_000.0, None), (20_000.0, None), (10_000.0, STAGE)],
                         ids=["10kHz", "20kHz", "stage-of-2-coupled"])
def test_a_running_tick_allocates_nothing_in_steady_state(rate_hz, axes):
    out = subprocess.run([sys.executable, __file__, json.dumps({"rate_hz": rate_hz, "axes": axes})],
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    f = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"\ntraced, least of 3 windows of 15 000 ticks: {f['left']} B left, {f['peak']} B the most one "
          f"tick held (a tick that does nothing: {f['noop_left']} B, {f['noop_peak']} B)")
    assert f["running_before"] and f["running_after"]
    assert f["peak"] <= f["noop_peak"]  # no tick allocates, even for a moment
    assert f["left"] <= f["noop_left"]  # 15 000 ticks leave nothing behind
    assert f["collections"] == []  # the collector (enabled here) never ran: nothing was made for it


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # tests/: conftest's traced
    args = json.loads(sys.argv[1])
    print(json.dumps(measure(args["rate_hz"], args["axes"])))
