"""The sim's stage with several mechanical modes, a first-order lag and a fractional sensor latency
(docs/sim.md#a-stage-with-a-mechanical-mode): the hysteresis output F [nm], held between writes,
through

    G(s) = e^{−sL}/(1 + sτ) · Σ r_i ω_i²/(s² + 2ζ_iω_i s + ω_i²),   Σ r_i = 1.

Noise 0 and resolution 0 unless said: the readings are checked against piezod.model.dynamic.predict
(the model the identification fits) and against a step response built here from the state space,
to ~1e-9 relative; the one-mode shorthand and whole-sample latencies against today's sim bit for bit.
"""

import gc
import math
import tracemalloc

import numpy as np
import pytest
from scipy.linalg import expm

from piezod.driver import DriverConfigError
from piezod.model.dynamic import StageMode, predict
from piezod.model.profile import load_profile
from piezod.model.simulate import simulate
from piezod_sim import SimDriver

FS = 100_000.0  # the sensor rate (the default)
LAB = load_profile("lab-plate")  # n = 1: its Bouc–Wen step is exact, so F is simulate()'s to the last bits
EXACT = {"noise_rms_nm": 0.0, "resolution_nm": 0.0}

TWO = [{"frequency_hz": 1_800.0, "damping_ratio": 0.04, "residue": 0.8},
       {"frequency_hz": 6_200.0, "damping_ratio": 0.02, "residue": 0.2}]
THREE = [{"frequency_hz": 1_200.0, "damping_ratio": 0.05, "residue": 0.7},
         {"frequency_hz": 4_700.0, "damping_ratio": 0.03, "residue": 0.2},
         {"frequency_hz": 11_000.0, "damping_ratio": 0.01, "residue": 0.1}]
CANCELLING = [{"frequency_hz": 2_000.0, "damping_ratio": 0.06, "residue": 1.15},  # a negative residue: a zero
              {"frequency_hz": 3_100.0, "damping_ratio": 0.04, "residue": -0.15}]
FOUR = [{"frequency_hz": 900.0, "damping_ratio": 0.08, "residue": 0.55},
        {"frequency_hz": 2_600.0, "damping_ratio": 0.03, "residue": 0.25},
        {"frequency_hz": 7_300.0, "damping_ratio": 0.02, "residue": 0.15},
        {"frequency_hz": 24_000.0, "damping_ratio": 0.01, "residue": 0.05}]
ONE = {"frequency_hz": 2_500.0, "damping_ratio": 0.03}


def open_stage(stage: dict, sensor: dict | None = None, **config) -> SimDriver:
    d = SimDriver()
    d.open({"profile": "lab-plate", "stage": stage, "sensor": {**EXACT, **(sensor or {})}, **config})
    d.start()
    return d


