"""The simulated rig (drivers/piezod_sim): physics, the MSN-400 emulator, faults, determinism."""

import math

import numpy as np
import pytest

from piezod.driver import DriverConfigError, Reason, Status
from piezod.identify.modes import find_modes
from piezod.model import simulate, twin
from piezod.model.profile import load_profile
from piezod_sim import SimDriver
from piezod_sim.config import DEFAULT_MODES

DT = 1e-4  # a 10 kHz loop
SIGMA = 1.0 / 3.0  # the emulator's default noise: 1 nm accuracy as 3 sigma


def started(**config) -> SimDriver:
    d = SimDriver()
    d.open(config)
    d.start()
    return d


def run(d: SimDriver, volts, dt=DT, t0=0.0):
    """Lockstep ticks: read at t_i, then write v_i. Returns readings, true values, results."""
    y = np.empty(len(volts))
    true = np.empty(len(volts))
    res = []
    for i, v in enumerate(volts):
        t = t0 + (i + 1) * dt
        res.append(d.read(t, dt))
        y[i], true[i] = d.position_nm, d.true_position_nm
        d.write(t, dt, float(v))
    return y, true, res


def triangle(n_half):
    return np.concatenate([np.linspace(0.0, 10.0, n_half), np.linspace(10.0, 0.0, n_half)])


def test_slow_triangle_reproduces_the_twin_profiles_loop_within_the_noise():
    d = started()
    v = triangle(2000)  # 0 → 10 → 0 V in 0.4 s: slow against the 59 µs envelope time constant
    y, _, _ = run(d, v)
    # reading i sees the voltage written at tick i − 1 (the sensor's 20 µs latency is < 1 tick)
    model = simulate(d.profile.params, np.concatenate([[0.0], v[:-1]])).y_nm
    resid = y[10:] - model[10:]
    assert np.sqrt(np.mean(resid**2)) < 1.3 * SIGMA
    assert abs(np.mean(resid)) < 0.1
    # the controller's profile is not the truth: against lab-plate the residual is far larger
    other = simulate(load_profile("lab-plate").params, np.concatenate([[0.0], v[:-1]])).y_nm
    assert np.sqrt(np.mean((y[10:] - other[10:]) ** 2)) > 3 * SIGMA


def test_a_voltage_step_reaches_the_displacement_through_the_envelope_time_constant():
    d = started(sensor={"noise_rms_nm": 0.0, "latency_samples": 0, "rate_hz": 1e6})
    d.write(0.0, DT, 5.0)
    tau = 40.0 / (math.pi * 215e3)  # Q / (π f0) of the base mode, 59.2 µs
    d.read(1e-6, 1e-6)
    early = d.true_position_nm
    d.read(tau, tau)
    at_tau = d.true_position_nm
    d.read(30 * tau, tau)
    final = d.true_position_nm
    assert final > 50.0
    assert abs(early) < 0.05 * final
    assert at_tau / final == pytest.approx(1 - math.exp(-1), abs=0.04)


def test_off_resonance_the_displacement_falls_as_the_response_says():
    def steady(excitation_hz):
        d = started(excitation_hz=excitation_hz, sensor={"noise_rms_nm": 0.0})
        d.write(0.0, DT, 5.0)
        d.read(0.01, 0.01)
        return d.true_position_nm

    def H(f):  # the documented modal response, written out independently of plate.response
        w = 2 * np.pi * f
        return sum(m.gain * (2 * np.pi * m.frequency_hz) ** 2
                   / ((2 * np.pi * m.frequency_hz) ** 2 - w**2 + 1j * w * 2 * np.pi * m.frequency_hz / m.q)
                   for m in DEFAULT_MODES)

    at_base = steady(215e3)
    for f in (200e3, 230e3, 300e3):
        assert steady(f) / at_base == pytest.approx(abs(H(f)) / abs(H(215e3)), rel=1e-6)
    assert steady(300e3) < 0.1 * at_base


def test_sweep_finds_the_base_mode_and_the_others():
    d = started()
    s = d.sweep(np.linspace(1e3, 500e3, 500), 5.0)
    modes = find_modes(s.frequency_hz, s.magnitude_nm)
    assert modes.base.frequency_hz == pytest.approx(215e3, rel=0.01)
    found = sorted(m.frequency_hz for m in modes.modes)
    assert len(found) == 3
    assert found[0] == pytest.approx(88e3, rel=0.01) and found[2] == pytest.approx(372e3, rel=0.01)
    assert d.excitation_hz == 215e3 and d.voltage_v == 0.0  # restored


