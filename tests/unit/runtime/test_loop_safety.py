"""The loop core's safety clamp: whatever the controller asks, the voltage written stays in range
and within the slew limit (property test, seeded)."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from piezod.control.base import Controller
from piezod.runtime.loop import LoopCore, SafetyLimits
from piezod.runtime.ring import SampleRing
from piezod.testing import RecordingDriver, started

DT = 1e-4


class ScriptedController(Controller):
    """Asks for whatever rates it is given, one per tick."""

    name = "scripted"

    def __init__(self, rates):
        self.rates = list(rates)
        self.i = 0

    def reset(self, x0_v, y0_nm, dt_s):
        self.i = 0

    def update(self, t_s, dt_s, y_nm, ym_nm, ym_next_nm, x_applied_v):
        u = self.rates[self.i % len(self.rates)]
        self.i += 1
        return u

    def describe(self):
        return {"controller": self.name}


rates = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e7, 1e7),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0]),
)


@given(script=st.lists(rates, min_size=1, max_size=60),
       lo=st.floats(-20.0, 0.0), span=st.floats(0.1, 30.0), slew=st.floats(1.0, 1e5),
       x0_frac=st.floats(0.0, 1.0))
def test_the_loop_never_writes_out_of_range_or_faster_than_the_slew_limit(script, lo, span, slew, x0_frac):
    hi = lo + span
    x0 = lo + x0_frac * span
    d = started(RecordingDriver(voltage_range_v=(-50.0, 50.0), max_tick_rate_hz=1e5))
    limits = SafetyLimits(voltage_min_v=lo, voltage_max_v=hi, slew_v_per_s=slew)
    n = 3 * len(script)
    core = LoopCore(d, ScriptedController(script), np.zeros(n + 1), DT, limits, SampleRing(n), x0_v=x0)
    for k in range(n):
        core.tick(k, k * DT)
        core.commit()
    v = np.array([x0] + d.written)
    assert np.all(np.isfinite(v))
    assert np.all((v[1:] >= lo) & (v[1:] <= hi))
    assert np.all(np.abs(np.diff(v)) <= slew * DT * (1 + 1e-12) + 1e-12)


def test_a_nan_request_holds_the_voltage():
    d = started(RecordingDriver(voltage_range_v=(-50.0, 50.0), max_tick_rate_hz=1e5))
    core = LoopCore(d, ScriptedController([1000.0, math.nan, math.inf]), np.zeros(4), DT,
                    SafetyLimits(-10, 10, 1e6), SampleRing(3), x0_v=1.0)
    for k in range(3):
        core.tick(k, k * DT)
        core.commit()
    assert d.written == [1.1, 1.1, 1.1]
    assert core.ring.columns()["clamped"].tolist() == [0, 0, 0]


@given(path=st.lists(st.floats(-30.0, 30.0), min_size=2, max_size=40), slew=st.floats(1.0, 1e6))
def test_a_playback_writes_the_path_within_the_limits_whatever_the_controller_asks(path, slew):
    """A calibration's voltage path is played open loop: each tick writes the next sample, clamped
    to the voltage range and the slew limit like anything else; the controller's own request is
    ignored (it still sees every tick); the recorded setpoint is NaN."""
    d = started(RecordingDriver(voltage_range_v=(-50.0, 50.0), max_tick_rate_hz=1e5))
    limits = SafetyLimits(voltage_min_v=-10.0, voltage_max_v=10.0, slew_v_per_s=slew)
    ctrl = ScriptedController([1e9, -1e9, math.nan])
    core = LoopCore(d, ctrl, np.zeros(2), DT, limits, SampleRing(len(path)), x0_v=0.0)
    ref = np.array(path)
    core.track(ref, k0=0, playback=True)
    x = 0.0
    for k in range(len(path) - 1):
        core.tick(k, k * DT)
        core.commit()
        want = min(10.0, max(-10.0, min(x + slew * DT, max(x - slew * DT, ref[k + 1]))))
        assert d.written[-1] == pytest.approx(want, rel=1e-12, abs=1e-12)
        x = d.written[-1]
    assert ctrl.i == len(path) - 1  # the controller saw every tick
    assert np.all(np.isnan(core.ring.columns()["setpoint_nm"][: len(path) - 1]))
    assert math.isnan(core.setpoint_nm)
