"""FL at 20 kHz (issue 19's rate): the same law, λT and trajectories taken by rate — nothing set by
hand — tracks the trapezoid at least as well as at 10 kHz, in lockstep on the sim plate (seeded
sensor), with every tick of the run in the record."""

import dataclasses

import numpy as np

from piezod.control import make_controller
from piezod.control.trajectory import from_spec
from piezod.model.profile import Dynamics, load_profile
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



def trapezoid_fast_sensor(rate_hz: float) -> dict:
    """The trapezoid with the sensor at 500 kHz (2 samples of latency, 4 µs; the profile's delay
    says so): a 50 kHz loop on the default 100 kHz sensor reads every other sample, and tracks
    worse (0.69 nm against 0.39 nm at 20 kHz: docs/control.md#fl-at-50-khz)."""
    fs, lat = 500e3, 2
    d = started(SimDriver(), {"sensor": {"seed": 1, "rate_hz": fs, "latency_samples": lat}})
    prof = dataclasses.replace(PROFILE, dynamics=Dynamics(lag_s=PROFILE.dynamics.lag_s, delay_s=lat / fs))
    return run_lockstep(d, make_controller("fl", prof, 1 / rate_hz), from_spec({"kind": "trapezoid"}),
                        prof, rate_hz).columns


def test_fl_at_50_khz_tracks_the_trapezoid_at_least_as_well_as_at_20_khz():
    """Issue 32's rate, on the compiled tick (lockstep runs the daemon's engine), λT and the
    trajectory taken by rate, the same sensor at both rates."""
    c20, c50 = trapezoid_fast_sensor(20_000.0), trapezoid_fast_sensor(50_000.0)
    assert c50["t_s"].size == round(2.5 * (c20["t_s"].size - 1)) + 1  # the same 80 ms, 2.5× the ticks
    np.testing.assert_array_equal(c50["tick"], np.arange(c50["t_s"].size))  # every tick, once
    np.testing.assert_allclose(np.diff(c50["t_s"]), 2e-5, rtol=1e-9)
    rms20, rms50 = rms_from_settle(c20), rms_from_settle(c50)
    assert rms50 <= rms20, (rms20, rms50)  # 0.383 nm against 0.401 nm
    assert rms50 < 1.0
