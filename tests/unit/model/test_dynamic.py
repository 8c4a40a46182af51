"""The dynamic stage model (piezod.model.dynamic) against an independent fine integration of the
same equations: hysteresis (seed eq. 1) then ÿ + 2ζω ẏ + ω² y = ω² F, the drive held between
samples, the reading taken the sensor's latency before the sample's end."""

import math

import numpy as np
import pytest
import yaml
from scipy.integrate import solve_ivp

from piezod.errors import ParameterError, ProfileError
from piezod.model.dynamic import StageMode, discretize, filter_zoh, predict
from piezod.model.profile import Dynamics, load_profile, parse_profile, profile_mapping, write_profile
from piezod.model.simulate import simulate

LAB = load_profile("lab-plate")


def reference_readings(F, dt, f_hz, zeta, delay_s, lag_s=0.0):
    """solve_ivp (rtol 1e-12) of [lag →] the mode in physical coordinates (y, ẏ), F[k] held on
    ((k − 1)T, kT]; the reading of sample k is y(kT − delay); at rest at F[0] before 0."""
    w = 2 * math.pi * f_hz

    def rhs(t, s, u):
        if lag_s > 0:
            f, y, v = s
            return [(u - f) / lag_s, v, w * w * (f - y) - 2 * zeta * w * v]
        y, v = s
        return [v, w * w * (u - y) - 2 * zeta * w * v]

    state = [F[0], F[0], 0.0] if lag_s > 0 else [F[0], 0.0]
    n = len(F)
    want = np.arange(n) * dt - delay_s
    out = np.full(n, np.nan)
    out[want <= -dt] = F[0]  # before sample 0's hold: the stage at rest at F[0]
    for k in range(n):
        a, b = (k - 1) * dt, k * dt
        sol = solve_ivp(rhs, (a, b), state, args=(F[k],), rtol=1e-12, atol=1e-12 * max(1.0, np.abs(F).max()),
                        dense_output=True, method="DOP853")
        idx = np.flatnonzero((want > a) & (want <= b))
        for i in idx:
            out[i] = sol.sol(want[i])[1 if lag_s > 0 else 0]
        state = sol.y[:, -1]
    return out


@pytest.mark.parametrize(("f_hz", "zeta", "delay_s", "lag_s"), [
    (2500.0, 0.03, 2e-5, 0.0),    # the sim stage's latency: 0.4 of a 20 kHz sample
    (2500.0, 0.03, 1e-4, 0.0),    # two whole samples
    (800.0, 0.5, 7e-5, 3e-5),     # with a lag in front, 1.4 samples
    (4000.0, 0.002, 0.0, 0.0),    # barely damped, no latency
])
def test_prediction_matches_a_fine_integration(f_hz, zeta, delay_s, lag_s):
    rng = np.random.default_rng(7)
    dt = 5e-5
    x = np.clip(np.cumsum(rng.normal(0, 0.8, 300)), -10, 10)
    pred = predict(LAB.params, x, dt, lag_s, StageMode(f_hz, zeta), delay_s)
    F = simulate(LAB.params, x).y_nm
    assert np.array_equal(pred.force_nm, F)
    ref = reference_readings(F, dt, f_hz, zeta, delay_s, lag_s)
    assert np.max(np.abs(pred.y_nm - ref)) <= 1e-9 * np.max(np.abs(ref))


def test_without_dynamics_the_reading_is_seed_eq1():
    x = np.linspace(-10, 10, 500)
    x = np.concatenate([x, x[::-1], x])
    pred = predict(LAB.params, x, 1e-3)
    assert np.array_equal(pred.y_nm, simulate(LAB.params, x).y_nm)


def test_from_rest_and_unit_static_gain():
    d = discretize(1e-5, mode=StageMode(1000.0, 0.1), delay_s=3e-5)
    held = filter_zoh(d, np.full(50, 42.0))
    assert np.allclose(held, 42.0, rtol=0, atol=1e-12)  # at rest at F_0: nothing moves
    step = filter_zoh(d, np.concatenate([np.zeros(10), np.ones(20_000)]))
    assert abs(step[-1] - 1.0) < 1e-9  # e^(-ζω t) over 0.2 s: settled
    # the underdamped overshoot exp(-πζ/√(1-ζ²)) = 0.7292 for ζ = 0.1, sampled at 100 kHz near its peak
    assert step.max() == pytest.approx(1 + math.exp(-math.pi * 0.1 / math.sqrt(1 - 0.01)), abs=2e-3)


@pytest.mark.parametrize(("f", "z", "field"), [
    (0.0, 0.1, "frequency_hz"), (-5.0, 0.1, "frequency_hz"), (math.nan, 0.1, "frequency_hz"),
    (math.inf, 0.1, "frequency_hz"), (100.0, 0.0, "damping_ratio"), (100.0, -0.1, "damping_ratio"),
    (100.0, math.nan, "damping_ratio"), (100.0, 11.0, "damping_ratio"), ("fast", 0.1, "frequency_hz"),
])
def test_mode_domain(f, z, field):
    with pytest.raises(ParameterError) as exc:
        StageMode(f, z)
    assert exc.value.parameter == field


def test_profile_with_a_mode_round_trips_as_spec_2_and_static_stays_spec_1(tmp_path):
    import dataclasses

    static = write_profile(tmp_path / "s.yaml", LAB)
    assert yaml.safe_load(static.read_text())["spec"] == 1
    staged = dataclasses.replace(LAB, dynamics=Dynamics(0.0, 2e-5, StageMode(2500.0, 0.03)))
    path = write_profile(tmp_path / "d.yaml", staged)
    raw = yaml.safe_load(path.read_text())
    assert raw["spec"] == 2 and raw["dynamics"]["mode"] == {"frequency_hz": 2500.0, "damping_ratio": 0.03}
    back = load_profile(path)
    assert back.dynamics == staged.dynamics and back.params == LAB.params


def test_a_mode_in_a_spec_1_file_is_refused_with_its_line(tmp_path):
    m = profile_mapping(LAB)
    m["dynamics"]["mode"] = {"frequency_hz": 2500.0, "damping_ratio": 0.03}
    text = yaml.safe_dump(m, sort_keys=False)
    with pytest.raises(ProfileError, match=r"x\.yaml:\d+: dynamics: mode needs spec: 2"):
        parse_profile(text, "x.yaml")
    m["spec"] = 2
    m["dynamics"]["mode"]["damping_ratio"] = -1.0
    with pytest.raises(ProfileError, match=r"dynamics\.mode\.damping_ratio"):
        parse_profile(yaml.safe_dump(m, sort_keys=False), "x.yaml")
    m["dynamics"]["mode"] = {"frequency_hz": 2500.0, "damping_ratio": 0.03, "q": 3}
    with pytest.raises(ProfileError, match=r"dynamics\.mode\.q"):
        parse_profile(yaml.safe_dump(m, sort_keys=False), "x.yaml")
