"""The sim's stage option (docs/sim.md#a-stage-with-a-mechanical-mode): a DC-driven stage whose
Bouc–Wen output F [nm], held between writes, drives one mechanical mode of unit static gain.

Every check is on simulated time with noise 0 and resolution 0: exact against analytic or
independent references, no wall clock.
"""

import math

import numpy as np
import pytest
from scipy.signal import cont2discrete

from piezod.driver import DriverConfigError, UnsupportedError
from piezod.identify.collect import collect, measure_lag
from piezod.model import kernels, simulate
from piezod.model.profile import load_profile
from piezod_sim import SimDriver

FS = 100_000.0  # the sensor rate (the default)


def stage(f_n=800.0, zeta=0.15, latency=3, **config) -> SimDriver:
    d = SimDriver()
    d.open({"stage": {"frequency_hz": f_n, "damping_ratio": zeta},
            "sensor": {"noise_rms_nm": 0.0, "resolution_nm": 0.0, "latency_samples": latency, "rate_hz": FS},
            **config})
    d.start()
    return d


def force(profile: str, path_v) -> np.ndarray:
    """F = y_bw along the drive path from power-up (0 V, the profile's z_init)."""
    prof = load_profile(profile)  # to 1e-11: a reference for the sim's own step (kernels.LOOP_RTOL)
    return simulate(prof.params, np.concatenate([[0.0], path_v]), z_init=prof.z_init, rtol=1e-11).y_nm[1:]


@pytest.mark.parametrize("every", [1, 4])  # acquire at the sensor rate, and at a quarter of it
def test_a_step_gives_the_underdamped_second_order_step_response_delayed_by_the_latency(every):
    f_n, zeta, latency = 800.0, 0.15, 3
    d = stage(f_n, zeta, latency, profile="lab-plate", safe_voltage_v=2.0)
    rate = FS / every
    m, n = 10, 800  # 10 samples at the safe 2 V (the stage is at rest there), then 6 V
    wave = np.r_[np.full(m, 2.0), np.full(n, 6.0)]
    block = d.acquire(wave, rate)
    f0, f1 = force("lab-plate", [2.0, 6.0])
    t_step = m / rate  # sample m holds 6 V over (t_m − 1/rate, t_m], t_m = (m + 1)/rate
    tau = block.t_s - latency / FS - t_step  # reading i: the displacement at t_i − latency
    w = 2 * math.pi * f_n
    wd = w * math.sqrt(1 - zeta**2)
    tp = np.maximum(tau, 0.0)
    expected = f0 + (f1 - f0) * (1 - np.exp(-zeta * w * tp) * (np.cos(wd * tp) + zeta / math.sqrt(1 - zeta**2)
                                                               * np.sin(wd * tp)))
    expected[tau <= 0] = f0
    assert np.max(expected) > f1 * 1.2  # the overshoot is in the record (exp(−πζ/√(1−ζ²)) = 62 %)
    np.testing.assert_allclose(block.position_nm, expected, rtol=0, atol=1e-9 * abs(f1 - f0))


