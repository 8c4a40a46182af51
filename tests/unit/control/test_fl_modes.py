"""FL on a stage with several modes and a lag (piezod.control.fl_mode, docs/control.md#a-stage-with-a-mechanical-mode):
the internal model over the n-state linear part of ``piezod.model.dynamic.continuous``, its
second-order Taylor inverse, the damping of its dominant mode about the reference's state.

The plant is simulated sample by sample with piezod.model (``ModelPlant``: the lab-plate hysteresis
on the applied voltage, then the exact ZOH linear part of ``discretize``, then seeded white noise),
as the sim driver does for one mode (tests/unit/control/test_fl_mode.py): the stage of two modes,
2.4 kHz ζ 0.02 r 0.75 and 6.5 kHz ζ 0.04 r 0.25, a 10 µs lag, 1.37 samples of sensor latency at
20 kHz, tracking the ±100 nm, 500 Hz smoothed triangle. Seeded, no wall clock."""

import dataclasses
import math
import tracemalloc

import numpy as np
import pytest
from scipy.signal import place_poles

from piezod.control import ControllerConfigError, FeedbackLinearization, make_controller
from piezod.control.fl_mode import (
    M_A2,
    MS_D,
    V_K,
    ModeCompensation,
    damping_gains,
    dominant_mode,
    fl_mode_step,
    inverse_coefficients,
    reference_state,
    smoothed_triangle,
)
from piezod.model import kernels
from piezod.model.dynamic import StageMode, continuous, discretize, predict
from piezod.model.profile import Dynamics, load_profile
from piezod.runtime.lockstep import reference_offset_s

RATE = 20_000.0
DT = 1.0 / RATE
LAG = 1e-5
DELAY = 1.37 * DT
NOISE = 0.3
MODES = (StageMode(2400.0, 0.02, 0.75), StageMode(6500.0, 0.04, 0.25))
ONE_MODE = (StageMode(2400.0, 0.02),)  # the dominant mode alone, residue 1


def stage(modes=MODES, lag_s=LAG, delay_s=DELAY):
    return dataclasses.replace(load_profile("lab-plate"), dynamics=Dynamics(lag_s, delay_s, tuple(modes)))


TRUE = stage()


@pytest.fixture(scope="module")
def scan():
    return smoothed_triangle(100.0, 500.0, 2e-4, 0.04)


class ModelPlant:
    """The stage of ``profile`` simulated tick by tick with piezod.model: ``read()`` at tick k moves
    the stage over the last tick under the drive held since the last ``write`` (x_k), F_k the
    hysteresis output (``kernels.advance`` over the applied voltage, exact for n = 1), s_k =
    Φ s_{k−1} + Γ F_k, and returns the reading of t_k − L, C(Φ_r s_{k−m−1} + Γ_r F_{k−m}) plus
    seeded white noise; ``write(x)`` applies the next tick's voltage (piezod.model.dynamic's
    zero-order-hold convention; ``predict`` gives the same readings open loop)."""

    def __init__(self, profile, n_ticks, noise_nm=0.0, seed=0, x0_v=0.0):
        p = profile.params
        self.p = p.as_array()
        self.ky, self.kz = p.alpha * p.k, (1 - p.alpha) * p.D * p.k
        dyn = profile.dynamics
        self.d = discretize(DT, dyn.lag_s, delay_s=dyn.delay_s, modes=dyn.modes)
        self.z = profile.z_init
        self.x = x0_v
        self.f0 = self.ky * x0_v + self.kz * self.z
        self.s = self.d.rest * self.f0
        self.F = np.zeros(n_ticks + 1)
        self.S = np.zeros((n_ticks + 1, self.s.size))  # S[k] = s_{k−1}
        self.k = 0
        self.noise = np.random.default_rng(seed).normal(0.0, noise_nm, n_ticks + 1)
        self.true_y = np.zeros(n_ticks + 1)

    def read(self):
        k, d = self.k, self.d
        F = self.ky * self.x + self.kz * self.z
        self.F[k] = F
        self.S[k] = self.s
        self.s = d.phi @ self.s + d.gam * F
        j = k - d.m
        y = float(d.c @ (d.phi_r @ self.S[j] + d.gam_r * self.F[j])) if j >= 0 else self.f0
        self.true_y[k] = y
        return y + float(self.noise[k])

    def write(self, x_v):
        if x_v != self.x:
            self.z = kernels.advance(self.p, self.z, x_v - self.x, 1e-10)
            self.x = x_v
        self.k += 1


