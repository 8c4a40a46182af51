"""Reference trajectories: shapes, rates, specs from YAML/JSON/CSV, and validation errors."""

import json

import numpy as np
import pytest

from piezod.control.trajectory import (
    MAX_TABLE_POINTS,
    PAPER,
    Sine,
    Square,
    Staircase,
    TrajectoryError,
    TrajectoryLimits,
    Trapezoid,
    Triangle,
    from_spec,
    load_trajectory,
    make_table,
    validate,
)

LIMITS = TrajectoryLimits(position_min_nm=-151.8, position_max_nm=151.8, slew_v_per_s=20_000.0,
                          gain_min_nm_per_v=12.6, dt_s=1e-4)


def test_paper_trajectories():
    sq, tz = PAPER["square"], PAPER["trapezoid"]
    # seed Trajectory 1: 0–10 nm, high first
    assert sq.position_nm([0.0, 0.009, 0.011, 0.021]).tolist() == [10.0, 10.0, 0.0, 10.0]
    # seed Trajectory 2: ±100 nm, rising from −100 at t = 0, 5 ms per segment
    np.testing.assert_allclose(tz.position_nm([0.0, 0.0025, 0.005, 0.0075, 0.0125, 0.017]),
                               [-100, 0, 100, 100, 0, -100], atol=1e-9)
    assert tz.period_s == pytest.approx(0.02)


EPS = np.finfo(np.float64).eps


@pytest.mark.parametrize(("traj", "corners_s", "third_derivative_max"), [
    (Trapezoid(), np.arange(0.0, 0.041, 0.005), 0.0),
    (Sine(), np.empty(0), 100.0 * (2 * np.pi * 50.0) ** 3),
    (Triangle(), np.arange(0.0, 0.041, 0.01), 0.0),
    (make_table([0, 0.01, 0.02], [0, 50, -20]), np.array([0.0, 0.01, 0.02]), 0.0),
])
def test_rate_is_the_derivative_of_the_position(traj, corners_s, third_derivative_max):
    """ẏ_m against the central difference (y(t+h) − y(t−h))/2h at every sample — none of these
    500 lies within h of a corner, where the difference would mix two slopes. The tolerance is the
    difference's own error: truncation max|y⁽³⁾|·h²/6 (0 for the piecewise-linear kinds); the
    rounding of the two positions, ≤ 2 ulp of Y = max|y| each, so ≤ 2·2·eps·Y/(2h); the rounding
    of t ± h, ≤ eps·t each, moving y by up to S = max|ẏ|, so ≤ 2·eps·t·S/(2h). With Y ≤ 100 nm,
    S ≤ 4·10⁴ nm/s, t < 0.04 s and h = 10⁻⁷ s that is ≤ 2·10⁻⁵ nm/s, against rates of 10⁴ nm/s."""
    t = np.linspace(0.0003, 0.0397, 500)
    h = 1e-7
    assert not (np.abs(t[:, None] - corners_s[None, :]) <= h).any()
    numeric = (traj.position_nm(t + h) - traj.position_nm(t - h)) / (2 * h)
    dense = np.linspace(0.0, 0.04, 4001)
    y_max = np.abs(traj.position_nm(dense)).max()
    s_max = np.abs(traj.rate_nm_per_s(dense)).max()
    tol = third_derivative_max * h**2 / 6 + 2 * EPS * y_max / h + EPS * t * s_max / h
    np.testing.assert_array_less(np.abs(numeric - traj.rate_nm_per_s(t)), tol)


def test_staircase_and_previous_table():
    st = Staircase(levels_nm=(0.0, 10.0, 30.0), step_s=0.01)
    assert st.position_nm([0.005, 0.015, 0.025, 0.05]).tolist() == [0.0, 10.0, 30.0, 30.0]
    tb = make_table([0.0, 1.0, 2.0], [1.0, 2.0, 3.0], interpolation="previous")
    assert tb.position_nm([0.5, 1.5, 2.5]).tolist() == [1.0, 2.0, 3.0]
    assert tb.jumps_s().tolist() == [0.0, 1.0, 2.0]