def test_envelope_and_carrier_agree_within_the_noise():
    v = triangle(150)
    y_env, t_env, _ = run(started(fidelity="envelope"), v)
    y_car, t_car, _ = run(started(fidelity="carrier"), v)
    assert np.ptp(t_env) > 100.0
    assert np.sqrt(np.mean((t_env - t_car) ** 2)) < 0.1 * SIGMA
    assert np.max(np.abs(y_env - y_car)) < SIGMA


def test_same_seed_same_samples_other_seed_other_samples():
    v = triangle(100)
    a, _, _ = run(started(sensor={"seed": 7}), v)
    b, _, _ = run(started(sensor={"seed": 7}), v)
    c, _, _ = run(started(sensor={"seed": 8}), v)
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)


def test_msn400_noise_resolution_and_latency():
    d = started(sensor={"noise_rms_nm": 1.0, "resolution_nm": 0.5, "latency_samples": 3, "rate_hz": 50e3})
    d.write(0.0, DT, 3.0)
    y, true, _ = run(d, np.full(4000, 3.0))
    assert np.std(y[100:] - true[100:]) == pytest.approx(1.0, rel=0.1)
    np.testing.assert_allclose(np.round(y / 0.5) * 0.5, y, atol=1e-9)
    # the last read was at t = 4000 DT; the sample it returns is 3 samples of 20 µs older
    assert d.measured_at_s == pytest.approx(4000 * DT - 3 / 50e3)


def test_noise_buffer_refills_without_breaking_the_stream():
    # 1 MHz sensor × 0.5 s = 500 000 samples: the 2 048-sample noise block refills many times
    d = started(sensor={"rate_hz": 1e6, "noise_rms_nm": 1.0, "resolution_nm": 0.0})
    d.write(0.0, DT, 2.0)
    y, true, _ = run(d, np.full(5000, 2.0))
    assert np.std(y - true) == pytest.approx(1.0, rel=0.1)


@pytest.mark.parametrize("fidelity", ["envelope", "carrier"])
def test_faults_appear_in_read_as_specified(fidelity):
    faults = [
        {"kind": "dropout", "start_s": 0.010, "duration_s": 0.002},
        {"kind": "stuck", "start_s": 0.020, "duration_s": 0.003},
        {"kind": "saturation", "start_s": 0.030, "duration_s": 0.002, "level_nm": 20.0},
        {"kind": "latency_spike", "start_s": 0.040, "duration_s": 0.002, "extra_samples": 30},
    ]
    d = started(fidelity=fidelity, faults=faults)
    v = np.linspace(0.0, 8.0, 500)  # rising: every fresh sample differs from the last
    y, _, res = run(d, v)
    t = DT * np.arange(1, 501)

    def during(a, b):
        return (t >= a - 1e-12) & (t < b - 1e-12)

    drop = during(0.010, 0.012)
    for i in np.flatnonzero(drop):
        assert res[i].status is Status.ERROR and res[i].reason is Reason.SENSOR_DROPOUT
    assert np.all(np.isnan(y[drop])) and not np.any(np.isnan(y[~drop]))
    stuck = during(0.020, 0.023)
    assert np.all(y[stuck] == y[np.flatnonzero(stuck)[0] - 1])
    assert all(res[i].ok for i in np.flatnonzero(stuck))
    sat = during(0.030, 0.032)
    assert np.all(y[sat] == 20.0)
    assert all(res[i].reason is Reason.SENSOR_SATURATED for i in np.flatnonzero(sat))
    fine = ~(drop | sat)
    assert all(res[i].ok for i in np.flatnonzero(fine))


def test_latency_spike_makes_readings_older():
    spike = {"kind": "latency_spike", "start_s": 0.005, "duration_s": 0.001, "extra_samples": 30}
    d = started(faults=[spike])
    d.read(0.0049, DT)
    assert d.measured_at_s == pytest.approx(0.0049 - 2e-5, abs=1e-5)
    d.read(0.0055, DT)
    assert d.measured_at_s == pytest.approx(0.0055 - 32e-5, abs=1e-5)


