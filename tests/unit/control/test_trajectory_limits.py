"""Trajectory validation against what the loop can represent and the plate can follow, sampled
exactly where the loop samples; strict spec types."""

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from piezod.control.trajectory import (
    Sine,
    Square,
    Staircase,
    Trajectory,
    TrajectoryError,
    TrajectoryLimits,
    Trapezoid,
    Triangle,
    from_spec,
    load_trajectory,
    loop_ticks,
    make_table,
    reference_nm,
    validate,
)
from piezod.model.profile import load_profile
from piezod.runtime.lockstep import reference_offset_s, run_lockstep
from piezod.testing import NullController, NullDriver, started

DT = 1e-4  # 10 kHz
OFFSET = -2e-5  # lab-plate: 20 µs sensor latency
TAU = 5.9e-5  # lab-plate's dynamics.lag_s: band 1/(2π·59 µs) = 2697.5 Hz
LIMITS = TrajectoryLimits(position_min_nm=-151.8, position_max_nm=151.8, slew_v_per_s=20_000.0,
                          gain_min_nm_per_v=12.6, dt_s=DT, offset_s=OFFSET)
LAGGED = dataclasses.replace(LIMITS, lag_s=TAU)


def refused(traj: Trajectory, limits: TrajectoryLimits = LIMITS) -> TrajectoryError:
    with pytest.raises(TrajectoryError) as err:
        validate(traj, limits)
    return err.value


# -- the finding: a 10 kHz sine at a 10 kHz loop ------------------------------------------------

@pytest.mark.parametrize("frequency_hz", [10_000.0, 1e6, 5_000.0])
def test_a_sine_at_or_above_nyquist_is_refused(frequency_hz):
    traj = Sine(amplitude_nm=150.0, frequency_hz=frequency_hz, duration_s=0.01)
    if frequency_hz != 5_000.0:  # what the old check saw: samples at k·dt, all but zero
        assert np.abs(traj.position_nm(np.arange(101) * DT)).max() < 1e-6
    err = refused(traj)
    assert err.field == "frequency_hz"
    assert "at or above 5000 Hz, the Nyquist frequency of the 10000 Hz loop" in str(err)


def test_below_nyquist_a_small_sine_passes_without_a_lag_and_is_refused_above_the_plate_band():
    traj = Sine(amplitude_nm=1.0, frequency_hz=4_900.0, duration_s=0.01)  # 31 µm/s: 2.4 kV/s, under the slew
    assert validate(traj, LIMITS).size == loop_ticks(0.01, DT) + 1
    err = refused(traj, LAGGED)
    assert err.field == "frequency_hz" and "above 2697.54 Hz, the plate's band 1/(2π·lag_s)" in str(err)
    assert "lag_s = 5.9e-05 s" in str(err)
    validate(Sine(amplitude_nm=1.0, frequency_hz=2_697.0, duration_s=0.01), LAGGED)  # inside the band


@pytest.mark.parametrize(("traj", "field", "text"), [
    (Square(period_s_=2e-4, duration_s=0.01), "period_s", "Nyquist"),  # one tick high, one low: 5 kHz
    (Square(period_s_=3e-4, duty=0.2, duration_s=0.01), "duty", "the high part duty·period_s lasts 6e-05 s"),
    (Square(period_s_=3e-4, duty=0.9, duration_s=0.01), "duty", "the low part"),
    (Triangle(period_s_=1.5e-4, low_nm=-1, high_nm=1, duration_s=0.01), "period_s", "Nyquist"),
    (Trapezoid(rise_s=1e-4, hold_high_s=5e-5, fall_s=1e-4, hold_low_s=1e-3, low_nm=0, high_nm=1), "hold_high_s",
     "shorter than one tick of the 10000 Hz loop (0.0001 s)"),
    (Trapezoid(rise_s=5e-5, hold_high_s=5e-5, fall_s=5e-5, hold_low_s=5e-5, low_nm=0, high_nm=1), "rise_s",
     "Nyquist"),
    (Staircase(levels_nm=(0.0, 1.0), step_s=5e-5, duration_s=0.01), "step_s", "shorter than one tick"),
])
def test_shapes_the_loop_cannot_resolve_are_refused(traj, field, text):
    err = refused(traj)
    assert err.field == field and text in str(err)