def test_specs_load_from_yaml_json_and_csv(tmp_path):
    y = tmp_path / "sq.yaml"
    y.write_text("kind: square\nlow_nm: 0\nhigh_nm: 20\nperiod_s: 0.01\nduration_s: 0.05\n")
    assert load_trajectory(y) == Square(low_nm=0.0, high_nm=20.0, period_s_=0.01, duration_s=0.05)
    j = tmp_path / "s.json"
    j.write_text(json.dumps({"kind": "sine", "amplitude_nm": 50, "frequency_hz": 100}))
    assert load_trajectory(j).position_nm(0.0025) == pytest.approx(50.0)
    c = tmp_path / "t.csv"
    c.write_text("t_s,position_nm\n0,0\n0.01,40\n0.02,0\n")
    assert load_trajectory(c).position_nm(0.005) == pytest.approx(20.0)


@pytest.mark.parametrize(
    ("spec", "field", "text"),
    [
        ({"kind": "sine", "amplitude_nm": float("nan")}, "amplitude_nm", "finite"),
        ({"kind": "wobble"}, "kind", "unknown kind 'wobble'"),
        ({"kind": "square", "hight_nm": 5}, "hight_nm", "not a field"),
        ({"kind": "square", "period_s": -1}, "period_s", "> 0"),
        ({"kind": "square", "duty": 1.5}, "duty", "(0, 1)"),
        ({"kind": "staircase", "levels_nm": []}, "levels_nm", "non-empty"),
        ({"kind": "table", "points": [[0, 1], [0.1, "x"]]}, "points[1].position_nm", "number"),
        ("square", "spec", "mapping"),
        # every displacement within 1 m (piezod.inputs.MAX_DISPLACEMENT_NM), before any device's limit
        ({"kind": "sine", "amplitude_nm": 1e308}, "amplitude_nm", "above the limit 1e+09 nm"),
        ({"kind": "staircase", "levels_nm": [0, -2e9]}, "levels_nm[1]", "above the limit 1e+09 nm"),
        ({"kind": "table", "points": [[0, 1], [0.1, 1.5e9]]}, "points[1].position_nm", "1e+09 nm"),
    ],
)
def test_bad_specs_name_the_field(spec, field, text):
    with pytest.raises(TrajectoryError) as err:
        from_spec(spec)
    assert err.value.field == field and text in str(err.value)


def test_a_metre_is_a_displacement_and_nothing_else_is_bound_by_it():
    assert from_spec({"kind": "sine", "amplitude_nm": 1e9, "frequency_hz": 1e9}).spec()["amplitude_nm"] == 1e9


@pytest.mark.parametrize(
    ("traj", "field", "text"),
    [
        (Square(low_nm=0, high_nm=200), "high_nm", "above the limit 151.8"),
        (Trapezoid(low_nm=-180), "low_nm", "below the limit -151.8"),
        (Sine(amplitude_nm=160), "amplitude_nm", "above the limit"),
        (Square(low_nm=-100, high_nm=100), "period_s", "too fast"),  # 200 nm in one tick
        (Trapezoid(rise_s=1e-4), "rise_s", "too fast"),
        (Sine(duration_s=4000.0), "duration_s", "exceeds the limit of 3600"),
    ],
)
def test_validation_refuses_and_names_the_field(traj, field, text):
    with pytest.raises(TrajectoryError) as err:
        validate(traj, LIMITS)
    assert err.value.field == field and text in str(err.value)


def test_paper_trajectories_pass_validation_for_lab_plate():
    for traj in PAPER.values():
        ym = validate(traj, LIMITS)
        assert ym.size == round(traj.duration_s / LIMITS.dt_s) + 2


def test_a_huge_table_is_refused(tmp_path):
    c = tmp_path / "huge.csv"
    rows = "\n".join(f"{i * 1e-4},{0.0}" for i in range(MAX_TABLE_POINTS + 1))
    c.write_text("t_s,position_nm\n" + rows + "\n")
    with pytest.raises(TrajectoryError, match=f"exceed the limit of {MAX_TABLE_POINTS}") as err:
        load_trajectory(c)
    assert err.value.field == "t_s" and str(c) in str(err.value)


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ("t_s,position_nm\n0,0\n0.1,nan\n", "position_nm[1]"),
        ("t_s,position_nm\n0,0\n0,1\n", "t_s[1]"),
        ("t_s,position_nm\n0.5,0\n1,1\n", "t_s[0]"),
        ("t,y\n0,0\n", "header"),
        ("t_s,position_nm\n0,0\n0.1\n", "line 3"),
    ],
)
def test_bad_tables_name_the_field(tmp_path, body, field):
    c = tmp_path / "t.csv"
    c.write_text(body)
    with pytest.raises(TrajectoryError) as err:
        load_trajectory(c)
    assert err.value.field == field and str(c) in str(err.value)
