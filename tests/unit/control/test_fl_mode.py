"""FL on a stage with a mechanical mode (piezod.control.fl_mode,
docs/control.md#a-stage-with-a-mechanical-mode): the sim stage (2.5 kHz, ζ = 0.03, lab-plate
hysteresis, 20 µs sensor latency)
tracking a ±100 nm, 500 Hz smoothed triangle at 20 kHz. Seeded, lockstep (no wall clock)."""

import dataclasses
import math
import tracemalloc

import numpy as np
import pytest

from piezod.control import ControllerConfigError, FeedbackLinearization, make_controller
from piezod.control.fl import fl_step
from piezod.control.fl_mode import damping_gains, filter_matrices, fl_mode_step, smoothed_triangle
from piezod.control.metrics import tracking_metrics
from piezod.model.dynamic import StageMode, discretize
from piezod.model.profile import Dynamics, load_profile, profile_mapping
from piezod.runtime.lockstep import run_lockstep
from piezod.testing import started
from piezod_sim import SimDriver

RATE = 20_000.0
DT = 1.0 / RATE
F_N, ZETA = 2500.0, 0.03
TRUE_MODE = StageMode(F_N, ZETA)


def stage_profile(mode):
    return dataclasses.replace(load_profile("lab-plate"), dynamics=Dynamics(0.0, 2e-5, mode))


@pytest.fixture(scope="module")
def scan():
    return smoothed_triangle(100.0, 500.0, 2e-4, 0.04)


def track(ctrl_profile, traj, noise=0.0, seed=0, safety=None, **options):
    d = started(SimDriver(), {"profile": profile_mapping(stage_profile(TRUE_MODE)),
                              "stage": {"frequency_hz": F_N, "damping_ratio": ZETA},
                              "sensor": {"noise_rms_nm": noise, "seed": seed, "latency_samples": 2}})
    c = make_controller("fl", ctrl_profile, DT, **options)
    run = run_lockstep(d, c, traj, ctrl_profile, RATE, safety=safety)
    return run, tracking_metrics(run)


def test_the_scan_starts_at_rest_and_turns_at_plus_minus_100_nm(scan):
    t = np.arange(0.0, 0.04, 1e-6)
    y = scan.position_nm(t)
    assert y[0] == 0.0 and 0.0 < y[1] < 1e-4  # from rest, jerk-limited: cubic in t at the start
    assert np.max(y) == pytest.approx(100.0) and np.min(y) == pytest.approx(-100.0)


def test_dynamic_fl_tracks_the_fast_scan_far_better_than_static(scan):
    # exact model, no noise. Static FL puts the 2.5 kHz mode in its one-tick loop: it rings at
    # hundreds of nm (and still ~20 nm at lambda*dt = 0.005, far too slow a loop).
    # The daemon's checks trip on that ringing within 2 ms (a reading jumps by more than
    # max_jump_nm, then leaves the position limits) and end the run, as lockstep runs the daemon's
    # engine: off here, to measure how bad it gets.
    tripped, _ = track(stage_profile(None), scan)
    assert tripped["t_s"].size < 100
    _, static = track(stage_profile(None), scan, safety={"max_error_nm": None, "max_jump_nm": None,
                                                         "position_limits_nm": (-1e4, 1e4)})
    _, slow = track(stage_profile(None), scan, lambda_per_s=0.005 * RATE)
    run, dyn = track(stage_profile(TRUE_MODE), scan)
    assert static["rms_error_nm"] > 100.0
    assert static["rms_error_nm"] / dyn["rms_error_nm"] > 100.0
    assert slow["rms_error_nm"] / dyn["rms_error_nm"] > 10.0
    # What is left is the one-tick preview: r'' is extrapolated T/2 + r = 45 µs ahead, wrong by
    # J·45 µs/ω_n² ≈ 2 nm of force for a tick at each of a corner's four jerk jumps
    # (J = r''_max/blend ≈ 1.1e13 nm/s³); the damped internal model (ζ_c = 0.7) turns that into
    # ≲ 3 nm of error near the corners, a fraction of it in RMS over the scan.
    assert dyn["rms_error_nm"] < 2.0
    assert dyn["max_error_nm"] < 4.0
    # the law, not the slew clamp, shaped the drive (the last tick sees the reference stop dead)
    assert run["clamped"][:-1].sum() == 0