def track(ctrl_profile, traj, true_profile=TRUE, noise=0.0, seed=0, skip=(), gap_aware=True, tune=None,
          **options):
    """The loop by hand (as ``run_lockstep``: the reference taken at the reading's instant of the
    controller's profile, the 20 V/ms slew and ±10 V clamp) on a ``ModelPlant`` of true_profile.
    skip: ticks missed (no read, no write, the drive held, the stage moving on); gap_aware=False
    tells the controller nothing of them (t_s one period on per call). tune(controller): a hook on the
    built controller. Returns the errors of the readings against the reference at their own
    instants, their RMS and max after the first 10 % (as ``tracking_metrics``), the mismatches d."""
    n = int(round(traj.duration_s * RATE))
    plant = ModelPlant(true_profile, n, noise, seed)
    c = make_controller("fl", ctrl_profile, DT, **options)
    if tune is not None:
        tune(c)
    t = np.arange(n + 1) * DT
    ref = traj.position_nm(np.maximum(t + reference_offset_s(ctrl_profile, DT), 0.0))
    seen = traj.position_nm(np.maximum(t - true_profile.dynamics.delay_s, 0.0))
    c.reset(0.0, math.nan, DT)
    x = 0.0
    e = np.full(n, np.nan)
    d = np.full(n, np.nan)
    clamped = calls = 0
    lim = 20_000.0 * DT
    for k in range(n):
        y = plant.read()
        if k in skip:
            plant.write(x)
            continue
        dx = c.update(t[k] if gap_aware else calls * DT, DT, y, ref[k], ref[k + 1], x) * DT
        calls += 1
        if c._mode is not None:
            d[k] = c._mode.s[MS_D] - plant.noise[k]
        if abs(dx) > lim:
            clamped += 1
            dx = math.copysign(lim, dx)
        x = min(max(x + dx, -10.0), 10.0)
        plant.write(x)
        e[k] = y - seen[k]
    settled = e[n // 10:]
    settled = settled[np.isfinite(settled)]
    return {"rms": float(np.sqrt(np.mean(settled ** 2))), "max": float(np.max(np.abs(settled))), "e": e,
            "d": d, "clamped": clamped, "true_y": plant.true_y[:n], "seen": seen[:n]}


def test_the_model_plant_reads_what_predict_says():
    rng = np.random.default_rng(0)
    x = np.clip(np.cumsum(rng.normal(0.0, 0.2, 400)), -10.0, 10.0)
    x[0] = 0.0
    plant = ModelPlant(TRUE, x.size)
    y = []
    for k in range(x.size):
        if k:
            plant.write(float(x[k]))
        y.append(plant.read())
    want = predict(TRUE.params, x, DT, LAG, delay_s=DELAY, modes=MODES).y_nm
    np.testing.assert_allclose(y, want, rtol=0, atol=1e-9)


@pytest.mark.parametrize(("lag_s", "modes"), [
    (0.0, (StageMode(2500.0, 0.03),)), (3e-5, (StageMode(2500.0, 0.03),)), (LAG, MODES), (0.0, MODES),
    (2e-5, (StageMode(1800.0, 0.05, 0.6), StageMode(4200.0, 0.02, 0.5), StageMode(7300.0, 0.08, -0.2),
            StageMode(12e3, 0.03, 0.1))),
], ids=["one-mode", "one-mode-lag", "two-modes-lag", "two-modes", "four-modes-lag"])
def test_the_inverse_coefficients_are_the_moments_of_the_linear_part(lag_s, modes):
    # G0(s) = C(sI − A)⁻¹B = −Σ s^k C A^−(k+1) B = 1 − c1 s + c2 s² + …: c1 = CA⁻²B, c2 = −CA⁻³B;
    # 1/G0 = 1 + a1 s + a2 s² + O(s³), a1 = c1, a2 = c1² − c2
    A, B, C = continuous(lag_s, modes=modes)
    Ai = np.linalg.inv(A)
    assert -C @ Ai @ B == pytest.approx(1.0, abs=1e-12)
    c1 = C @ Ai @ Ai @ B
    c2 = -C @ Ai @ Ai @ Ai @ B
    a1, a2 = inverse_coefficients(lag_s, modes)
    assert a1 == pytest.approx(c1, rel=1e-9)
    assert a2 == pytest.approx(c1 * c1 - c2, rel=1e-9)
    # and it is the inverse to second order: |1/G0(jω) − (1 + a1 jω − a2 ω²)| = O(ω³), |a3| < 1e-12 s³
    # (an a2 1 % off would leave 8e-8 at 5 Hz, above the bound's 3e-8)
    for f in (2.0, 5.0):
        s = 2j * math.pi * f
        g = C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B)
        assert abs(1.0 / g - (1.0 + a1 * s + a2 * s * s)) < 1e-12 * (2 * math.pi * f) ** 3