@pytest.mark.parametrize(("profile", "rel", "f_n", "zeta", "every"), [
    ("lab-plate", 1e-9, 2_000.0, 0.3, 1),
    ("lab-plate", 1e-9, 2_000.0, 0.3, 5),
    ("sim-twin", 1e-6, 2_000.0, 0.3, 1),  # kernels.LOOP_RTOL's scale (measured 4.4e-7 of the range)
    ("sim-twin", 1e-6, 2_000.0, 0.3, 5),
    ("lab-plate", 1e-9, FS / 4, 0.999, 1),  # the fastest mode allowed, nearly critically damped
    ("lab-plate", 1e-9, 50.0, 0.001, 20),  # slow and barely damped: 6 periods
])
def test_acquire_matches_bouc_wen_then_the_zoh_discretized_mode(profile, rel, f_n, zeta, every):
    """n = 1 (lab-plate): the Bouc–Wen step is exact; n = 1.1 (sim-twin): the driver's step carries
    the loop's tolerance (kernels.LOOP_RTOL = 1e-6 a sub-step), the reference simulate()'s at 1e-11."""
    latency, safe = 2, -1.0
    d = stage(f_n, zeta, latency, profile=profile, safe_voltage_v=safe)
    rng = np.random.default_rng(42)
    v = rng.uniform(-10.0, 10.0, 600)
    block = d.acquire(v, FS / every)
    f = force(profile, np.r_[safe, v])
    f_safe, f_v = f[0], f[1:]
    # the independent reference: the mode on the sensor grid, F held over each acquire sample
    w = 2 * math.pi * f_n
    a = np.array([[0.0, 1.0], [-w * w, -2 * zeta * w]])
    b = np.array([[0.0], [w * w]])
    ad, bd, *_ = cont2discrete((a, b, np.eye(2), np.zeros((2, 1))), 1 / FS, method="zoh")
    k_total = v.size * every
    y = np.empty(k_total + 1)
    x = np.array([f_safe, 0.0])  # at rest at the safe voltage's static displacement
    y[0] = x[0]
    for k in range(k_total):  # sensor step k → k + 1 lies in acquire sample k // every
        x = ad @ x + bd[:, 0] * f_v[k // every]
        y[k + 1] = x[0]
    # reading i: the sensor sample latency samples before t_i = (i + 1)·every sensor samples;
    # before t = 0 the stage was at rest
    idx = (np.arange(1, v.size + 1) * every) - latency
    expected = np.where(idx >= 0, y[np.maximum(idx, 0)], f_safe)
    scale = np.max(np.abs(expected))
    assert scale > 20.0
    np.testing.assert_allclose(block.position_nm, expected, rtol=0, atol=rel * scale)


def test_read_reports_when_the_reading_was_taken():
    d = stage(latency=3)
    d.acquire(np.zeros(7), FS)
    assert d.measured_at_s == pytest.approx(7 / FS - 3 / FS, abs=1e-12)
    assert d.capabilities.sensor_delay_s == pytest.approx(3 / FS)


GOOD = {"frequency_hz": 1_000.0, "damping_ratio": 0.1}


@pytest.mark.parametrize(("config", "match"), [
    ({"stage": {**GOOD, "damping_ratio": 0.0}}, r"stage\.damping_ratio: .*underdamped"),
    ({"stage": {**GOOD, "damping_ratio": 1.0}}, r"stage\.damping_ratio: .*underdamped"),
    ({"stage": {**GOOD, "damping_ratio": 2.0}}, r"stage\.damping_ratio: .*0 < damping_ratio < 1"),
    ({"stage": {**GOOD, "damping_ratio": math.nan}}, r"stage\.damping_ratio"),
    ({"stage": {"frequency_hz": 1_000.0}}, r"stage\.damping_ratio"),
    ({"stage": {**GOOD, "frequency_hz": 0.0}}, r"stage\.frequency_hz"),
    ({"stage": {**GOOD, "frequency_hz": 30_000.0}}, r"stage\.frequency_hz = 30000 must be <= sensor\.rate_hz / 4"),
    ({"stage": {**GOOD, "frequency_hz": 3_000.0}, "sensor": {"rate_hz": 10_000.0}}, r"stage\.frequency_hz"),
    ({"stage": {**GOOD, "q": 3}}, r"stage\.q"),
    ({"stage": GOOD, "fidelity": "carrier"}, r"fidelity: must be envelope with stage"),
    ({"stage": GOOD, "excitation_hz": 100_000.0}, r"excitation_hz: must be left at the default with stage"),
    ({"stage": GOOD, "modes": [{"frequency_hz": 1_000.0, "q": 5.0, "gain": 1.0}]},
     r"modes: must be left at the default with stage"),
])
def test_bad_stage_config_names_the_field_and_the_constraint(config, match):
    with pytest.raises(DriverConfigError, match=r"^sim driver config: .*" + match):
        SimDriver().open(config)


def test_the_highest_allowed_mode_and_explicit_defaults_are_accepted():
    d = SimDriver()
    d.open({"stage": {"frequency_hz": FS / 4, "damping_ratio": 0.999}, "fidelity": "envelope",
            "excitation_hz": 215_000.0})
    assert d.config.stage.frequency_hz == FS / 4
    d.close()


def test_a_stage_has_no_excitation_and_refuses_a_sweep():
    d = stage()
    assert d.excitation_hz is None
    assert d.capabilities.sweep is False and d.capabilities.acquire is True
    with pytest.raises(UnsupportedError, match="stage"):
        d.sweep([100.0, 200.0], 5.0)
    with pytest.raises(UnsupportedError, match="stage"):
        d.set_excitation(1_000.0)
    assert measure_lag(d, 5.0) == {}
    plate = SimDriver()
    plate.open({})
    assert plate.excitation_hz == 215_000.0 and plate.capabilities.sweep is True
    plate.close()


def test_collect_runs_on_a_stage_without_a_lag_sweep():
    d = SimDriver()
    d.open({"stage": {"frequency_hz": 200.0, "damping_ratio": 0.4}})
    c = collect(d, points=60, cycles=1, rate_hz=1_000.0)
    assert "lag_s" not in c.settings and c.settings["delay_s"] == pytest.approx(2 / FS)
    assert np.all(np.isfinite(c.displacement_nm)) and np.ptp(c.displacement_nm) > 100.0
    d.close()


def test_stop_returns_the_stage_to_the_safe_voltage_through_its_mode():
    d = stage(f_n=1_000.0, zeta=0.5, latency=0)
    d.acquire(np.full(500, 8.0), FS)
    d.stop()
    assert d.voltage_v == 0.0
    d.start()
    before = d.acquire(np.zeros(1), FS).position_nm[0]
    settled = d.acquire(np.zeros(2_000), FS).position_nm[-1]  # 20 ms: 63 time constants 1/(ζω)
    f_back = force("sim-twin", [8.0, 0.0])[-1]
    assert abs(before - f_back) > 10.0  # the mode moves, it does not jump
    assert settled == pytest.approx(f_back, abs=10 * kernels.LOOP_RTOL * abs(f_back))  # the sim's step tolerance