def walk(n: int, seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(np.cumsum(rng.normal(0, 0.5, n)), -10, 10)


def modes_of(stage: dict) -> list[StageMode]:
    if "modes" in stage:
        return [StageMode(**m) for m in stage["modes"]]
    return [StageMode(stage["frequency_hz"], stage["damping_ratio"])]


@pytest.mark.parametrize(("stage", "rate"), [
    ({"modes": TWO, "lag_s": 3e-5, "latency_s": 1.37 / 20_000.0}, 20_000.0),
    ({"modes": TWO, "lag_s": 3e-5, "latency_s": 1.37 / 10_000.0}, 10_000.0),
    ({"modes": TWO, "lag_s": 3e-5, "latency_s": 1.37 / 50_000.0}, 50_000.0),
    ({"modes": THREE}, 50_000.0),  # sensor.latency_samples (2): 20 µs, one loop sample
    ({"modes": THREE, "latency_s": 1.37 / 50_000.0}, 50_000.0),
    ({"modes": CANCELLING, "lag_s": 1e-4, "latency_s": 65e-6}, 20_000.0),  # 65 µs: 6.5 sensor samples
    ({"modes": FOUR, "lag_s": 1e-6, "latency_s": 0.0}, 10_000.0),
    ({**ONE, "lag_s": 2e-5, "latency_s": 1.37 / 20_000.0}, 20_000.0),  # the shorthand takes them too
], ids=["two+lag+1.37@20k", "two+lag+1.37@10k", "two+lag+1.37@50k", "three@50k", "three+1.37@50k",
        "cancelling+lag+65us@20k", "four+tiny-lag+0@10k", "one+lag+1.37@20k"])
def test_noise_free_readings_are_the_models_prediction(stage, rate):
    """The recipe of tests/cli/test_piezocal_dynamic.py: the sim starts at rest at its safe voltage
    (0 V), so the model's path is [0 V] + x and its readings from the second on are the sim's."""
    x = walk(3000)
    d = open_stage(stage)
    meas = d.acquire(x, rate).position_nm
    delay = d.capabilities.sensor_delay_s
    assert delay == stage.get("latency_s", 2 / FS)
    t_last = x.size / rate
    assert d.measured_at_s == pytest.approx(t_last - delay, rel=0, abs=1e-9 / FS)  # the sample at exactly t − L
    d.close()
    y0 = predict(LAB.params, np.r_[0.0, x], 1 / rate, stage.get("lag_s", 0.0), delay_s=delay,
                 modes=modes_of(stage)).y_nm[1:]
    scale = np.max(np.abs(meas))
    assert scale > 50.0
    assert np.max(np.abs(meas - y0)) <= 1e-9 * scale


def step_reference(modes: list[dict], lag_s: float, tau_s: np.ndarray) -> np.ndarray:
    """The unit step response s(τ) of 1/(1 + sτ_lag) · Σ r ω²/(s² + 2ζω s + ω²) at τ ≥ 0 (0 before),
    from the state space written out here: [f, y_1, ẏ_1, …], f' = (u − f)/τ_lag, ÿ_i = ω_i²(f − y_i)
    − 2ζ_iω_i ẏ_i, output Σ r_i y_i; s(τ) = C ∫₀^τ e^{Aσ} dσ B (the augmented matrix exponential)."""
    n = 1 + 2 * len(modes)
    a = np.zeros((n + 1, n + 1))
    c = np.zeros(n)
    a[0, 0], a[0, n] = -1.0 / lag_s, 1.0 / lag_s
    for i, m in enumerate(modes):
        w, z, j = 2 * math.pi * m["frequency_hz"], m["damping_ratio"], 1 + 2 * i
        a[j, j + 1] = 1.0
        a[j + 1, j], a[j + 1, j + 1], a[j + 1, 0] = -w * w, -2 * z * w, w * w
        c[j] = m["residue"]
    return np.array([c @ expm(a * t)[:n, n] if t > 0 else 0.0 for t in tau_s])


def test_a_step_through_lag_and_modes_read_at_exactly_t_minus_the_latency():
    lag, latency, rate = 4e-5, 1.37 / 20_000.0, 20_000.0
    d = open_stage({"modes": TWO, "lag_s": lag, "latency_s": latency}, safe_voltage_v=2.0)
    m, n = 10, 400  # 10 samples at the safe 2 V (at rest there), then 6 V
    block = d.acquire(np.r_[np.full(m, 2.0), np.full(n, 6.0)], rate)
    f0, f1 = simulate(LAB.params, np.array([0.0, 2.0, 6.0]), z_init=LAB.z_init).y_nm[1:]
    tau = block.t_s - latency - m / rate  # sample m holds 6 V from t = m / rate on
    expected = f0 + (f1 - f0) * step_reference(TWO, lag, tau)
    assert np.max(expected) > f1 + 0.1 * (f1 - f0)  # the modes ring through the lag
    np.testing.assert_allclose(block.position_nm, expected, rtol=0, atol=1e-9 * abs(f1 - f0))
    d.acquire(np.full(4_000, 6.0), rate)  # 0.2 s: settled
    assert d.position_nm == pytest.approx(f1, rel=1e-9)  # unit static gain


@pytest.mark.parametrize("rate", [100_000.0, 50_000.0, 20_000.0, 10_000.0])
def test_each_read_on_the_sensor_grid_is_the_sample_taken_at_t_minus_the_latency(rate):
    latency = 65e-6  # not a whole number of sensor periods
    d = open_stage({"modes": THREE, "latency_s": latency})
    phase = math.fmod(latency, 1 / FS)  # the sensor samples at k/f_s − phase, the first (at rest) at −phase
    dt = 1.0 / rate
    for k in range(1, 200):
        d.write((k - 1) * dt, dt, 3.0 * math.sin(0.05 * k))
        d.read(k * dt, dt)
        assert d.measured_at_s == pytest.approx(max(k * dt - latency, -phase), rel=0, abs=1e-9 / FS)


def test_a_read_off_the_sensor_grid_is_within_one_sensor_period_of_t_minus_the_latency():
    """At a loop rate that does not divide the sensor's: the newest sample taken at or before t − L
    (a sample arrives L after it is taken), so taken in (t − L − 1/f_s, t − L]."""
    latency, rate = 65e-6, 30_000.0
    d = open_stage({"modes": THREE, "latency_s": latency})
    d.acquire(np.zeros(10), rate)
    ages = []
    for k in range(11, 300):
        d.write((k - 1) / rate, 1 / rate, 1.0)
        d.read(k / rate, 1 / rate)
        age = k / rate - d.measured_at_s
        assert latency - 1e-9 / FS <= age < latency + 1 / FS
        ages.append(age)
    assert max(ages) - min(ages) > 0.5 / FS  # the reads do fall between the sensor samples


def test_the_one_mode_list_form_is_the_shorthand_bit_for_bit():
    """With noise and quantization on (the default sensor): the same noise stream and the same samples."""
    x = walk(1500, seed=9)
    for extra in ({}, {"lag_s": 5e-5}, {"latency_s": 65e-6}, {"lag_s": 5e-5, "latency_s": 1.37 / 20_000.0}):
        runs = []
        for stage in ({**ONE, **extra}, {"modes": [{**ONE, "residue": 1.0}], **extra}):
            d = SimDriver()
            d.open({"stage": stage, "sensor": {"seed": 4}})
            d.start()
            runs.append([d.acquire(x, rate).position_nm.tobytes() for rate in (100_000.0, 20_000.0, 30_000.0)])
            runs[-1].append(np.array([d.measured_at_s, d.true_position_nm, d.own_position_nm]).tobytes())
            d.close()
        assert runs[0] == runs[1], extra


def test_a_whole_sample_latency_s_is_latency_samples_bit_for_bit():
    x = walk(800, seed=2)
    out = []
    for stage, sensor in (({**ONE}, {"latency_samples": 3}), ({**ONE, "latency_s": 3e-5}, {}),
                          ({**ONE, "latency_s": 3e-5 * (1 - 1e-9)}, {})):  # within the sensor's slack: 3 samples
        d = SimDriver()
        d.open({"stage": stage, "sensor": {"seed": 1, **sensor}})
        d.start()
        out.append((d.acquire(x, 20_000.0).position_nm.tobytes(), d.measured_at_s))
        d.close()
    assert out[0] == out[1] == out[2]


def test_the_latency_goes_to_capabilities_and_collect():
    from piezod.identify.collect import collect

    d = SimDriver()
    d.open({"stage": {"modes": THREE, "lag_s": 2e-5, "latency_s": 65e-6}})
    assert d.capabilities.sensor_delay_s == 65e-6
    c = collect(d, points=60, cycles=1, rate_hz=1_000.0)
    assert c.settings["delay_s"] == pytest.approx(65e-6)
    assert np.all(np.isfinite(c.displacement_nm))
    d.close()
    d.open({"stage": {"modes": THREE}, "sensor": {"latency_samples": 4}})
    assert d.capabilities.sensor_delay_s == pytest.approx(4 / FS)
    d.close()


def test_latency_spike_adds_whole_samples_to_a_fractional_latency():
    latency, rate = 65e-6, 20_000.0
    d = open_stage({"modes": TWO, "latency_s": latency},
                   faults=[{"kind": "latency_spike", "start_s": 0.005, "duration_s": 0.005, "extra_samples": 7}])
    dt = 1 / rate
    for k in range(1, 400):
        d.write((k - 1) * dt, dt, 1.0)
        d.read(k * dt, dt)
        extra = 7 / FS if 0.005 <= k * dt < 0.010 else 0.0
        if k * dt > latency + extra:
            assert d.measured_at_s == pytest.approx(k * dt - latency - extra, rel=0, abs=1e-9 / FS)


def M(f, zeta, r):
    return {"frequency_hz": f, "damping_ratio": zeta, "residue": r}


@pytest.mark.parametrize(("stage", "match"), [
    ({"modes": [M(1e3, 0.1, 0.5), M(2e3, 0.1, 0.4)]},
     r"stage\.modes: .*residues .*must sum to 1 .*they sum to 0\.9"),
    ({"modes": [M(1e3, 0.1, 0.2)] * 5}, r"stage\.modes: .*at most 4"),
    ({"modes": []}, r"stage\.modes: .*at least 1"),
    ({"modes": [M(1e3, 0.1, 1.0)], "lag_s": -1e-6}, r"stage\.lag_s: .*greater than or equal to 0"),
    ({"modes": [M(1e3, 0.1, 1.0)], "lag_s": 2e-3}, r"stage\.lag_s: .*less than or equal to 0\.001"),
    ({"modes": [M(1e3, 0.1, 1.0)], "lag_s": math.nan}, r"stage\.lag_s: .*finite"),
    ({"modes": [M(1e3, 0.1, 1.0)], "latency_s": math.nan}, r"stage\.latency_s: .*finite"),
    ({"modes": [M(1e3, 0.1, 1.0)], "latency_s": math.inf}, r"stage\.latency_s: .*finite"),
    ({"modes": [M(1e3, 0.1, 1.0)], "latency_s": -1e-6}, r"stage\.latency_s: .*greater than or equal to 0"),
    ({"modes": [M(1e3, 0.1, 1.0)], "latency_s": 0.01}, r"stage\.latency_s = 0\.01 must be < 256 sensor samples"),
    ({"modes": [M(1e3, 0.1, 0.0), M(2e3, 0.1, 1.0)]}, r"stage\.modes\.0\.residue: .*nonzero"),
    ({"modes": [M(1e3, 0.1, math.nan)]}, r"stage\.modes\.0\.residue: .*finite"),
    ({"modes": [M(1e3, 0.1, 11.0), M(2e3, 0.1, -10.0)]}, r"stage\.modes\.0\.residue: .*\|residue\| <= 10"),
    ({"modes": [M(1e3, 0.1, 0.5), M(2e3, 1.0, 0.5)]}, r"stage\.modes\.1\.damping_ratio: .*underdamped"),
    ({"modes": [M(1e3, 0.1, 0.5), M(2e3, 0.0, 0.5)]}, r"stage\.modes\.1\.damping_ratio: .*0 < damping_ratio < 1"),
    ({"modes": [M(1e3, 0.1, 0.5), M(3e4, 0.1, 0.5)]},
     r"stage\.modes\.1\.frequency_hz = 30000 must be <= sensor\.rate_hz / 4 = 25000"),
    ({"modes": [M(0.0, 0.1, 1.0)]}, r"stage\.modes\.0\.frequency_hz: .*greater than 0"),
    ({"modes": [{"frequency_hz": 1e3, "residue": 1.0}]}, r"stage\.modes\.0\.damping_ratio: Field required"),
    ({"modes": [{**M(1e3, 0.1, 1.0), "q": 3}]}, r"stage\.modes\.0\.q: Extra inputs"),
    ({"modes": [M(1e3, 0.1, 1.0)], "frequency_hz": 1e3}, r"stage: .*either modes or frequency_hz"),
    ({}, r"stage\.frequency_hz: Field required \(or give modes\)"),
    ({**ONE, "lag_s": -1.0}, r"stage\.lag_s"),
    ({**ONE, "latency_s": math.nan}, r"stage\.latency_s: .*finite"),
])
def test_bad_stage_modes_are_refused_naming_the_field(stage, match):
    with pytest.raises(DriverConfigError, match=r"^sim driver config: .*" + match):
        SimDriver().open({"stage": stage})


def test_the_tick_path_of_a_stage_with_modes_lag_and_latency_allocates_nothing(traced_allocations):
    """read and write of the loop, in steady state (the runtime's allocation tests run the plate)."""
    d = SimDriver()
    d.open({"stage": {"modes": FOUR, "lag_s": 2e-5, "latency_s": 65e-6}, "sensor": {"seed": 3},
            "coupling": {}})
    d.start()
    dt = 1.0 / 20_000.0
    clock = [0.0]

    def tick():
        t = clock[0] + dt
        clock[0] = t
        d.read(t, dt)
        d.write(t, dt, 5.0 * math.sin(300.0 * t))

    for _ in range(20_000):  # compiled, every branch taken, a noise refill or two, free lists grown
        tick()
    gc.collect()
    tracemalloc.start()
    try:
        for _ in range(500):
            tick()
        noop_left, noop_peak = traced_allocations(lambda: None, 2000, rounds=3)
        left, peak = traced_allocations(tick, 7_000, rounds=3)  # three or four noise refills in each round
    finally:
        tracemalloc.stop()
    assert peak <= noop_peak and left <= noop_left
    assert math.isfinite(d.position_nm)
    d.close()
