"""Stage paths: raster, spiral, Lissajous, multi-axis tables and per-axis specs — their shapes,
rates, strict specs (fuzzed: only TrajectoryError), and per-axis validation on one time base."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezod.control.paths import (
    STAGE_KINDS,
    RasterFast,
    RasterSlow,
    SpiralAxis,
    StagePath,
    load_stage_path,
    named_stage,
    stage_from_spec,
    validate_stage,
)
from piezod.control.trajectory import Sine, Table, TrajectoryError, TrajectoryLimits
from piezod.model.profile import load_profile
from piezod.runtime.lockstep import trajectory_limits

XY = ["x", "y"]
LAB = trajectory_limits(load_profile("lab-plate"), 1e-4)  # 10 kHz; ±151.8 nm; 20 kV/s at 12.6 nm/V
LIMITS = {"x": LAB, "y": LAB, "z": LAB}


def refused(spec, axes=XY) -> TrajectoryError:
    with pytest.raises(TrajectoryError) as err:
        stage_from_spec(spec, axes)
    return err.value


def raster(**kw) -> StagePath:
    return stage_from_spec({"kind": "raster", **kw}, XY)


# -- raster -------------------------------------------------------------------------------------

RASTERS = [
    {},
    {"turnaround": 0.5, "lines": 4, "line_rate_hz": 50.0, "fast_range_nm": [-20.0, 120.0]},
    {"bidirectional": False},
    {"bidirectional": False, "turnaround": 0.3, "lines": 3, "slow_range_nm": [10.0, 40.0]},
]


@pytest.mark.parametrize("kw", RASTERS)
def test_raster_positions_stay_within_the_ranges_and_reach_their_ends(kw):
    p = raster(**kw)
    spec = p.spec()
    t = np.linspace(0.0, p.duration_s, 400_001)
    for axis, name in (("x", "fast_range_nm"), ("y", "slow_range_nm")):
        lo, hi = spec[name]
        y = p.axes[axis].position_nm(t)
        assert y.min() >= lo - 1e-9 and y.max() <= hi + 1e-9
        # reached to within the sampling: a fly-back's peak acceleration ~6·10⁸ nm/s² × (grid step/2)²/2
        assert y.min() == pytest.approx(lo, abs=1e-4) and y.max() == pytest.approx(hi, abs=1e-4)
    assert p.duration_s == pytest.approx(spec["lines"] / spec["line_rate_hz"])


def _turnaround_excursion_s(tau: float, bidirectional: bool) -> float:
    """How far [nm per nm/s of scan speed, per s of line period] the turnaround overshoots the
    constant-speed part, from the velocity profile integrated numerically (not the closed form)."""
    s = np.linspace(0.0, tau, 200_001)  # the turnaround, in units of the line period
    if bidirectional:
        vel = np.cos(np.pi * s / tau)  # half-cosine: +1 → −1
    else:
        vel = (tau - 1 + np.cos(2 * np.pi * s / tau)) / tau  # raised-cosine fly-back: +1 → dip → +1
    pos = np.concatenate([[0.0], np.cumsum((vel[1:] + vel[:-1]) / 2 * np.diff(s))])
    return pos.max()


@pytest.mark.parametrize("kw", RASTERS)
def test_raster_fast_axis_is_constant_speed_while_scanning_and_its_velocity_never_jumps(kw):
    p = raster(**kw)
    spec = p.spec()
    lo, hi = spec["fast_range_nm"]
    tau, rate, lines, bidir = spec["turnaround"], spec["line_rate_hz"], spec["lines"], spec["bidirectional"]
    tl, tt = 1 / rate, tau / rate
    # range = v·(1 − τ)·T_L + 2·(excursion of one turnaround end)
    v = (hi - lo) / (tl * ((1 - tau) + 2 * _turnaround_excursion_s(tau, bidir)))
    fast = p.axes["x"]
    # the scan part of line i: [i·T_L + s0, i·T_L + s0 + (1 − τ)·T_L]; s0 = the lead-in, T_t/2 bidirectional
    s0 = tt / 2 if bidir else math.acos(1 - tau) / (2 * math.pi) * tt
    h = 1e-8
    for i in range(lines):
        ts = i * tl + s0 + np.linspace(0.001, 0.999, 101) * (1 - tau) * tl
        sign = (-1) ** i if bidir else 1
        fd = (fast.position_nm(ts + h) - fast.position_nm(ts - h)) / (2 * h)
        np.testing.assert_allclose(fd, sign * v, rtol=1e-6)
        np.testing.assert_allclose(fast.rate_nm_per_s(ts), sign * v, rtol=1e-9)
    # continuity: neighbouring velocities (central differences of the position) on a fine grid
    # differ by at most the peak acceleration × the step: v·π/T_t (half-cosine) or (v/τ)·2π/T_t
    dt = 1e-7
    t = np.arange(0.0, p.duration_s, dt)
    vel = np.diff(fast.position_nm(t)) / dt
    a_max = v * np.pi / tt if bidir else v / tau * 2 * np.pi / tt
    assert np.abs(np.diff(vel)).max() <= 1.05 * a_max * dt + 1e-3
    # it starts and ends at rest
    assert fast.rate_nm_per_s(0.0) == pytest.approx(0.0, abs=1e-9 * v)
    assert abs(fast.rate_nm_per_s(p.duration_s)) <= 1e-6 * v


@pytest.mark.parametrize("kw", RASTERS)
def test_raster_slow_axis_holds_while_scanning_and_steps_one_pitch_per_line(kw):
    p = raster(**kw)
    spec = p.spec()
    lo, hi = spec["slow_range_nm"]
    tau, rate, lines, bidir = spec["turnaround"], spec["line_rate_hz"], spec["lines"], spec["bidirectional"]
    tl, tt = 1 / rate, tau / rate
    pitch = (hi - lo) / (lines - 1)
    s0 = tt / 2 if bidir else math.acos(1 - tau) / (2 * math.pi) * tt
    slow = p.axes["y"]
    for i in range(lines):
        ts = i * tl + s0 + np.linspace(0.0, 1.0, 51) * (1 - tau) * tl
        np.testing.assert_allclose(slow.position_nm(ts), lo + i * pitch, atol=1e-9)
        assert np.abs(slow.rate_nm_per_s(ts)).max() <= 1e-6
    # between two lines it moves monotonically, by one pitch, within the turnaround
    for i in range(lines - 1):
        ts = (i + 1) * tl - (tt - s0) + np.linspace(0.0, tt, 201)
        y = slow.position_nm(ts)
        assert np.all(np.diff(y) >= -1e-9)
        assert y[-1] - y[0] == pytest.approx(pitch, rel=1e-9)


@pytest.mark.parametrize("lines", [2, 3, 7, 10])
def test_raster_line_count_is_the_fast_axis_reversals_plus_one(lines):
    p = raster(lines=lines, line_rate_hz=200.0)
    y = p.axes["x"].position_nm(np.linspace(0.0, p.duration_s, 200_001))
    d = np.sign(np.diff(y))
    d = d[d != 0]
    assert np.count_nonzero(d[1:] != d[:-1]) + 1 == lines


def test_unidirectional_raster_sweeps_every_line_the_same_way():
    p = raster(bidirectional=False, turnaround=0.4, lines=5)
    x = p.axes["x"]
    tl = 1 / 100.0
    s0 = math.acos(1 - 0.4) / (2 * math.pi) * 0.4 * tl
    mid = np.arange(5) * tl + s0 + 0.3 * tl  # the same instant of every line's scan
    assert np.ptp(x.position_nm(mid)) < 1e-9
    assert np.all(x.rate_nm_per_s(mid) > 0)
    assert x.position_nm(0.0) == pytest.approx(-100.0) and x.position_nm(p.duration_s) == pytest.approx(-100.0)


def test_raster_reports_its_fundamental_and_turnaround_for_the_content_checks():
    bi, uni = raster().axes["x"], raster(bidirectional=False).axes["x"]
    assert isinstance(bi, RasterFast) and isinstance(raster().axes["y"], RasterSlow)
    assert bi.fundamental()[:2] == ("line_rate_hz", 50.0) and uni.fundamental()[:2] == ("line_rate_hz", 100.0)
    assert bi.segments()[0][:2] == ("turnaround", pytest.approx(1e-3))
    assert bi._range_field(True) == "fast_range_nm" and raster().axes["y"]._range_field(False) == "slow_range_nm"
    assert bi._rate_field() == "line_rate_hz"


def test_raster_axes_default_to_the_stage_order_and_can_swap():
    p = stage_from_spec({"kind": "raster", "fast_axis": "y"}, XY)
    assert isinstance(p.axes["y"], RasterFast) and isinstance(p.axes["x"], RasterSlow)
    p = stage_from_spec({"kind": "raster", "fast_axis": "z", "slow_axis": "x"}, ["x", "y", "z"])
    assert set(p.axes) == {"x", "z"}


# -- spiral -------------------------------------------------------------------------------------

def _polar(p: StagePath, t, center=(0.0, 0.0)):
    x = p.axes["x"].position_nm(t) - center[0]
    y = p.axes["y"].position_nm(t) - center[1]
    return np.hypot(x, y), np.unwrap(np.arctan2(y, x))


@pytest.mark.parametrize("spec", [
    {"kind": "spiral"},
    {"kind": "spiral", "center_nm": [10.0, -5.0], "radius_nm": 40.0, "turns": 3.5, "frequency_hz": 20.0},
    {"kind": "spiral", "mode": "clv", "turns": 4.0},
])
def test_spiral_radius_grows_linearly_in_the_angle(spec):
    p = stage_from_spec(spec, XY)
    s = p.spec()
    t = np.linspace(0.0, p.duration_s, 100_001)
    r, th = _polar(p, t, s["center_nm"])
    keep = r > 1e-6 * s["radius_nm"]  # the angle is undefined at the centre (where it starts, at θ = 0)
    np.testing.assert_allclose(r[keep], s["radius_nm"] * th[keep] / (2 * np.pi * s["turns"]), rtol=1e-7, atol=1e-9)
    assert r[-1] == pytest.approx(s["radius_nm"]) and th[-1] == pytest.approx(2 * np.pi * s["turns"])
    if s["mode"] == "cav":
        np.testing.assert_allclose(th, 2 * np.pi * s["frequency_hz"] * t, atol=1e-9)
        assert p.duration_s == pytest.approx(s["turns"] / s["frequency_hz"])


def test_inward_spiral_is_the_outward_one_reversed():
    out = stage_from_spec({"kind": "spiral", "turns": 3.0}, XY)
    inw = stage_from_spec({"kind": "spiral", "turns": 3.0, "inward": True}, XY)
    t = np.linspace(0.0, out.duration_s, 1001)
    for a in XY:
        np.testing.assert_allclose(inw.axes[a].position_nm(t), out.axes[a].position_nm(out.duration_s - t), atol=1e-9)
    assert inw.axes["x"].position_nm(0.0) == pytest.approx(100.0)


@pytest.mark.parametrize("spec", [
    {"kind": "spiral", "mode": "clv"},
    {"kind": "spiral", "mode": "clv", "speed_nm_per_s": 8000.0, "max_frequency_hz": 200.0, "turns": 5.0},
    {"kind": "spiral", "mode": "clv", "duration_s": 0.3, "max_frequency_hz": 300.0},
])
def test_clv_spiral_has_constant_speed_after_its_capped_start(spec):
    p = stage_from_spec(spec, XY)
    s = p.spec()
    v, fmax = s["speed_nm_per_s"], s["max_frequency_hz"]
    t = np.linspace(0.0, p.duration_s, 200_001)
    speed = np.hypot(p.axes["x"].rate_nm_per_s(t), p.axes["y"].rate_nm_per_s(t))
    _, th = _polar(p, t)
    omega = np.gradient(th, t)
    assert omega[1:-1].max() <= 2 * np.pi * fmax * (1 + 1e-4)  # never faster than the cap
    capped = omega[1:-1] > 2 * np.pi * fmax * (1 - 1e-4)
    assert capped[:100].all() and not capped[-100:].any()  # the cap holds at the start only
    free = np.flatnonzero(~capped)[0] + 1
    np.testing.assert_allclose(speed[free:-1], v, rtol=1e-9)
    assert np.all(speed[:free] <= v * (1 + 1e-9))
    if "duration_s" in spec:
        assert p.duration_s == pytest.approx(spec["duration_s"], rel=1e-9)


def test_spiral_fundamental_names_the_parameter_that_sets_it():
    assert stage_from_spec({"kind": "spiral"}, XY).axes["x"].fundamental()[:2] == ("frequency_hz", 50.0)
    assert stage_from_spec({"kind": "spiral", "duration_s": 0.5}, XY).axes["x"].fundamental()[:2] == \
        ("duration_s", 20.0)
    clv = stage_from_spec({"kind": "spiral", "mode": "clv"}, XY).axes["y"]
    assert isinstance(clv, SpiralAxis) and clv.fundamental()[:2] == ("max_frequency_hz", pytest.approx(500.0))
    slow = stage_from_spec({"kind": "spiral", "mode": "clv", "speed_nm_per_s": 100.0, "max_frequency_hz": 1e3},
                           XY).axes["x"]
    f_centre = 100.0 * 10 / 100.0  # speed/(2π·b), b = R/(2π·turns)
    assert slow.fundamental()[:2] == ("speed_nm_per_s", pytest.approx(f_centre))


# -- lissajous ----------------------------------------------------------------------------------

def test_lissajous_matches_the_closed_form():
    spec = {"kind": "lissajous", "center_nm": [5.0, -3.0], "amplitude_nm": [80.0, 60.0],
            "frequency_hz": [30.0, 70.0], "phase_rad": 0.4}
    p = stage_from_spec(spec, XY)
    t = np.linspace(0.0, p.duration_s, 10_001)
    np.testing.assert_allclose(p.axes["x"].position_nm(t), 5 + 80 * np.sin(2 * np.pi * 30 * t + 0.4), atol=1e-9)
    np.testing.assert_allclose(p.axes["y"].position_nm(t), -3 + 60 * np.sin(2 * np.pi * 70 * t), atol=1e-9)
    assert p.duration_s == pytest.approx(0.1)  # 30/70 = 3/7: the figure closes after 3/30 s


@pytest.mark.parametrize(("freqs", "duration_s"), [([50.0, 40.0], 0.1), ([60.0, 40.0], 0.05),
                                                   ([50.0, 50.0 * math.sqrt(2)], 0.1), ([101.0, 3.0], 0.1)])
def test_lissajous_default_duration_is_one_figure(freqs, duration_s):
    p = stage_from_spec({"kind": "lissajous", "frequency_hz": freqs}, XY)
    assert p.duration_s == pytest.approx(duration_s)


def test_lissajous_ramp_starts_at_the_centre_at_rest():
    p = stage_from_spec({"kind": "lissajous", "ramp_s": 0.02}, XY)
    assert p.duration_s == pytest.approx(0.12)
    for a in XY:
        assert p.axes[a].position_nm(0.0) == pytest.approx(0.0) and p.axes[a].rate_nm_per_s(0.0) == pytest.approx(0.0)
    assert p.axes["x"].segments() == [("ramp_s", 0.02, "the ramp ramp_s")]


# -- tables -------------------------------------------------------------------------------------

def test_stage_table_interpolates_each_axis():
    spec = {"kind": "table", "axes": ["y", "x"], "points": [[0, 0, 10], [0.01, 40, 20], [0.02, 0, 30]]}
    p = stage_from_spec(spec, XY)
    assert p.kind == "table" and list(p.axes) == ["x", "y"] and p.duration_s == pytest.approx(0.02)
    assert p.axes["y"].position_nm([0.005, 0.015]).tolist() == pytest.approx([20.0, 20.0])
    assert p.axes["x"].position_nm([0.005, 0.015]).tolist() == pytest.approx([15.0, 25.0])
    prev = stage_from_spec({**spec, "interpolation": "previous"}, XY)
    assert prev.axes["x"].position_nm([0.005, 0.015]).tolist() == [10.0, 20.0]
    assert isinstance(prev.axes["x"], Table) and prev.axes["x"].interpolation == "previous"


@pytest.mark.parametrize(("spec", "field", "text"), [
    ({"kind": "table", "points": [[0, 1, 2], [0, 1, 2]]}, "points[1].t_s", "increase strictly"),
    ({"kind": "table", "points": [[0.5, 1, 2], [1, 1, 2]]}, "points[0].t_s", "starts at t = 0"),
    ({"kind": "table", "points": [[0, 1, 2], [1, 1]]}, "points[1]", "[t_s, x_nm, y_nm]"),
    ({"kind": "table", "points": [[0, 1, 2], [1, 1, float("nan")]]}, "points[1].y_nm", "finite"),
    ({"kind": "table", "axes": ["x", "x"], "points": [[0, 1, 2], [1, 1, 1]]}, "axes[1]", "named twice"),
    ({"kind": "table", "axes": ["q"], "points": [[0, 1], [1, 1]]}, "axes[0]",
     "unknown axis 'q'; the stage's axes: x, y"),
    ({"kind": "table", "points": [[0, 1, 2]]}, "points", "at least 2 rows"),
])
def test_bad_stage_tables_name_the_row_and_column(spec, field, text):
    err = refused(spec)
    assert err.field == field and text in str(err)


def test_csv_tables_load_and_their_errors_name_the_file_and_line(tmp_path):
    c = tmp_path / "scan.csv"
    c.write_text("t_s,x_nm,y_nm\n0,0,0\n0.01,40,-10\n\n0.02,0,-20\n")
    p = load_stage_path(c, XY)
    assert p.axes["x"].position_nm(0.005) == pytest.approx(20.0) and p.axes["y"].position_nm(0.015) == \
        pytest.approx(-15.0)
    one = tmp_path / "one.csv"
    one.write_text("t_s,position_nm\n0,0\n0.01,10\n")
    assert list(load_stage_path(one, ["z"]).axes) == ["z"]
    for body, field, text in [
        ("t_s,x_nm,q_nm\n0,0,0\n1,1,1\n", "header", "column 'q_nm' names no axis of the stage"),
        ("t_s,x_nm,y_nm\n0,0,0\n\n0,1,1\n", "line 4", "t_s: times must increase strictly"),
        ("t_s,x_nm,y_nm\n0,0,0\n1,a,1\n", "line 3", "x_nm: a number expected"),
        ("t_s,x_nm,y_nm\n0,0,0\n1,1\n", "line 3", "3 columns expected"),
        ("t_s,x_nm,y_nm\n0,0,0\n1,1,inf\n", "line 3", "y_nm: must be finite"),
        ("t_s,x_nm,x_nm\n0,0,0\n1,1,1\n", "header", "named twice"),
    ]:
        c.write_text(body)
        with pytest.raises(TrajectoryError) as err:
            load_stage_path(c, XY)
        assert err.value.field == field and text in str(err.value) and str(c) in str(err.value), body
        if field == "header" and "q_nm" in body:
            assert "x, y" in str(err.value)


def test_spec_files_load_and_their_errors_name_the_file(tmp_path):
    y = tmp_path / "r.yaml"
    y.write_text("kind: raster\nlines: 4\nline_rate_hz: 2.5e1\n")
    assert load_stage_path(y, XY).duration_s == pytest.approx(0.16)
    y.write_text("kind: raster\nlines: four\n")
    with pytest.raises(TrajectoryError) as err:
        load_stage_path(y, XY)
    assert err.value.field == "lines" and str(err.value).startswith(f"{y}: lines: an integer is needed")
    j = tmp_path / "s.json"
    j.write_text(json.dumps({"axes": {"y": {"kind": "sine", "frequency_hz": -1}}}))
    with pytest.raises(TrajectoryError) as err:
        load_stage_path(j, XY)
    assert err.value.field == "axes.y.frequency_hz" and "axis y: must be > 0" in str(err.value)


# -- per-axis and 1-D specs ---------------------------------------------------------------------

def test_per_axis_specs_and_one_dimensional_specs():
    p = stage_from_spec({"axes": {"y": {"kind": "sine", "amplitude_nm": 20}, "x": {"kind": "trapezoid"}}}, XY)
    assert p.kind == "axes" and list(p.axes) == ["x", "y"] and p.duration_s == pytest.approx(0.08)
    assert isinstance(p.axes["y"], Sine) and p.axes["y"].amplitude_nm == 20
    one = stage_from_spec({"kind": "square"}, ["x"])
    assert one.kind == "square" and list(one.axes) == ["x"]
    only_y = stage_from_spec({"kind": "sine", "axis": "y"}, XY)
    assert list(only_y.axes) == ["y"] and only_y.spec()["axis"] == "y"
    assert stage_from_spec(only_y.spec(), XY) == only_y


@pytest.mark.parametrize(("spec", "field", "text"), [
    ({"axes": {"y": {"kind": "sine", "amplitude_nm": "big"}}}, "axes.y.amplitude_nm", "axis y: a number is needed"),
    ({"axes": {"x": {"kind": "wobble"}}}, "axes.x.kind", "axis x: unknown kind 'wobble'"),
    ({"axes": {"z": {"kind": "sine"}}}, "axes.z", "unknown axis 'z'; the stage's axes: x, y"),
    ({"kind": "axes", "axes": {}}, "axes", "a mapping axis"),
    ({"kind": "trapezoid"}, "kind", "a stage of 2 axes (x, y) needs a path per axis"),
    ({"kind": "sine", "axis": "q"}, "axis", "unknown axis 'q'"),
    ({"kind": "raster", "lines": "10"}, "lines", "an integer is needed"),
    ({"kind": "raster", "lines": True}, "lines", "an integer is needed"),
    ({"kind": "raster", "lines": 1}, "lines", "[2, 100000]"),
    ({"kind": "raster", "fast_range_nm": [100, -100]}, "fast_range_nm", "lo < hi"),
    ({"kind": "raster", "slow_range_nm": [1, 2, 3]}, "slow_range_nm", "two numbers [lo, hi]"),
    ({"kind": "raster", "slow_range_nm": [0, float("inf")]}, "slow_range_nm[1]", "finite"),
    ({"kind": "raster", "turnaround": 0.6}, "turnaround", "(0, 0.5]"),
    ({"kind": "raster", "bidirectional": 1}, "bidirectional", "true or false"),
    ({"kind": "raster", "lnies": 4}, "lnies", "fields: fast_axis, slow_axis"),
    ({"kind": "raster", "fast_axis": "z"}, "fast_axis", "the stage's axes: x, y"),
    ({"kind": "raster", "fast_axis": "x", "slow_axis": "x"}, "slow_axis", "must differ"),
    ({"kind": "raster", "duration_s": 0.2}, "duration_s", "disagrees with lines/line_rate_hz = 0.1"),
    ({"kind": "spiral", "mode": "cvl"}, "mode", "'cav', 'clv'"),
    ({"kind": "spiral", "speed_nm_per_s": 100}, "speed_nm_per_s", "clv spiral only"),
    ({"kind": "spiral", "axes": ["x"]}, "axes", "2 axis names"),
    ({"kind": "spiral", "center_nm": [0, float("nan")]}, "center_nm[1]", "finite"),
    ({"kind": "spiral", "frequency_hz": 50, "duration_s": 1}, "duration_s", "disagrees"),
    ({"kind": "spiral", "mode": "clv", "duration_s": 0.01, "max_frequency_hz": 100}, "duration_s",
     "turns/max_frequency_hz"),
    ({"kind": "lissajous", "frequency_hz": [50]}, "frequency_hz", "two numbers [fx, fy]"),
    ({"kind": "lissajous", "frequency_hz": [50, 0]}, "frequency_hz[1]", "> 0"),
    ({"kind": "lissajous", "amplitude_nm": [-1, 1]}, "amplitude_nm[0]", "≥ 0"),
    ({"kind": "blob"}, "kind", "unknown kind 'blob'; known: raster, spiral, lissajous, table, axes"),
    ({}, "kind", "required"),
    ([1, 2], "spec", "a mapping"),
])
def test_bad_specs_name_the_field_and_the_constraint(spec, field, text):
    err = refused(spec)
    assert err.field == field and text in str(err), str(err)


def test_a_stage_kind_needs_its_axes():
    for kind in ("raster", "spiral", "lissajous"):
        err = refused({"kind": kind}, ["x"])
        assert err.field == "axes" and "the stage has 1 (x)" in str(err)


@pytest.mark.parametrize("spec", [
    {"kind": "raster", "fast_axis": "y", "lines": 7, "bidirectional": False, "turnaround": 0.25},
    {"kind": "spiral", "mode": "clv", "duration_s": 0.3},
    {"kind": "spiral", "mode": "clv", "duration_s": 0.3, "max_frequency_hz": 300.0, "inward": True},
    {"kind": "spiral", "duration_s": 0.3, "axes": ["y", "x"]},
    {"kind": "lissajous", "frequency_hz": [33.0, 47.0], "ramp_s": 0.01, "center_nm": [1, 2]},
    {"axes": {"x": {"kind": "sine"}, "y": {"kind": "square", "high_nm": 20}}},
])
def test_spec_round_trips(spec):
    p = stage_from_spec(spec, XY)
    s = p.spec()
    assert json.loads(json.dumps(s)) == s
    assert stage_from_spec(s, XY) == p and stage_from_spec(s, XY).spec() == s


# -- rates: the derivative of the positions, for every kind -------------------------------------

RATE_PATHS = [
    {"kind": "raster"},
    {"kind": "raster", "bidirectional": False, "turnaround": 0.3},
    {"kind": "spiral"},
    {"kind": "spiral", "mode": "clv"},
    {"kind": "spiral", "mode": "clv", "inward": True, "turns": 2.5, "center_nm": [3, 4]},
    {"kind": "lissajous", "ramp_s": 0.013},
    {"kind": "table", "points": [[0, 0, 10], [0.01, 40, 20], [0.02, 0, 30]]},
]


@pytest.mark.parametrize("spec", RATE_PATHS)
def test_rate_is_the_derivative_of_the_position(spec):
    """The central difference with h = 10⁻⁷ s against rate_nm_per_s at 3000 seeded instants. The
    shapes are C1 (the raster's slow step, a table's corners: a kink), so near a knot the
    difference mixes two slopes: tolerance 10⁻³ of the peak rate — a wrong factor, sign or term
    (the ramp's envelope term is half the peak) is far beyond it."""
    p = stage_from_spec(spec, XY)
    rng = np.random.default_rng(7)
    h = 1e-7
    t = np.sort(rng.uniform(h, p.duration_s - h, 3000))
    for axis, traj in p.axes.items():
        peak = np.abs(traj.rate_nm_per_s(np.linspace(0.0, p.duration_s, 20_001))).max()
        numeric = (traj.position_nm(t + h) - traj.position_nm(t - h)) / (2 * h)
        err = np.abs(numeric - traj.rate_nm_per_s(t))
        if spec["kind"] == "table":  # corners at the points: skip the instants within h of one
            err = err[np.min(np.abs(t[:, None] - np.array([0.01, 0.02])[None, :]), axis=1) > h]
        assert err.max() <= 1e-3 * peak, axis


# -- validation ---------------------------------------------------------------------------------

def test_named_stage_defaults_validate_on_lab_plate_at_10_khz():
    for name in ("raster", "spiral", "lissajous"):
        p = named_stage(name, XY)
        refs = validate_stage(p, LIMITS)
        assert set(refs) == {"x", "y"} and refs["x"].size == refs["y"].size == round(p.duration_s / 1e-4) + 2
    assert named_stage("raster", XY).duration_s == pytest.approx(0.1)
    err = pytest.raises(TrajectoryError, named_stage, "zigzag", XY).value
    assert err.field == "name" and "raster, spiral, lissajous" in str(err)


@pytest.mark.parametrize(("spec", "field", "text"), [
    # 200 nm at 2 kHz line rate, half of it turning: 489 µm/s = 49 nm per tick, above 25.2 nm
    ({"kind": "raster", "line_rate_hz": 2000.0, "turnaround": 0.5}, "x.line_rate_hz", "axis x: too fast"),
    ({"kind": "raster", "slow_range_nm": [-100, 200]}, "y.slow_range_nm", "axis y: reaches 200 nm"),
    ({"kind": "raster", "fast_range_nm": [-300, 0]}, "x.fast_range_nm", "axis x: reaches -300 nm"),
    ({"kind": "raster", "line_rate_hz": 1500.0}, "x.turnaround", "axis x: the turnaround turnaround/line_rate_hz"),
    ({"kind": "raster", "line_rate_hz": 10000.0, "turnaround": 0.5}, "x.line_rate_hz", "Nyquist"),
    ({"kind": "lissajous", "frequency_hz": [50, 3000]}, "y.frequency_hz", "axis y: the Lissajous frequency_hz"),
    ({"kind": "spiral", "radius_nm": 160}, "x.radius_nm", "above the limit"),
])
def test_validation_errors_name_the_axis_and_the_constraint(spec, field, text):
    p = stage_from_spec(spec, XY)
    with pytest.raises(TrajectoryError) as err:
        validate_stage(p, LIMITS)
    assert err.value.field == field and text in str(err.value), str(err.value)


def test_validation_needs_limits_for_every_axis_of_the_path():
    with pytest.raises(TrajectoryError) as err:
        validate_stage(named_stage("raster", XY), {"x": LAB})
    assert err.value.field == "y" and "axis y: no limits" in str(err.value)


def test_shorter_references_hold_their_last_sample_to_the_common_length():
    p = stage_from_spec({"axes": {"x": {"kind": "sine", "duration_s": 0.08},
                                  "y": {"kind": "triangle", "period_s": 0.02, "duration_s": 0.03}}}, XY)
    refs = validate_stage(p, LIMITS)
    assert p.duration_s == pytest.approx(0.08)
    assert refs["x"].size == refs["y"].size == 802
    n_y = round(0.03 / 1e-4) + 2
    assert np.all(refs["y"][n_y:] == refs["y"][n_y - 1])
    assert np.ptp(refs["y"][:n_y]) > 100  # the triangle itself is there


# -- fuzzing: anything else is a TrajectoryError ------------------------------------------------

leaves = (st.none() | st.booleans() | st.integers(min_value=-10**400, max_value=10**400)
          | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12)
          | st.sampled_from(["x", "y", "z", "cav", "clv", "linear", "previous", *STAGE_KINDS, "axes", "sine"]))