def test_plant_drift():
    d = started(sensor={"noise_rms_nm": 0.0},
                faults=[{"kind": "drift", "start_s": 0.0, "offset_nm_per_s": 100.0, "gain_per_s": 0.5}])
    d.write(0.0, DT, 5.0)
    d.read(0.01, DT)
    early = d.true_position_nm
    d.read(0.2, DT)
    late = d.true_position_nm
    f_bw = simulate(d.profile.params, [0.0, 5.0]).y_nm[-1]
    assert early == pytest.approx(f_bw * (1 + 0.5 * 0.01) + 100.0 * 0.01, rel=1e-3)
    assert late == pytest.approx(f_bw * (1 + 0.5 * 0.2) + 100.0 * 0.2, rel=1e-3)


def test_acquire_returns_a_calibration_block():
    d = started()
    wave = 5.0 * (1 - np.cos(np.linspace(0, 2 * np.pi, 400)))
    block = d.acquire(wave, 10_000.0)
    assert block.t_s.shape == block.voltage_v.shape == block.position_nm.shape == (400,)
    np.testing.assert_allclose(np.diff(block.t_s), 1e-4)
    model = simulate(d.profile.params, wave).y_nm
    assert np.sqrt(np.mean((block.position_nm[5:] - model[5:]) ** 2)) < 2 * SIGMA
    with pytest.raises(DriverConfigError, match=r"waveform_v\[1\]"):
        d.acquire([0.0, 11.0], 10_000.0)


def test_stop_drives_the_safe_output():
    d = started(safe_voltage_v=0.0)
    d.write(0.0, DT, 7.0)
    d.stop()
    assert d.voltage_v == 0.0
    assert d.write(DT, DT, 1.0).reason is Reason.NOT_STARTED and d.voltage_v == 0.0


@pytest.mark.parametrize(("config", "field"), [
    ({"sensor": {"rate_hz": -1}}, "sensor.rate_hz"),
    ({"fidelity": "exact"}, "fidelity"),
    ({"modes": []}, "modes"),
    ({"excitation_hz": math.nan}, "excitation_hz"),
    ({"faults": [{"kind": "gremlin", "start_s": 0}]}, "faults.0.kind"),
    ({"profile": "no-such-profile"}, "profile"),
    ({"safe_voltage_v": 20.0}, "safe_voltage_v"),
])
def test_bad_config_names_the_field(config, field):
    with pytest.raises(DriverConfigError, match=field.replace(".", r"\.")):
        SimDriver().open(config)


def test_the_plant_steps_the_same_after_an_hour_as_in_its_first_second():
    """The envelope plant's sample steps do not depend on how long the sim has run: from the same
    state, under the same drive, its noise-free samples at 3 600 s of plant time are those at
    0.01 s, bit for bit. Before, past ~100 s the rounding of the sample times (ulp(300 s) is
    6e-14 s, the one-period test's tolerance 1e-14 s) sent every sample to the exact step's six
    complex exponentials: other samples, and a loop tick 2.6x its cost after five minutes."""
    d = started(sensor={"noise_rms_nm": 0.0, "resolution_nm": 0.0})
    run(d, np.full(100, 2.0))  # some state: the plate moving after a 2 V step
    ta = d.twin_arrays()
    assert ta is not None
    h = 1.0 / ta.ps[twin.FS]
    assert ta.ps[twin.T_PLANT] == (ta.ps[twin.NEXT_K] - 1.0) * h - ta.ps[twin.PHASE_S]  # on a sample's time
    out = []
    for shift_samples in (0.0, 3600.0 * ta.ps[twin.FS]):
        ps, C, ring, nz, ns, p = (x.copy() for x in (ta.ps, ta.C, ta.ring, ta.noise, ta.nstate, ta.p))
        ps[twin.NEXT_K] += shift_samples
        ps[twin.T_PLANT] = (ps[twin.NEXT_K] - 1.0) * h - ps[twin.PHASE_S]
        t0 = ps[twin.T_PLANT]
        true = np.empty(3000)
        for i in range(true.size):  # 0.3 s of a 50 Hz sine of ±3 V about 2 V
            t = t0 + (i + 1) * DT
            assert twin.sim_read(C, ps, ring, nz, ns, t) == 0
            true[i] = ps[twin.READ_TRUE]
            twin.sim_write(C, ps, ring, nz, ns, p, t, 2.0 + 3.0 * math.sin(2 * math.pi * 50.0 * (i + 1) * DT))
        out.append(true)
    assert np.ptp(out[0]) > 10.0
    np.testing.assert_array_equal(out[1], out[0])