@pytest.mark.parametrize(("traj", "field", "dt_s"), [
    (Square(low_nm=0, high_nm=1, period_s_=3e-4, duration_s=0.01), "period_s", DT),  # 3.3 kHz
    (Triangle(low_nm=0, high_nm=1, period_s_=3e-4, duration_s=0.01), "period_s", DT),
    # at 10 kHz a trapezoid of four segments ≥ 1 tick repeats at ≤ 2.5 kHz, inside the band: at 20 kHz, 5 kHz
    (Trapezoid(rise_s=5e-5, hold_high_s=5e-5, fall_s=5e-5, hold_low_s=5e-5, low_nm=0, high_nm=0.1,
               duration_s=0.01), "rise_s", DT / 2),
])
def test_periodic_shapes_above_the_plate_band_are_refused(traj, field, dt_s):
    validate(traj, dataclasses.replace(LIMITS, dt_s=dt_s))  # fine for the loop without a lag
    err = refused(traj, dataclasses.replace(LAGGED, dt_s=dt_s))
    assert err.field == field and "the plate's band" in str(err)


def test_shapes_at_the_limits_pass():
    validate(Square(low_nm=0, high_nm=1, period_s_=4e-4, duty=0.25, duration_s=0.01), LAGGED)  # 2.5 kHz, 1 tick
    validate(Trapezoid(rise_s=1e-4, hold_high_s=1e-4, fall_s=1e-4, hold_low_s=1e-4, low_nm=0, high_nm=1), LIMITS)
    validate(Staircase(levels_nm=(0.0, 1.0), step_s=1e-4, duration_s=0.01), LAGGED)
    validate(Staircase(levels_nm=(5.0,), step_s=1e-6, duration_s=0.01), LAGGED)  # one level: nothing to resolve


# -- sampled where the loop samples -----------------------------------------------------------------

@pytest.mark.parametrize("traj", [Sine(frequency_hz=50.0, duration_s=0.02), Square(duration_s=0.02),
                                  Trapezoid(duration_s=0.0201), Staircase(duration_s=0.02),
                                  make_table([0, 0.01, 0.0123], [0, 40, -10], duration_s=0.015)])
def test_validate_returns_the_array_the_daemon_samples(traj):
    ym = validate(traj, LIMITS)
    n_ticks = int(np.floor(traj.duration_s / DT + 1e-9)) + 1  # the daemon's submit_run, before this change
    expected = traj.position_nm(np.clip(np.arange(n_ticks + 1) * DT + OFFSET, 0, None))
    np.testing.assert_array_equal(ym, expected)
    np.testing.assert_array_equal(reference_nm(traj, LIMITS), expected)


def test_validation_sees_what_the_loop_will_see():
    # 200 nm, from 80 µs to 100 µs: between the ticks k·dt, right on the tick at 100 µs − 20 µs
    traj = make_table([0.0, 8e-5, 1e-4], [0.0, 200.0, 0.0], interpolation="previous", duration_s=0.001)
    assert traj.position_nm(np.arange(11) * DT).max() == 0.0  # the old check sampled here: passed
    err = refused(traj)
    assert err.field == "position_nm" and "reaches 200 nm at t = 8e-05 s, above the limit 151.8" in str(err)
    validate(traj, dataclasses.replace(LIMITS, offset_s=0.0))  # the same table, a loop without latency


def test_the_reference_the_lockstep_loop_follows_is_the_validated_array():
    lab = load_profile("lab-plate")
    offset = reference_offset_s(lab, DT)
    assert offset == pytest.approx(OFFSET)
    traj = Trapezoid(low_nm=-20.0, high_nm=20.0, duration_s=0.02)
    ym = validate(traj, dataclasses.replace(LIMITS, offset_s=offset, lag_s=lab.dynamics.lag_s))
    record = run_lockstep(started(NullDriver()), NullController(), traj, lab, 1 / DT)
    np.testing.assert_array_equal(record["setpoint_nm"], ym[:-1])


def test_lockstep_refuses_content_above_the_profile_band():
    lab = load_profile("lab-plate")
    with pytest.raises(TrajectoryError, match="the plate's band"):
        run_lockstep(started(NullDriver()), NullController(), Sine(amplitude_nm=1.0, frequency_hz=3_000.0,
                                                                    duration_s=0.01), lab, 1 / DT)


@pytest.mark.parametrize("kw", [{"offset_s": 1e-6}, {"offset_s": -DT}, {"lag_s": -1.0}, {"dt_s": 0.0},
                                {"offset_s": float("nan")}])
def test_limits_refuse_an_offset_outside_a_tick(kw):
    with pytest.raises(ValueError):
        dataclasses.replace(LIMITS, **kw)