json_values = st.recursive(leaves, lambda inner: st.lists(inner, max_size=5)
                           | st.dictionaries(st.text(max_size=6), inner, max_size=5), max_leaves=25)
numbers = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(-10**30, 10**30)
           | st.floats(1e-6, 1e4) | st.sampled_from([0, 1, 2, 0.5, 1e-300, 1e308, -1e308, 5e-324]))
plausible = (numbers | st.lists(numbers, min_size=0, max_size=3) | st.booleans()
             | st.sampled_from(["x", "y", "z", "cav", "clv", "linear", "previous"])
             | st.lists(st.sampled_from(["x", "y", "z", 3]), max_size=3)
             | st.lists(st.lists(numbers, min_size=2, max_size=4), max_size=6))
FIELDS = {
    "raster": ["fast_axis", "slow_axis", "fast_range_nm", "slow_range_nm", "lines", "line_rate_hz",
               "bidirectional", "turnaround", "duration_s"],
    "spiral": ["axes", "center_nm", "radius_nm", "turns", "mode", "frequency_hz", "speed_nm_per_s",
               "max_frequency_hz", "duration_s", "inward"],
    "lissajous": ["axes", "center_nm", "amplitude_nm", "frequency_hz", "phase_rad", "ramp_s", "duration_s"],
    "table": ["axes", "points", "interpolation", "duration_s"],
    "axes": ["axes"],
    "sine": ["axis", "offset_nm", "amplitude_nm", "frequency_hz", "phase_rad", "duration_s"],
}
SHORT = {"x": TrajectoryLimits(position_min_nm=-150, position_max_nm=150, slew_v_per_s=2e4, gain_min_nm_per_v=12.6,
                               dt_s=1e-4, max_duration_s=1.0)}