@pytest.mark.parametrize("mode", [StageMode(F_N * 1.02, ZETA), StageMode(F_N, ZETA * 1.3),
                                  StageMode(F_N * 0.98, ZETA * 0.7), StageMode(F_N * 1.05, ZETA)],
                         ids=["f+2%", "zeta+30%", "f-2%,zeta-30%", "f+5%"])
def test_stable_with_a_mismatched_mode(scan, mode):
    run, m = track(stage_profile(mode), scan, noise=1.0 / 3.0, seed=3)
    assert np.all(np.isfinite(run["voltage_v"]))
    assert m["rms_error_nm"] < 4.0 and m["max_error_nm"] < 8.0
    e = run["position_nm"] - scan.position_nm(run["measured_at_s"])
    n = e.size // 4
    # not growing: the last quarter no worse than the second
    assert np.sqrt(np.mean(e[-n:] ** 2)) < 1.5 * np.sqrt(np.mean(e[n:2 * n] ** 2))


def test_noise_adds_little(scan):
    _, clean = track(stage_profile(TRUE_MODE), scan)
    _, noisy = track(stage_profile(TRUE_MODE), scan, noise=1.0 / 3.0, seed=7)
    # the sensor noise reaches the drive through the mismatch filter only (λ = ω_n/2)
    assert noisy["rms_error_nm"] < clean["rms_error_nm"] + 0.5


def test_no_mode_runs_the_static_kernel_bit_for_bit():
    # a profile without a mode (and a mode with compensate_dynamics=False) runs fl_step on the
    # very arrays it always had: same outputs, bit for bit
    rng = np.random.default_rng(5)
    for prof, kw in ((load_profile("lab-plate"), {}), (stage_profile(TRUE_MODE), {"compensate_dynamics": False})):
        c = FeedbackLinearization(prof, 1e-4, **kw)
        assert c._mode is None
        p, cc, s, h = c._p.copy(), c._c.copy(), c._s.copy(), c._hist.copy()
        x = 0.0
        for _ in range(300):
            y, ym, ymn = rng.normal(0, 50, 3)
            u = c.update(0.0, 1e-4, y, ym, ymn, x)
            assert u == fl_step(p, cc, s, h, y, ym, ymn, x, 0.0) / 1e-4
            x = float(np.clip(x + u * 1e-4, -10, 10))
        assert c.describe().get("mode") is None


def test_a_mode_selects_the_mode_kernel_and_says_so():
    c = FeedbackLinearization(stage_profile(TRUE_MODE), DT)
    d = c.describe()
    assert d["mode"] == {"frequency_hz": F_N, "damping_ratio": ZETA}
    assert d["lambda_per_s"] == pytest.approx(0.5 * 2 * math.pi * F_N)  # default ω_n/2
    # a lag and a mode: compensated together since the n-state model (tests/unit/control/test_fl_modes.py)
    with_lag = FeedbackLinearization(dataclasses.replace(stage_profile(TRUE_MODE),
                                                         dynamics=Dynamics(1e-5, 2e-5, TRUE_MODE)), DT)
    assert with_lag._mode.n == 3 and with_lag.describe()["lag_s"] == 1e-5
    with pytest.raises(ControllerConfigError, match="mode_damping_ratio"):
        FeedbackLinearization(stage_profile(TRUE_MODE), DT, mode_damping_ratio=0.0)


def test_the_model_predicts_the_sim_stage_exactly(scan):
    # with the exact model the mismatch d is zero to rounding: the model is the sim's ZOH truth
    prof = stage_profile(TRUE_MODE)
    d = started(SimDriver(), {"profile": profile_mapping(prof), "stage": {"frequency_hz": F_N, "damping_ratio": ZETA},
                              "sensor": {"noise_rms_nm": 0.0, "resolution_nm": 0.0, "latency_samples": 2}})
    c = FeedbackLinearization(prof, DT)
    seen = []
    orig = c.update

    def spy(*a):
        u = orig(*a)
        seen.append(c._mode.s[3])  # MS_D
        return u

    c.update = spy
    run_lockstep(d, c, scan, prof, RATE)
    assert np.max(np.abs(seen)) < 1e-6