def test_one_mode_keeps_its_exact_inverse_and_a_lag_adds_its_own():
    m = StageMode(2500.0, 0.03)
    w = m.omega_rad_s
    assert inverse_coefficients(0.0, m) == (2.0 * 0.03 / w, 1.0 / (w * w))  # bit for bit as before
    a1, a2 = inverse_coefficients(3e-5, m)  # (1 + sτ)(1 + (2ζ/ω)s + s²/ω²), truncated at s²
    assert a1 == pytest.approx(3e-5 + 2 * 0.03 / w, rel=1e-14)
    assert a2 == pytest.approx(1 / w**2 + 3e-5 * 2 * 0.03 / w, rel=1e-14)
    assert inverse_coefficients(3e-5, ()) == (3e-5, 0.0)  # a lag alone: its exact inverse


@pytest.mark.parametrize(("lag_s", "modes"), [(0.0, (StageMode(2500.0, 0.03),)), (LAG, MODES), (0.0, MODES)])
def test_the_reference_state(lag_s, modes):
    A, B, C = continuous(lag_s, modes=modes)
    a1, a2 = inverse_coefficients(lag_s, modes)
    x0, x1, x2 = reference_state(A, B, a1, a2)
    # the state of ẋ = Ax + BF, F = r + a1 ṙ + a2 r̈, with x = X0 r + X1 ṙ + X2 r̈: the powers matched
    np.testing.assert_allclose(A @ x0 + B, 0.0, atol=1e-9)
    np.testing.assert_allclose(A @ x1 + a1 * B, x0, atol=1e-9)
    np.testing.assert_allclose(A @ x2 + a2 * B, x1, atol=1e-12)
    # its output is r: CX0 = 1, CX1 = CX2 = 0 (the conditions that define a1, a2)
    assert C @ x0 == pytest.approx(1.0)
    assert abs(C @ x1) < 1e-15 and abs(C @ x2) < 1e-20
    if len(modes) == 1 and not lag_s:  # one mode: [r, ṙ/ω], as before
        w = modes[0].omega_rad_s
        np.testing.assert_allclose(x0, [1.0, 0.0], atol=1e-15)
        np.testing.assert_allclose(x1, [0.0, 1.0 / w], atol=1e-20)
        np.testing.assert_allclose(x2, [0.0, 0.0], atol=1e-22)