SHORT["y"] = SHORT["z"] = SHORT["x"]


def outcome(spec, axes=XY):
    """stage_from_spec then validate_stage (runs capped at 1 s): a path, or a TrajectoryError."""
    try:
        p = stage_from_spec(spec, axes)
    except TrajectoryError as exc:
        assert isinstance(exc.field, str) and str(exc)
        return exc
    assert isinstance(p, StagePath) and p.axes and set(p.axes) <= set(axes)
    assert math.isfinite(p.duration_s) and p.duration_s > 0
    json.dumps(p.spec(), allow_nan=False)
    try:
        refs = validate_stage(p, SHORT)
    except TrajectoryError as exc:
        return exc
    assert len({r.size for r in refs.values()}) == 1 and all(np.isfinite(r).all() for r in refs.values())
    return p


@settings(max_examples=200, deadline=None, derandomize=True)
@given(value=json_values, axes=st.sampled_from([XY, ["x"], ["x", "y", "z"]]))
def test_arbitrary_json_only_raises_trajectory_errors(value, axes):
    outcome(value, axes)


small = st.floats(-300, 300) | st.integers(-300, 300)
axis_names = st.sampled_from(["x", "y", "z"])
pair = st.lists(small, min_size=2, max_size=2)
LIKELY = {  # values of each field's type, mostly valid, so the fuzzing reaches the builders and validation
    "fast_axis": axis_names, "slow_axis": axis_names, "axis": axis_names,
    "axes": st.lists(axis_names, min_size=1, max_size=3, unique=True),
    "fast_range_nm": pair, "slow_range_nm": pair, "center_nm": pair, "amplitude_nm": pair,
    "lines": st.integers(1, 300), "line_rate_hz": st.floats(0.5, 3e3), "turnaround": st.floats(0.01, 0.6),
    "bidirectional": st.booleans(), "inward": st.booleans(), "mode": st.sampled_from(["cav", "clv"]),
    "radius_nm": st.floats(0.1, 200), "turns": st.floats(0.2, 40), "frequency_hz": st.floats(0.5, 3e3),
    "speed_nm_per_s": st.floats(10, 1e5), "max_frequency_hz": st.floats(1, 3e3), "duration_s": st.floats(0.001, 1.2),
    "phase_rad": small, "ramp_s": st.floats(0, 0.3), "offset_nm": small, "period_s": st.floats(1e-4, 0.1),
    "interpolation": st.sampled_from(["linear", "previous"]),
    "points": st.lists(st.lists(st.floats(0, 1) | small, min_size=2, max_size=4), min_size=2, max_size=6),
}
LIKELY_BY_KIND = {("spiral", "axes"): st.lists(axis_names, min_size=2, max_size=2, unique=True),
                  ("lissajous", "axes"): st.lists(axis_names, min_size=2, max_size=2, unique=True),
                  ("lissajous", "frequency_hz"): st.lists(st.floats(0.5, 3e3), min_size=2, max_size=2),
                  ("lissajous", "amplitude_nm"): st.lists(st.floats(0, 200), min_size=2, max_size=2)}


