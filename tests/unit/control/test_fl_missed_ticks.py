"""A missed tick costs FL its own sample and no more (issue 19, build 4): in lockstep on the sim
plate (seeded sensor), the trapezoid with ticks skipped as the daemon's real-time clock skips a
missed deadline (``run_lockstep(skip_ticks=…)``: the voltage held, the clock gone on).

The sample right after a missed tick on a ramp is one reference step behind — the voltage could
not change at the missed tick, nothing can undo that — and the tick after it is back at the
sensor's noise: the law takes its error against the displacement it last aimed at, and runs
its lag model and delay line over the time that actually passed. Before (the law assuming one
period between calls), the step decayed at λT = 0.5 over the next ticks, made worse by the lag
model's mismatch: −3.3, −2.3, −1.3 nm where now −3.3, 0.5, 0.2 nm."""

from __future__ import annotations

import numpy as np
import pytest

from piezod.control import make_controller
from piezod.control.trajectory import from_spec
from piezod.model.profile import load_profile
from piezod.runtime.lockstep import run_lockstep
from piezod.testing import started
from piezod_sim import SimDriver

PROFILE = load_profile("lab-plate")
SIGMA = 1.0 / 3.0  # the MSN-400 emulator's noise [nm rms] (docs/sim.md)
TRAPEZOID = from_spec({"kind": "trapezoid"})  # ±100 nm, 5 ms ramps, 20 ms period, 80 ms (docs/trajectories.md)


def run(rate_hz: float, skip=()) -> dict:
    d = started(SimDriver(), {"sensor": {"seed": 1}})
    return run_lockstep(d, make_controller("fl", PROFILE, 1 / rate_hz), TRAPEZOID, PROFILE, rate_hz,
                        skip_ticks=skip).columns


def error_nm(c: dict) -> np.ndarray:
    return c["position_nm"] - c["setpoint_nm"]


def after(c: dict, k: int, n: int = 3) -> np.ndarray:
    """The errors [nm] of the n samples from the first tick after k."""
    i = int(np.searchsorted(c["tick"], k + 1))
    return error_nm(c)[i:i + n]


def ramp_ticks(rate_hz: float) -> list[int]:
    """Single ticks on the trapezoid's ramps (rising 20–25 ms, falling 30–35 ms of each period) and plateaus."""
    return [int(rate_hz * s) for s in (0.0225, 0.0235, 0.0325, 0.0333, 0.0425, 0.0435, 0.0625, 0.0631)]


def test_a_single_missed_tick_costs_its_own_sample_and_no_more():
    rate = 10_000.0
    c = run(rate, ramp_ticks(rate))
    step_nm = 200.0 / (0.005 * rate)  # the ramp: 200 nm in 5 ms, 4 nm a tick
    for k in ramp_ticks(rate):
        e = after(c, k)
        assert c["tick"][np.searchsorted(c["tick"], k + 1)] == k + 1  # tick k has no row: it did not run
        assert abs(e[0]) <= step_nm + 4 * SIGMA  # the sample after: up to one step behind (nothing undoes that)
        # … and the law does not drag it on: the next samples are within the sensor's noise of the reference
        # (the law before: −2.3 nm, then −1.3 nm on the ramp)
        assert np.all(np.abs(e[1:]) <= 4.5 * SIGMA), (k, e)


def test_a_burst_of_missed_ticks_is_caught_up_in_one_tick_within_the_slew():
    rate = 10_000.0
    k0 = int(rate * 0.0445)  # a falling ramp
    c = run(rate, range(k0, k0 + 5))
    e = after(c, k0 + 4, 4)
    assert abs(e[0]) > 10.0  # five steps behind (19.4 nm when written)
    assert np.all(np.abs(e[1:]) <= 4.5 * SIGMA), e  # the law before: −10.0, −6.0 nm after it


@pytest.mark.parametrize("rate_hz", [10_000.0, 20_000.0])
def test_one_percent_of_ticks_missed_costs_the_missed_samples_and_nothing_else(rate_hz):
    c0 = run(rate_hz)
    n = c0["tick"].size
    rng = np.random.default_rng(3)
    skip = rng.choice(np.arange(int(0.02 * rate_hz), n), size=n // 100, replace=False)
    c = run(rate_hz, skip)
    assert c["tick"].size == n - skip.size  # every tick that ran has its row, the missed none
    e0, e = error_nm(c0)[c0["t_s"] >= 0.02], error_nm(c)
    settled = c["t_s"] >= 0.02
    first = np.zeros(e.size, bool)  # the sample right after each missed tick: its unavoidable step
    first[np.nonzero(np.diff(c["tick"]) > 1)[0] + 1] = True
    rms0 = float(np.sqrt(np.mean(e0**2)))
    rms = float(np.sqrt(np.mean(e[settled] ** 2)))
    rms_rest = float(np.sqrt(np.mean(e[settled & ~first] ** 2)))
    # every other sample tracks as in lockstep (when written: 1.03x / 1.02x; the law before: 1.19x / 1.04x)
    assert rms_rest <= (1.03 if rate_hz == 20_000.0 else 1.05) * rms0, (rms0, rms_rest)
    assert rms <= 1.5 * rms0, (rms0, rms)  # all of them: 1.17x / 1.03x (before: 1.40x / 1.07x)