def test_the_dominant_mode_is_the_largest_peak():
    assert dominant_mode(MODES) == 0  # 0.75/0.02 against 0.25/0.04
    # a weak low mode is not the one that rings: 0.05/0.05 against 0.95/0.02
    assert dominant_mode((StageMode(1000.0, 0.05, 0.05), StageMode(3000.0, 0.02, 0.95))) == 1
    # ties: the lowest frequency
    assert dominant_mode((StageMode(5000.0, 0.02, 0.5), StageMode(3000.0, 0.02, 0.5))) == 1
    assert dominant_mode(StageMode(2500.0, 0.03)) == 0


def test_damping_gains_move_the_dominant_pair_and_keep_every_other_pole():
    disc = discretize(DT, LAG, delay_s=DELAY, modes=MODES)
    w = MODES[0].omega_rad_s
    k = damping_gains(disc.phi, disc.gam, w, 0.7, DT, states=[0, 1, 2])
    assert np.all(k[3:] == 0.0)  # the second mode's states are not fed back
    damped = np.exp(np.roots([1.0, 1.4 * w, w * w]) * DT)
    open_loop = np.linalg.eigvals(disc.phi)
    kept = [p for p in open_loop if np.min(np.abs(p - np.exp(np.roots([1.0, 0.04 * w, w * w]) * DT))) > 1e-9]
    assert len(kept) == 3  # the lag's pole and the second mode's pair
    want = np.sort_complex(np.concatenate([damped, kept]))
    got = np.sort_complex(np.linalg.eigvals(disc.phi - np.outer(disc.gam, k)))
    np.testing.assert_allclose(got, want, atol=1e-12)
    # one input: the gain with these poles is unique, the one scipy's place_poles finds
    np.testing.assert_allclose(k, place_poles(disc.phi, disc.gam[:, None], want).gain_matrix[0], rtol=1e-7,
                               atol=1e-9)
    # the mode must not be fed by a state the gain ignores
    with pytest.raises(ValueError, match="fed by"):
        damping_gains(disc.phi, disc.gam, w, 0.7, DT, states=[1, 2])


def test_four_modes_and_a_lag_nine_states():
    modes = (StageMode(1800.0, 0.05, 0.6), StageMode(4200.0, 0.02, 0.5), StageMode(7300.0, 0.08, -0.2),
             StageMode(12e3, 0.03, 0.1))
    p = load_profile("lab-plate").params
    ky, kz = p.alpha * p.k, (1 - p.alpha) * p.D * p.k
    m = ModeCompensation(p.as_array(), ky, kz, 0.5 * ky, modes, 2.3 * DT, DT, 5000.0, lag_s=2e-5)
    assert m.n == 9 and m.dominant == 1 and m.hist.shape == (10, 4)
    disc = discretize(DT, 2e-5, delay_s=2.3 * DT, modes=modes)
    got = np.linalg.eigvals(disc.phi - np.outer(disc.gam, m.k))
    w = modes[1].omega_rad_s
    for z in np.exp(np.roots([1.0, 1.4 * w, w * w]) * DT):
        assert np.min(np.abs(got - z)) < 1e-9
    assert np.all(np.abs(got) < 1.0)


def test_describe_lists_the_modes():
    c = FeedbackLinearization(TRUE, DT)
    d = c.describe()
    assert d["modes"] == [{"frequency_hz": 2400.0, "damping_ratio": 0.02, "residue": 0.75},
                          {"frequency_hz": 6500.0, "damping_ratio": 0.04, "residue": 0.25}]
    assert "mode" not in d and d["dominant_mode"] == 0 and d["lag_s"] == LAG
    a1 = LAG + 0.75 * 0.04 / (2 * math.pi * 2400) + 0.25 * 0.08 / (2 * math.pi * 6500)  # τ + Σ r·2ζ/ω
    assert d["inverse_a1_s"] == pytest.approx(a1)
    assert d["lambda_per_s"] == pytest.approx(0.5 * 2 * math.pi * 2400.0)  # ω/2 of the dominant mode
    assert c.mode == MODES[0] and c.modes == MODES
    with pytest.raises(ControllerConfigError, match="mode_damping_ratio"):
        FeedbackLinearization(TRUE, DT, mode_damping_ratio=2.5)