@st.composite
def kind_specs(draw):
    """A spec of one kind: its own fields (now and then a foreign one), each drawn from values of
    its type — all of them (a spec that often builds) or mixed with arbitrary JSON."""
    kind = draw(st.sampled_from(sorted(FIELDS)))
    keys = draw(st.lists(st.sampled_from(FIELDS[kind]), max_size=6, unique=True))
    if draw(st.integers(0, 9)) == 7:  # not 0: hypothesis draws the smallest value often
        keys.append(draw(st.text(max_size=5)))
    clean = draw(st.booleans())
    spec = {}
    for k in keys:
        typed = LIKELY_BY_KIND.get((kind, k), LIKELY.get(k, plausible))
        spec[k] = draw(typed if clean else st.one_of(typed, plausible, json_values))
    if kind == "table" and clean and draw(st.booleans()):  # rows as wide as the axes, times increasing
        width = 1 + len(spec.get("axes", [1, 2]))
        n = draw(st.integers(2, 6))
        spec["points"] = [[i * draw(st.floats(1e-3, 0.2)) if i else 0.0, *draw(st.lists(small, min_size=width - 1,
                                                                                        max_size=width - 1))]
                          for i in range(n)]
    if kind == "axes":
        one_d = st.fixed_dictionaries({"kind": st.sampled_from(["sine", "square", "sine", "x"])},
                                      optional={k: LIKELY[k] for k in ("offset_nm", "frequency_hz", "duration_s",
                                                                       "period_s")})
        spec["axes"] = draw(st.dictionaries(st.sampled_from(["x", "y", "z", "x", "y", "q"]), one_d, max_size=3))
    else:
        spec["kind"] = kind
    return spec


@settings(max_examples=200, deadline=None, derandomize=True)
@given(spec=kind_specs(), axes=st.sampled_from([XY, ["x"], ["x", "y", "z"]]))
def test_arbitrary_fields_on_each_kind_only_raise_trajectory_errors(spec, axes):
    outcome(spec, axes)


def test_deep_nesting_is_a_trajectory_error():
    deep: object = 1.0
    for _ in range(5000):
        deep = [deep]
    for spec in ({"kind": "raster", "lines": deep}, {"kind": deep}, {"axes": {"x": {"kind": "sine", "amplitude_nm":
                                                                                     deep}}}):
        assert isinstance(outcome(spec), TrajectoryError)