# -- strict spec types ----------------------------------------------------------------------------

@pytest.mark.parametrize(("spec", "field", "text"), [
    ({"kind": "sine", "amplitude_nm": "50"}, "amplitude_nm", "a number is needed, got '50' (str)"),
    ({"kind": "sine", "frequency_hz": True}, "frequency_hz", "got True (bool)"),
    ({"kind": "square", "duty": np.bool_(True)}, "duty", "a number is needed"),
    ({"kind": "sine", "amplitude_nm": 10**400}, "amplitude_nm", "must be finite, got an integer of about 401 digits"),
    ({"kind": "square", "period_s": None}, "period_s", "a number is needed"),
    ({"kind": "staircase", "levels_nm": [0, "5"]}, "levels_nm[1]", "a number"),
    ({"kind": "table", "points": [[0, 0], [True, 1]]}, "points[1].t_s", "a number"),
    ({"kind": "table", "points": [[0, 0], [1, 1]], "interpolation": ["linear"]}, "interpolation", "'linear'"),
    ({"kind": ["sine"]}, "kind", "unknown kind"),
    ({"amplitude_nm": 5}, "kind", "required"),
    ({"kind": "staircase", "levels_nm": [0.0] * 100_001}, "levels_nm", "exceed the limit of 100000"),
])
def test_specs_are_strictly_typed(spec, field, text):
    with pytest.raises(TrajectoryError) as err:
        from_spec(spec)
    assert err.value.field == field and text in str(err.value)


def test_numbers_of_other_real_types_are_taken():
    assert from_spec({"kind": "sine", "amplitude_nm": np.float32(5), "frequency_hz": np.int64(10)}) == Sine(
        amplitude_nm=5.0, frequency_hz=10.0)


def test_yaml_exponents_are_numbers_and_quoted_numbers_are_not(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text("kind: sine\nfrequency_hz: 1e2\namplitude_nm: 5E1\nduration_s: 1e-2\n")
    assert load_trajectory(f) == Sine(frequency_hz=100.0, amplitude_nm=50.0, duration_s=0.01)
    f.write_text("kind: sine\namplitude_nm: '50'\n")
    with pytest.raises(TrajectoryError, match="amplitude_nm: a number is needed"):
        load_trajectory(f)


def test_a_deeply_nested_spec_file_is_an_error_naming_the_file(tmp_path):
    f = tmp_path / "deep.json"
    f.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(TrajectoryError) as err:
        load_trajectory(f)
    assert err.value.field == "file" and str(f) in str(err.value)


# -- whatever the spec: a trajectory, or TrajectoryError ------------------------------------------

_FIELDS = ["kind", "low_nm", "high_nm", "period_s", "duty", "duration_s", "rise_s", "hold_high_s", "fall_s",
           "hold_low_s", "offset_nm", "amplitude_nm", "frequency_hz", "phase_rad", "levels_nm", "step_s", "points",
           "interpolation", "other"]
_numbers = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(-10**400, 10**400)
            | st.floats(1e-6, 1.0) | st.floats(-200, 200))
_values = st.recursive(st.none() | st.booleans() | _numbers | st.text(max_size=8)
                       | st.sampled_from(["linear", "previous", "sine", "square", "table", "50"]),
                       lambda inner: st.lists(inner, max_size=4), max_leaves=12)


@st.composite
def specs(draw):
    spec = {"kind": draw(st.sampled_from(["square", "trapezoid", "sine", "triangle", "staircase", "table"])
                         | _values)}
    for name in draw(st.lists(st.sampled_from(_FIELDS[1:]), max_size=5, unique=True)):
        spec[name] = draw(_values)
    if spec.get("kind") == "table" and draw(st.booleans()):
        spec["points"] = draw(st.lists(st.tuples(_numbers, _numbers).map(list), max_size=6))
    return spec


@given(spec=specs())
def test_any_spec_is_a_trajectory_or_a_trajectory_error(spec):
    small = dataclasses.replace(LAGGED, dt_s=1e-3, offset_s=-2e-5, max_duration_s=1.0)
    try:
        traj = from_spec(json.loads(json.dumps(spec)))
        ym = validate(traj, small)
    except TrajectoryError as exc:
        assert exc.field and str(exc)
    else:
        assert ym.dtype == np.float64 and np.isfinite(ym).all() and ym.size == loop_ticks(traj.duration_s, 1e-3) + 1