def test_the_model_predicts_the_plant_exactly(scan):
    # the true profile: the mismatch d is the sensor noise, to rounding (the n-state model, the lag
    # and the fractional latency exact); the dominant mode alone leaves the second mode in d
    exact = track(TRUE, scan, noise=NOISE, seed=1)
    assert np.nanmax(np.abs(exact["d"])) < 1e-8
    one = track(stage(ONE_MODE), scan, noise=NOISE, seed=1)
    assert np.sqrt(np.nanmean(one["d"] ** 2)) > 1.0


def _wrong_damping(c):
    """Damp the second mode in place of the dominant one."""
    m = c._mode
    n = m.n
    m.vecs[V_K, :n] = damping_gains(m.mats[0, :n, :n], m.vecs[0, :n], MODES[1].omega_rad_s, 0.7, DT,
                                    states=[0, 3, 4])


def _one_mode_inverse(c):
    """The inverse's a2 of the dominant mode alone (with the lag): 27 % too large."""
    w = MODES[0].omega_rad_s
    c._mode.c[M_A2] = 1.0 / w**2 + LAG * 2.0 * 0.02 / w


def _undamped(c):
    c._mode.vecs[V_K, :] = 0.0


def test_two_modes_and_a_lag_are_tracked_to_a_few_times_the_noise(scan):
    """The true profile: 1.05 nm rms, 2.8 nm max at 0.3 nm of noise (measured; 0.99 nm noise-free):
    what is left is the one-tick preview at the corners, as for one mode (1.1 nm)."""
    for seed in (0, 1):
        m = track(TRUE, scan, noise=NOISE, seed=seed)
        assert m["rms"] < 1.25 and m["max"] < 3.5, (seed, m["rms"], m["max"])
        assert m["clamped"] == 0  # the law, not the slew clamp, shaped the drive
    # the dominant mode alone (with the lag) leaves the second mode to the mismatch loop: slightly
    # worse (1.08 nm when written)
    assert track(stage(ONE_MODE), scan, noise=NOISE)["rms"] > track(TRUE, scan, noise=NOISE)["rms"]


@pytest.mark.parametrize(("profile", "tune", "worse_than_nm"), [
    (stage(ONE_MODE, lag_s=0.0), None, 1.5),  # the most the one-mode law could take before: 1.71 nm
    (stage(lag_s=0.0), None, 1.5),  # both modes, the lag left out: 1.90 nm
    (TRUE, _one_mode_inverse, 1.5),  # the exact model, the dominant mode's inverse: 1.82 nm
    (TRUE, _wrong_damping, 4.0),  # the second mode damped, not the dominant one: 8.6 nm
    (TRUE, _undamped, 2.5),  # no damping: 3.4 nm
], ids=["one-mode-no-lag", "no-lag", "one-mode-inverse", "wrong-mode-damped", "undamped"])
def test_a_wrong_model_inverse_or_damping_breaks_the_bound(scan, profile, tune, worse_than_nm):
    m = track(profile, scan, noise=NOISE, tune=tune)
    assert np.isfinite(m["rms"]) and m["rms"] > worse_than_nm, m["rms"]


