"""The FL controller on the loop core against the simulated rig: the discrete-time law
e_{k+1} = (1 − λT) e_k (docs/science.md#the-control-law-and-its-misprint), no overshoot for λT ≤ 1, and the noise floor
σ·sqrt(λT/(2 − λT)) with the exact model."""

import dataclasses
import math

import numpy as np
import pytest

from piezod.control import ControllerConfigError, FeedbackLinearization
from piezod.control.fl import noise_floor_nm
from piezod.control.trajectory import PAPER, Staircase
from piezod.model import kernels, simulate
from piezod.runtime.lockstep import run_lockstep

RATE = 10_000.0
DT = 1.0 / RATE


def fl(profile, lam_dt, **kw):
    return FeedbackLinearization(profile, DT, lambda_per_s=lam_dt / DT, **kw)


@pytest.mark.parametrize("lam_dt", [0.2, 0.5, 1.0])
def test_discrete_error_decays_as_one_minus_lambda_t_to_the_k(make_rig, make_exact_profile, lam_dt):
    # a static plate (seed's model, no modal lag), no noise: from y = 0 to a 20 nm plateau
    d = make_rig(static=True, latency=0)
    prof = make_exact_profile(static=True, latency=0)
    traj = Staircase(levels_nm=(20.0,), step_s=0.01, duration_s=0.002)
    run = run_lockstep(d, fl(prof, lam_dt), traj, prof, RATE)
    # [1:]: the engine's idle tick before the run (the loop takes a run after a tick) read the plate too
    e = np.asarray(d.true_log)[1:] - 20.0
    k = np.arange(6)
    # e_0 = −20 nm (the plate starts at 0); e_k = (1 − λT)^k e_0, up to the 0.9 µs envelope of
    # the "static" mode (0.9 % of a tick)
    np.testing.assert_allclose(e[:6], -20.0 * (1 - lam_dt) ** k, atol=0.01 * 20)
    assert run["clamped"][:6].sum() == 0  # the law, not the safety clamp, shaped this


@pytest.mark.parametrize("lam_dt", [0.25, 0.5, 0.75, 1.0])
@pytest.mark.parametrize("base_only", [True, False])
def test_no_overshoot_on_trajectory_1(make_rig, make_exact_profile, lam_dt, base_only):
    # seed Fig. 10: the 0–10 nm square "without overshoot"; exact Bouc–Wen model, no noise.
    # Tolerance 0.05 nm (0.5 % of the step, 1/7 of the sensor noise): the controller models the
    # plate's dynamics as one real lag τ = Q/(π f0); a mode's true envelope is complex (it turns
    # by ~1/(8Q²)) and the 88 / 372 kHz modes are left out: together ≤ 0.02 nm of ringing.
    tolerance_nm = 0.05
    d = make_rig(base_only=base_only)
    prof = make_exact_profile()
    run = run_lockstep(d, fl(prof, lam_dt), PAPER["square"], prof, RATE)
    # [1:]: the engine's idle tick before the run (the loop takes a run after a tick) read the plate too
    y = np.asarray(d.true_log)[1:]
    ym = PAPER["square"].position_nm(run["measured_at_s"])
    high = ym == 10.0
    assert np.max(y[high]) <= 10.0 + tolerance_nm
    assert np.min(y[~high]) >= -tolerance_nm


@pytest.mark.parametrize("name", ["square", "trapezoid"])
@pytest.mark.parametrize("lam_dt", [0.3, 0.5, 1.0])
def test_error_after_the_transient_is_at_the_noise_floor(make_rig, make_exact_profile, name, lam_dt):
    sigma = 1.0 / 3.0  # the MSN-400 emulator's default
    d = make_rig(noise=sigma, seed=11)
    prof = make_exact_profile()
    traj = dataclasses.replace(PAPER[name], duration_s=0.2)
    run = run_lockstep(d, fl(prof, lam_dt), traj, prof, RATE)
    # [1:]: the engine's idle tick before the run (the loop takes a run after a tick) read the plate too
    true_err = np.asarray(d.true_log)[1:] - traj.position_nm(run["measured_at_s"])
    after = run["t_s"] >= 0.02  # the first period holds the initial transient
    floor = noise_floor_nm(sigma, lam_dt)  # sigma sqrt(lambda T / (2 - lambda T))
    rms = np.sqrt(np.mean(true_err[after] ** 2))
    assert rms <= 1.5 * floor
    assert rms >= 0.5 * floor  # the noise does reach the plate: the floor is real, not luck


def test_the_noise_floor_formula():
    # e_{k+1} = (1 - lT) e_k - lT n_k: variance lT^2 s^2 / (1 - (1 - lT)^2) = s^2 lT / (2 - lT)
    assert noise_floor_nm(1.0 / 3.0, 0.5) == pytest.approx(1.0 / 3.0 / math.sqrt(3.0))  # 0.19 nm (README)
    assert noise_floor_nm(0.5, 1.0) == pytest.approx(0.5)  # deadbeat: the sensor noise itself
    for lam_dt in (0.0, 2.0):
        with pytest.raises(ControllerConfigError, match="0 < lambda\\*dt < 2"):
            noise_floor_nm(0.5, lam_dt)


def test_lambda_dt_limit_is_enforced(make_exact_profile):
    prof = make_exact_profile()
    with pytest.raises(ControllerConfigError, match="lambda\\*dt = 1.5 > 1"):
        fl(prof, 1.5)
    c = fl(prof, 1.5, allow_lambda_dt_above_1=True)
    assert "overshoots" in c.describe()["warning"]
    with pytest.raises(ControllerConfigError, match=">= 2"):
        fl(prof, 2.0, allow_lambda_dt_above_1=True)


def test_observer_follows_the_applied_voltage(make_rig, make_exact_profile):
    d = make_rig(static=True, latency=0)
    prof = make_exact_profile(static=True, latency=0)
    c = fl(prof, 0.5)
    run = run_lockstep(d, c, PAPER["trapezoid"], prof, RATE)
    # the observer's z at tick k has seen the voltages applied up to tick k − 1: it equals the
    # model driven by exactly those (the twin ran the same model on the same voltages), to the
    # loop's step tolerance (kernels.LOOP_RTOL: local error ≤ rtol · z_char a sub-step; measured
    # 2.4e-5 here against a 1e-11 reference, with voltage steps up to 2 V)
    applied = np.concatenate([[0.0], run["voltage_v"][:-1]])
    z_char = kernels.z_scale(prof.params.as_array(), 0.0)
    np.testing.assert_allclose(run["z"], simulate(prof.params, applied, rtol=1e-11).z,
                               atol=10 * kernels.LOOP_RTOL * z_char)
