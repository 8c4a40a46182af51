"""Lockstep runs: the loop core under the stepped clock, as fast as the CPU allows.

Used by ``piezocal simulate``, the tests and the bench; the daemon runs the same ``LoopCore``
under the real-time clock.
"""

from __future__ import annotations

import math
from collections.abc import Collection

from piezod.control.base import Controller
from piezod.control.record import RunRecord
from piezod.control.trajectory import Trajectory, TrajectoryLimits, validate
from piezod.driver import Driver
from piezod.model.loops import major_loop
from piezod.model.profile import Profile
from piezod.runtime.clock import SteppedClock
from piezod.runtime.loop import DEFAULT_SLEW_V_PER_S, LoopCore, SafetyLimits
from piezod.runtime.ring import SampleRing


def trajectory_limits(profile: Profile, dt_s: float, slew_v_per_s: float = DEFAULT_SLEW_V_PER_S,
                      position_limits_nm: tuple[float, float] | None = None) -> TrajectoryLimits:
    """Limits from the profile: its reach (major-loop tips) ∩ the position limits; the smallest
    slope dy/dx = αk (class I) for the rate check; where in each tick the loop takes its
    reference (``reference_offset_s``) and the plate's lag (``dynamics.lag_s``) for the band check."""
    lo_v, hi_v = profile.voltage_range_v
    y_lo, y_hi = major_loop(profile.params, lo_v, hi_v).reach_nm
    if position_limits_nm is not None:
        y_lo, y_hi = max(y_lo, position_limits_nm[0]), min(y_hi, position_limits_nm[1])
    return TrajectoryLimits(position_min_nm=y_lo, position_max_nm=y_hi, slew_v_per_s=slew_v_per_s,
                            gain_min_nm_per_v=profile.params.alpha * profile.params.k, dt_s=dt_s,
                            offset_s=reference_offset_s(profile, dt_s), lag_s=profile.dynamics.lag_s)


def reference_offset_s(profile: Profile, dt_s: float) -> float:
    """Where in each tick the reference is taken: at the instant the sensor sampled the reading
    the loop gets, t − (latency mod dt), from the profile's ``dynamics.delay_s``."""
    m, r = divmod(profile.dynamics.delay_s, dt_s)
    return 0.0 if dt_s - r < 1e-9 * dt_s else -r


def run_lockstep(driver: Driver, controller: Controller, trajectory: Trajectory, profile: Profile,
                 rate_hz: float, slew_v_per_s: float = DEFAULT_SLEW_V_PER_S,
                 position_limits_nm: tuple[float, float] | None = None,
                 skip_ticks: Collection[int] = ()) -> RunRecord:
    """Validate the trajectory, then run it on a started driver tick by tick: the reference is the
    very array validation checked (sampled where the loop takes it, the profile's dynamics known).

    skip_ticks: ticks not run, as a deadline the daemon's real-time clock missed: the clock goes on,
    the driver and the controller next see the tick after, the voltage held meanwhile, and the
    record has no row for them (what a miss does to tracking, reproducibly)."""
    dt = 1.0 / rate_hz
    limits = trajectory_limits(profile, dt, slew_v_per_s, position_limits_nm)
    ym = validate(trajectory, limits)
    n_ticks = ym.size - 1
    lo_v, hi_v = driver.capabilities.voltage_range_v
    p_lo, p_hi = profile.voltage_range_v
    safety = SafetyLimits(voltage_min_v=max(lo_v, p_lo), voltage_max_v=min(hi_v, p_hi), slew_v_per_s=slew_v_per_s,
                          safe_voltage_v=driver.capabilities.safe_voltage_v)
    x0 = driver.voltage_v if math.isfinite(driver.voltage_v) else driver.capabilities.safe_voltage_v
    controller.reset(x0, math.nan, dt)
    ring = SampleRing(n_ticks)
    core = LoopCore(driver, controller, ym, dt, safety, ring, x0_v=x0)
    clock = SteppedClock(dt)
    skip = frozenset(skip_ticks)
    for k in range(n_ticks):
        t = clock.wait()
        if k in skip:
            continue
        core.tick(k, t)
        core.commit()
    return RunRecord(columns=ring.columns(), dt_s=dt, trajectory=trajectory, controller=controller.describe())