def test_one_mode_with_a_lag_is_tracked(scan):
    """Refused before ("both lag_s and mode"): 2.5 kHz, ζ 0.03 behind a 30 µs lag. The true model:
    2.0 nm rms (seed 2); the mode without its lag (all the one-mode law could take): 5.1 nm."""
    one = stage((StageMode(2500.0, 0.03),), lag_s=3e-5, delay_s=2e-5)
    c = FeedbackLinearization(one, DT)
    assert c.describe()["mode"] == {"frequency_hz": 2500.0, "damping_ratio": 0.03} and c._mode.n == 3
    m = track(one, scan, true_profile=one, noise=NOISE, seed=2)
    no_lag = track(stage((StageMode(2500.0, 0.03),), lag_s=0.0, delay_s=2e-5), scan, true_profile=one, noise=NOISE,
                   seed=2)
    assert m["rms"] < 2.4 and m["max"] < 5.5 and m["clamped"] == 0, (m["rms"], m["max"])
    assert no_lag["rms"] > 2.0 * m["rms"]


@pytest.mark.parametrize(("f1", "f2"), [(1.02, 1.02), (1.02, 0.98), (0.98, 1.02), (0.98, 0.98)])
def test_stable_with_two_percent_frequency_error_on_each_mode(scan, f1, f2):
    modes = (StageMode(2400.0 * f1, 0.02, 0.75), StageMode(6500.0 * f2, 0.04, 0.25))
    m = track(stage(modes), scan, noise=NOISE, seed=3)
    assert np.all(np.isfinite(m["e"]))
    assert m["rms"] < 1.8 and m["max"] < 5.0, (m["rms"], m["max"])
    e = m["e"]
    n = e.size // 4
    # not growing: the last quarter no worse than the second
    assert np.sqrt(np.mean(e[-n:] ** 2)) < 1.5 * np.sqrt(np.mean(e[n:2 * n] ** 2))


def test_missed_ticks_advance_the_whole_model(scan):
    """A 1.85 ms stall (37 ticks) mid-ramp on the two-mode stage, noise-free: the model advanced
    over the missed ticks (all n states, the lag's included) keeps the mismatch at rounding and
    the error 3 ms later at the scan's own; told nothing of the gap, the law kicks the modes
    (measured: largest move per tick 14 / 28 nm, error left after 3 ms 2.2 / 8.2 nm)."""
    skip = range(400, 437)
    aware = track(TRUE, scan, skip=skip)
    blind = track(TRUE, scan, skip=skip, gap_aware=False)
    assert np.nanmax(np.abs(aware["d"])) < 1e-8  # the model still predicts every reading
    late_aware = np.nanmax(np.abs(aware["e"][437 + 60:]))
    late_blind = np.nanmax(np.abs(blind["e"][437 + 60:]))
    assert late_aware < 3.5 and late_aware < 0.6 * late_blind, (late_aware, late_blind)
    # the catch-up of the ~37 nm the reference ran ahead: the largest per-tick move of the stage
    jump = np.max(np.abs(np.diff(aware["true_y"][437:])))
    jump_blind = np.max(np.abs(np.diff(blind["true_y"][437:])))
    assert jump < 20.0 and jump < 0.6 * jump_blind, (jump, jump_blind)


def test_the_two_mode_kernel_allocates_nothing_in_steady_state():
    c = FeedbackLinearization(TRUE, DT)
    m = c._mode
    args = (c._p, m.c, m.s, m.mats, m.vecs, m.hist)
    x = 0.0
    t = 0.0
    for i in range(200):  # compile and warm up, a missed tick or two among them
        t += DT * (3.0 if i % 97 == 96 else 1.0)
        x += fl_mode_step(*args, 10.0 * math.sin(i / 5), 10.0 * math.sin(i / 5), 10.0 * math.sin((i + 1) / 5), x, t)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for i in range(200, 5200):
            t += DT * (3.0 if i % 97 == 96 else 1.0)
            x += fl_mode_step(*args, 10.0 * math.sin(i / 5), 10.0 * math.sin(i / 5), 10.0 * math.sin((i + 1) / 5),
                              x, t)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert math.isfinite(x)
    assert after - before < 1024  # nothing kept per tick (5000 ticks, 51 of them after missed ones)
