"""A drifting rig: the sim's parameter_step fault (docs/sim.md#a-drifting-rig). Seeded, on simulated
time only: no wall clock, no sleeps."""

import math
import tracemalloc

import numpy as np
import pytest

from piezod.driver import DriverConfigError
from piezod.model import kernels
from piezod.model.params import NormalizedParams
from piezod.model.simulate import simulate
from piezod_sim import SimDriver

DT = 1e-4  # a 10 kHz loop
START_S = 0.15
STEP = {"kind": "parameter_step", "start_s": START_S, "kappa_w_factor": 1.2, "rho_factor": 1.1,
        "kappa_x_factor": 0.95, "sigma_factor": 1.05}
QUIET = {"noise_rms_nm": 0.0, "resolution_nm": 0.0}


def started(**config) -> SimDriver:
    d = SimDriver()
    d.open(config)
    d.start()
    return d


def path_v(n=3000):
    """Two and a half cycles of ±8 V with a drifting centre: reversals inside the loop too."""
    s = np.linspace(0.0, 5.0 * np.pi, n)
    return 8.0 * np.sin(s) * (0.6 + 0.4 * np.cos(0.3 * s))


def run(d: SimDriver, volts, dt=DT):
    """Lockstep ticks: read at t_i = (i + 1) dt, then write v_i. Per tick: the reading, the true
    position, the Bouc-Wen output F after the write [nm], F and z just after the read, z after the write."""
    n = len(volts)
    y, true, f, f_read, z_read, z = (np.empty(n) for _ in range(6))
    for i, v in enumerate(volts):
        t = (i + 1) * dt
        d.read(t, dt)
        y[i], true[i], f_read[i], z_read[i] = d.position_nm, d.true_position_nm, d.hysteresis_nm, d.hysteresis_z
        d.write(t, dt, float(v))
        f[i], z[i] = d.hysteresis_nm, d.hysteresis_z
    return y, true, f, f_read, z_read, z


def moved(d: SimDriver, fault: dict) -> NormalizedParams:
    q = d.profile.params.normalized()
    return NormalizedParams(rho=q.rho * fault.get("rho_factor", 1.0), sigma=q.sigma * fault.get("sigma_factor", 1.0),
                            n=q.n, kappa_x=q.kappa_x * fault.get("kappa_x_factor", 1.0),
                            kappa_w=q.kappa_w * fault.get("kappa_w_factor", 1.0))


def first_tick_at(t_s: float) -> int:
    """The first tick i whose time (i + 1) dt is at or after t_s."""
    t = DT * np.arange(1, 100_000)
    return int(np.flatnonzero(t >= t_s)[0])


def test_before_start_the_drifting_rig_is_the_undrifted_one_exactly():
    v = path_v()
    plain = run(started(), v)  # with the default sensor noise: the same seed, the same samples
    drifting = run(started(faults=[STEP]), v)
    k = first_tick_at(START_S)
    for a, b in zip(plain, drifting, strict=True):
        np.testing.assert_array_equal(a[:k], b[:k])
    assert np.abs(plain[2][k:] - drifting[2][k:]).max() > 1.0  # and then it is another plate


def test_after_start_the_output_is_the_moved_profiles_model_with_w_continuous():
    v = path_v()
    d = started(sensor=QUIET, faults=[STEP])
    _, _, f, f_read, z_read, z = run(d, v)
    k = first_tick_at(START_S)  # the read at tick k is the first at or after start_s: the switch
    old, new = d.profile.params, moved(d, STEP).paper()
    assert d.params == new  # the A = D = 1 representative of the moved normalized set, exactly
    # continuity: the normalized state w = z/z0 is carried over; z itself is rescaled
    w_old = z[k - 1] / old.z0  # the state the last write before the switch left
    assert z_read[k] / new.z0 == pytest.approx(w_old, rel=1e-14)
    # the sim's Bouc–Wen step runs at the loop's tolerance (kernels.LOOP_RTOL; measured 4.5e-7 here)
    reference = simulate(old, np.concatenate([[0.0], v[:k]]), rtol=1e-11).z[-1] / old.z0
    assert w_old == pytest.approx(reference, rel=10 * kernels.LOOP_RTOL)
    # the output jumps by exactly the moved gains on the same (x, w): F = κx x + κw w
    q_old, q_new = old.normalized(), moved(d, STEP)
    x = v[k - 1]
    assert f[k - 1] == pytest.approx(q_old.kappa_x * x + q_old.kappa_w * w_old, abs=1e-6)
    assert f_read[k] == pytest.approx(q_new.kappa_x * x + q_new.kappa_w * w_old, abs=1e-6)
    # from the switch on: piezod.model.simulate with the moved parameters from that state
    after = simulate(new, v[k - 1:], z_init=w_old * new.z0, rtol=1e-11).y_nm
    assert f_read[k] == pytest.approx(after[0], abs=1e-6)
    # to the sim's step tolerance (kernels.LOOP_RTOL) on the output's scale: measured 2.9e-6 nm
    np.testing.assert_allclose(f[k:], after[1:], rtol=0, atol=10 * kernels.LOOP_RTOL * np.abs(after).max())
    # and the undrifted model no longer describes it
    undrifted = simulate(old, np.concatenate([[0.0], v])).y_nm[1:]
    assert np.abs(f[k:] - undrifted[k:]).max() > 1.0


