"""The baselines: Ziegler–Nichols tuning, the PI loop, and open loop's hysteresis error."""

import numpy as np
import pytest

from piezod.control import ControllerConfigError, OpenLoop, ZieglerNicholsPI, make_controller
from piezod.control.baselines import linear_gain, ziegler_nichols
from piezod.control.trajectory import PAPER, Staircase
from piezod.model.profile import load_profile
from piezod.runtime.lockstep import run_lockstep

DT = 1e-4


def test_zn_without_dynamics_is_the_nyquist_case():
    # plant y_{k+1} = G x_k under P control: the pole −G·K reaches −1 at K = 1/G, period 2T
    t = ziegler_nichols(15.0, DT)
    assert t.ku_v_per_nm == pytest.approx(1 / 15.0, rel=1e-6)
    assert t.tu_s == pytest.approx(2 * DT, rel=1e-3)
    assert t.kp_v_per_nm == pytest.approx(0.45 / 15.0, rel=1e-6)
    assert t.ti_s == pytest.approx(2 * DT / 1.2, rel=1e-3)


def test_zn_with_a_pure_delay_of_two_ticks():
    # y_{k+2} = G x_k: the loop z² + GK = 0 is marginal at GK = 1 with poles ±j: period 4T
    t = ziegler_nichols(10.0, DT, delay_s=1.5 * DT)
    assert t.ku_v_per_nm == pytest.approx(0.1, rel=1e-3)
    assert t.tu_s == pytest.approx(4 * DT, rel=1e-3)


def test_lab_plate_linear_gain_is_the_major_loop_chord():
    g, v0, y0 = linear_gain(load_profile("lab-plate"))
    assert g == pytest.approx(2 * 151.8138 / 20.0, rel=1e-5)
    assert (v0, y0) == (-10.0, pytest.approx(-151.8138, rel=1e-5))


@pytest.fixture
def lab():
    return load_profile("lab-plate")


def test_pi_settles_on_a_staircase(make_rig, lab):
    d = make_rig(twin="lab-plate")
    traj = Staircase(levels_nm=(0.0, 20.0, -5.0), step_s=0.02, duration_s=0.06)
    # the sim has no noise: its reading holds exactly still at 0 nm through the first level's 200
    # ticks, which the daemon's stale-sensor check (stale_ticks) takes for a frozen sensor: off here
    run = run_lockstep(d, ZieglerNicholsPI(lab, DT), traj, lab, 1e4, safety={"max_error_nm": None, "stale_ticks": None})
    # [1:]: the engine's idle tick before the run (the loop takes a run after a tick) read the plate too
    y = np.asarray(d.true_log)[1:]
    for level, end in ((20.0, 399), (-5.0, 599)):
        assert y[end] == pytest.approx(level, abs=0.05)  # the integral action removes the offset
    assert np.all(np.isfinite(run["voltage_v"]))


def test_open_loop_shows_the_hysteresis_error(make_rig, lab):
    # seed §2.1: 10–15 % of the trajectory without compensation
    d = make_rig(twin="lab-plate")
    traj = PAPER["trapezoid"]
    run = run_lockstep(d, OpenLoop(lab, DT), traj, lab, 1e4)
    # [1:]: the engine's idle tick before the run (the loop takes a run after a tick) read the plate too
    e = np.asarray(d.true_log)[1:] - traj.position_nm(run["measured_at_s"])
    steady = run["t_s"] >= 0.02
    pct = 100 * np.max(np.abs(e[steady])) / 100.0
    assert 10.0 <= pct <= 15.0


def test_unknown_controller_lists_the_known(lab):
    with pytest.raises(ControllerConfigError, match="known: fl, pi, open"):
        make_controller("pid", lab, DT)
