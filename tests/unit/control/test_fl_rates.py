"""FL at 20 kHz (issue 19's rate): the same law, λT and trajectories taken by rate — nothing set by
hand — tracks the trapezoid at least as well as at 10 kHz, in lockstep on the sim plate (seeded
sensor), with every tick of the run in the record."""

import numpy as np

from piezod.control import make_controller
from piezod.control.trajectory import from_spec
from piezod.model.profile import load_profile
from piezod.runtime.lockstep import run_lockstep
from piezod.testing import started
from piezod_sim import SimDriver

PROFILE = load_profile("lab-plate")
SETTLE_S = 0.02  # the README's tracking figures are taken from 20 ms on


def trapezoid_at(rate_hz: float) -> dict:
    d = started(SimDriver(), {"sensor": {"seed": 1}})
    return run_lockstep(d, make_controller("fl", PROFILE, 1 / rate_hz), from_spec({"kind": "trapezoid"}),
                        PROFILE, rate_hz).columns


def rms_from_settle(c: dict) -> float:
    m = c["t_s"] >= SETTLE_S
    return float(np.sqrt(np.mean((c["position_nm"][m] - c["setpoint_nm"][m]) ** 2)))


def test_fl_at_20_khz_tracks_the_trapezoid_at_least_as_well_as_at_10_khz():
    c10, c20 = trapezoid_at(10_000.0), trapezoid_at(20_000.0)
    assert c20["t_s"].size == 2 * (c10["t_s"].size - 1) + 1  # the same 80 ms, twice the ticks
    np.testing.assert_array_equal(c20["tick"], np.arange(c20["t_s"].size))  # every tick, once
    np.testing.assert_allclose(np.diff(c20["t_s"]), 5e-5, rtol=1e-9)
    rms10, rms20 = rms_from_settle(c10), rms_from_settle(c20)
    assert rms20 <= rms10, (rms10, rms20)  # 0.388 nm against 0.405 nm (0.392 vs 0.414 with numpy's noise stream)
    assert rms20 < 1.0  # and FL's sub-nanometre tracking holds (README: 0.41 nm at 10 kHz)