def test_mismatch_filter_is_critically_damped_at_lambda():
    lam, dt = 3000.0, 1e-4
    phi, gam = filter_matrices(lam, dt)
    x = np.zeros(2)
    for k in range(1, 30):
        x = phi @ x + gam * 1.0
        t = k * dt
        assert x[0] == pytest.approx(1.0 - (1.0 + lam * t) * math.exp(-lam * t), abs=1e-12)


def test_damping_gains_place_the_poles():
    w = TRUE_MODE.omega_rad_s
    disc = discretize(DT, mode=TRUE_MODE)
    k = np.array(damping_gains(disc.phi, disc.gam, w, 0.7, DT))
    got = np.sort_complex(np.linalg.eigvals(disc.phi - np.outer(disc.gam, k)))
    want = np.sort_complex(np.exp(np.roots([1.0, 1.4 * w, w * w]) * DT))
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_the_mode_kernel_allocates_nothing_in_steady_state():
    c = FeedbackLinearization(stage_profile(TRUE_MODE), DT)
    m = c._mode
    args = (c._p, m.c, m.s, m.mats, m.vecs, m.hist)
    x = 0.0
    for i in range(100):  # compile and warm up
        x += fl_mode_step(*args, 0.0, 10.0 * math.sin(i / 5), 10.0 * math.sin((i + 1) / 5), x, i * DT)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for i in range(100, 5100):
            x += fl_mode_step(*args, 0.0, 10.0 * math.sin(i / 5), 10.0 * math.sin((i + 1) / 5), x, i * DT)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 1024  # nothing kept per tick (5000 ticks)


def _loop_with_a_stall(scan, stall_ticks: int, gap_aware: bool):
    """The loop by hand on the sim stage (noise-free), ticks 400 .. 400 + stall_ticks missed: no
    read, no write, the drive held — as when the daemon's loop misses deadlines. Returns the
    readings and the reference at each tick that ran (NaN where missed)."""
    d = started(SimDriver(), {"profile": profile_mapping(stage_profile(TRUE_MODE)),
                              "stage": {"frequency_hz": F_N, "damping_ratio": ZETA},
                              "sensor": {"noise_rms_nm": 0.0, "resolution_nm": 0.0, "latency_samples": 2}})
    c = make_controller("fl", stage_profile(TRUE_MODE), DT)
    off = 2e-5  # the loop takes the reference at the reading's instant (20 µs latency)
    n = 800
    x = 0.0
    c.reset(0.0, math.nan, DT)
    y = np.full(n, np.nan)
    ref = np.full(n, np.nan)
    calls = 0
    for k in range(n):
        t = k * DT
        if 400 <= k < 400 + stall_ticks:
            continue
        d.read(t, DT)
        y[k] = d.position_nm
        ref[k] = scan.position_nm(np.array([max(t - off, 0.0)]))[0]
        ym_next = scan.position_nm(np.array([t + DT - off]))[0]
        t_ctrl = t if gap_aware else calls * DT  # a controller told nothing of the gap
        x = float(np.clip(x + c.update(t_ctrl, DT, y[k], ref[k], ym_next, x) * DT, -10.0, 10.0))
        d.write(t, DT, x)
        calls += 1
    d.close()
    return y, ref


def test_missed_ticks_neither_kick_the_mode_nor_lose_the_model(scan):
    """A 1.85 ms stall (37 ticks) mid-ramp: the controller advances its internal model over the
    missed ticks with the drive held, and the reference's curvature restarts at 0 instead of the
    impulse its second difference across the gap would give. After the gap the error is back to
    the exact model's few nm within 3 ms, and the catch-up of the ~37 nm the reference ran ahead
    moves the stage by a fraction of the daemon's max_jump_nm (100 nm) per tick. Told nothing of
    the gap (t_s one tick on per call), the same law kicks the mode: three times the jumps, more
    than twice the error left after 3 ms (measured, noise-free: 12 / 36 nm, 2.2 / 5.0 nm)."""

    def figures(aware):
        y, ref = _loop_with_a_stall(scan, 37, gap_aware=aware)
        ran = np.flatnonzero(~np.isnan(y))
        after = ran[ran >= 437]
        return float(np.abs(np.diff(y[after])).max()), float(np.nanmax(np.abs(y - ref)[437 + 60:]))

    jump, late = figures(True)
    jump_blind, late_blind = figures(False)
    assert jump < 20.0 and late < 4.0  # 4 nm: the exact model's corner error (the scan's own)
    assert jump < 0.5 * jump_blind and late < 0.6 * late_blind