def test_the_measured_noise_free_output_follows_the_moved_model():
    # a settled reading (1 kHz blocks: 1 ms against the 59 µs envelope) is the hysteresis output
    fault = {"kind": "parameter_step", "start_s": 0.0, "kappa_w_factor": 1.2}
    d = started(sensor=QUIET, faults=[fault])
    wave = path_v(1500)
    block = d.acquire(wave, 1000.0)
    q = moved(d, fault)
    model = simulate(q.paper(), wave).y_nm  # switched at t = 0: from z = 0, w = 0
    np.testing.assert_allclose(block.position_nm[1:], model[1:], rtol=0, atol=1e-4)
    assert np.abs(block.position_nm - simulate(d.profile.params, wave).y_nm).max() > 3.0


def test_injected_at_run_time_is_the_same_as_configured():
    v = path_v()
    configured = run(started(sensor=QUIET, faults=[STEP]), v)
    d = started(sensor=QUIET)
    a = run(d, v[:500])
    d.inject(STEP)  # start_s still ahead
    b = run_from(d, v[500:], 500)
    for c, x, y in zip(configured, a, b, strict=True):
        np.testing.assert_array_equal(c, np.concatenate([x, y]))


def run_from(d, volts, i0):
    n = len(volts)
    out = [np.empty(n) for _ in range(6)]
    for j, v in enumerate(volts):
        t = (i0 + j + 1) * DT
        d.read(t, DT)
        out[0][j], out[1][j], out[3][j], out[4][j] = d.position_nm, d.true_position_nm, d.hysteresis_nm, d.hysteresis_z
        d.write(t, DT, float(v))
        out[2][j], out[5][j] = d.hysteresis_nm, d.hysteresis_z
    return out


def test_a_step_injected_after_its_start_takes_effect_at_the_next_tick():
    d = started(sensor=QUIET)
    run(d, path_v(100))
    d.inject({"kind": "parameter_step", "start_s": 0.0, "kappa_w_factor": 1.2})
    assert d.params == d.profile.params  # nothing yet: the next read or write applies it
    d.read(101 * DT, DT)
    assert d.params == moved(d, {"kappa_w_factor": 1.2}).paper()


def test_a_ramp_moves_linearly_and_the_end_of_the_fault_returns_the_profile():
    fault = {**STEP, "start_s": 0.05, "ramp_s": 0.1, "duration_s": 0.2}
    d = started(sensor=QUIET, faults=[fault])
    q = d.profile.params.normalized()
    v = path_v(4000)
    seen = {}
    for i, x in enumerate(v):
        t = (i + 1) * DT
        d.read(t, DT)
        d.write(t, DT, float(x))
        seen[i + 1] = d.params.normalized()
    for ticks, s in ((500, 0.0), (1000, 0.5), (1500, 1.0), (2000, 1.0), (3000, 0.5)):
        got = seen[ticks]
        for name, factor in (("rho", STEP["rho_factor"]), ("sigma", STEP["sigma_factor"]),
                             ("kappa_x", STEP["kappa_x_factor"]), ("kappa_w", STEP["kappa_w_factor"])):
            assert getattr(got, name) == pytest.approx(getattr(q, name) * (1 + (factor - 1) * s), rel=1e-9), (ticks,
                                                                                                               name)
    assert d.params == d.profile.params  # 0.35 s: back to the profile's own array
    np.testing.assert_array_equal(d._p, d.profile.params.as_array())


def test_clear_faults_returns_the_profile_with_w_continuous():
    d = started(sensor=QUIET, faults=[{**STEP, "start_s": 0.0}])
    run(d, path_v(300))
    new = d.params
    w = d.hysteresis_z / new.z0
    d.clear_faults()
    assert d.params == d.profile.params
    assert d.hysteresis_z / d.profile.params.z0 == pytest.approx(w, rel=1e-12)


def test_the_loop_path_allocates_nothing_in_steady_state_after_the_switch():
    d = started(faults=[{**STEP, "start_s": 0.01}])
    v = path_v(6000)
    for i in range(1000):  # through the switch, compiled and warm
        t = (i + 1) * DT
        d.read(t, DT)
        d.write(t, DT, float(v[i]))
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for i in range(1000, 6000):
            t = (i + 1) * DT
            d.read(t, DT)
            d.write(t, DT, float(v[i]))
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 1024  # nothing kept per tick (5000 ticks)


@pytest.mark.parametrize(("fault", "field"), [
    ({"kappa_w_factor": 0.0}, "faults.0.kappa_w_factor"),
    ({"kappa_x_factor": -1.0}, "faults.0.kappa_x_factor"),
    ({"rho_factor": math.inf}, "faults.0.rho_factor"),
    ({"sigma_factor": "warm"}, "faults.0.sigma_factor"),
    ({"ramp_s": -0.1}, "faults.0.ramp_s"),
    ({"kappa_w": 1.2}, "faults.0.kappa_w"),  # a typo is no silent no-op
])
def test_bad_parameter_step_config_names_the_field(fault, field):
    with pytest.raises(DriverConfigError, match=field.replace(".", r"\.")):
        SimDriver().open({"faults": [{"kind": "parameter_step", "start_s": 0.0, **fault}]})


def test_bad_injected_parameter_step_names_the_field():
    d = started()
    with pytest.raises(DriverConfigError, match=r"fault\.rho_factor"):
        d.inject({"kind": "parameter_step", "start_s": 0.0, "rho_factor": -2.0})
    assert d.params == d.profile.params
