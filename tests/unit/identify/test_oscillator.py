"""The Bouc–Wen benchmark's oscillator (Noël & Schoukens, "Hysteretic benchmark with a dynamic
nonlinearity", Workshop on Nonlinear System Identification Benchmarks 2016; data
doi:10.4121/12967592; docs/benchmark.md): the compiled kernel against an independent fine
integration, the true model on the benchmark's test multisine, the stability verdict, and
identifications that recover known parameters."""

from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

from piezod.identify import oscillator as osc
from piezod.model.stability import classify_coefficients

DATA = Path(__file__).resolve().parents[3] / "data" / "bouc-wen-benchmark"
FS = 750.0


def multisine(n: int, bins: range, rms: float, seed: int) -> np.ndarray:
    """One period (n samples) of a random-phase multisine on the given FFT bins, RMS ``rms`` [N]."""
    rng = np.random.default_rng(seed)
    spec = np.zeros(n // 2 + 1, dtype=complex)
    spec[list(bins)] = np.exp(2j * np.pi * rng.random(len(bins)))
    u = np.fft.irfft(spec, n)
    return u * rms / u.std()


def trig_poly(u: np.ndarray):
    """u(t) of the periodic band-limited interpolation of one period u, as a continuous function."""
    n = u.size
    spec = np.fft.rfft(u)
    k = np.flatnonzero(np.abs(spec) > 1e-12 * np.abs(spec).max())
    a, w = spec[k], 2 * np.pi * k * FS / n
    return lambda t: (2.0 / n) * float(np.real(np.sum(a * np.exp(1j * w * t))))


def reference(theta, u_of_t, t_eval):
    """The same equations by DOP853 at rtol 1e-10, the kinks left to its step control."""
    m, c, kL, alpha, b, d, nu = theta

    def rhs(t, s):
        y, v, z = s
        az = abs(z)
        return [v, (u_of_t(t) - c * v - kL * y - z) / m,
                alpha * v - b * abs(v) * az ** (nu - 1) * z - d * v * az**nu]

    sol = solve_ivp(rhs, (0.0, t_eval[-1]), [0.0, 0.0, 0.0], method="DOP853", rtol=1e-10, atol=1e-15,
                    t_eval=t_eval, max_step=0.25 / FS)
    assert sol.success
    return sol.y[0], sol.y[2]


@pytest.mark.parametrize("nu", [1.0, 1.5])
def test_the_kernel_matches_a_fine_solve_ivp_with_the_same_periodic_interpolation(nu):
    u = multisine(256, range(3, 40), 50.0, seed=1)
    theta = osc.TRUE_PARAMS.copy()
    theta[6] = nu
    if nu != 1.0:  # keep the hysteresis comparable in size: b|z|^ν ≈ b·z at |z| ~ 25 N
        theta[4:6] /= 25.0 ** (nu - 1.0)
    t = np.arange(256) / FS
    y_ref, z_ref = reference(theta, trig_poly(u), t)
    y, z, esc = osc.simulate(theta, u, FS, "periodic", sub=20)
    assert esc == -1
    assert np.std(y_ref) > 1e-4  # the response is the benchmark's size, hysteresis included
    assert np.max(np.abs(y - y_ref)) < 1e-7
    assert np.max(np.abs(z - z_ref)) < 5e-5 * np.max(np.abs(z_ref))


def test_the_kernel_matches_a_fine_solve_ivp_with_the_same_cubic_interpolation():
    u = np.concatenate([[0.0], 40.0 * np.sin(2 * np.pi * 30.0 * np.arange(1, 300) / FS)])  # a tone from rest
    t = np.arange(u.size) / FS
    spline = CubicSpline(t, u)
    y_ref, _ = reference(osc.TRUE_PARAMS, lambda tt: float(spline(tt)), t)
    y, _, esc = osc.simulate(osc.TRUE_PARAMS, u, FS, "cubic", sub=20)
    assert esc == -1
    assert np.max(np.abs(y - y_ref)) < 1e-7


def test_the_batch_equals_the_single_runs():
    u = multisine(128, range(2, 20), 50.0, seed=2)
    thetas = np.array([osc.TRUE_PARAMS, osc.TRUE_PARAMS * [1.1, 0.5, 1.2, 0.8, 0.5, 0.5, 1.0]])
    uf = osc.fine_input(u, 10, "periodic", 2)
    y, z = np.empty((2, 256)), np.empty((2, 256))
    esc = np.empty(2, dtype=np.int64)
    osc.simulate_batch_into(thetas, uf, 10, 1 / FS, np.inf, y, z, esc)
    for j in range(2):
        yj, _, ej = osc.simulate(thetas[j], u, FS, "periodic", sub=10, periods=2)
        assert ej == esc[j] == -1
        np.testing.assert_array_equal(y[j], yj)


def test_an_escaping_run_stops_and_says_where():
    u = multisine(128, range(2, 20), 50.0, seed=3)
    theta = osc.TRUE_PARAMS.copy()
    theta[4:6] = [-5e4, -5e4]  # z grows without bound on every loading
    y, z, esc = osc.simulate(theta, u, FS, "periodic", sub=10, y_lim=1.0)
    assert 0 < esc < u.size
    assert np.all(np.isfinite(y)) and np.all(np.abs(y) <= 1.0)


def test_periodic_interpolation_is_exact_for_a_trigonometric_polynomial():
    u = multisine(64, range(1, 20), 1.0, seed=4)
    f = trig_poly(u)
    fine = osc.upsample_periodic(u, 8)
    np.testing.assert_allclose(fine, [f(i / (8 * FS)) for i in range(fine.size)], atol=1e-12)
    np.testing.assert_allclose(fine[::8], u, atol=1e-12)
    assert osc.detect_periods(np.tile(u, 5)) == 5 and osc.detect_periods(u) == 1


def test_the_true_parameters_reproduce_the_benchmark_test_multisine():
    """The benchmark's test multisine (one steady-state period) from the true model: three periods
    of the band-limited periodic input, the last one scored, well under PNLSS's 1.21e-5 m."""
    d = np.loadtxt(DATA / "test-multisine.csv", delimiter=",", skiprows=1)
    y = osc.simulate_periodic_steady(osc.TRUE_PARAMS, d[:, 1], FS, warmup_periods=2)
    rmse = float(np.sqrt(np.mean((y - d[:, 2]) ** 2)))
    assert rmse < 1e-6
    assert np.std(d[:, 2]) > 5e-4  # the signal is 1000× larger than the error


def test_the_true_parameters_are_in_no_class_because_beta_plus_gamma_is_negative():
    m, c, kL, alpha, b, d, nu = osc.TRUE_PARAMS
    r = classify_coefficients(A=alpha, beta=b, gamma=d, n=nu)
    assert r.bw_class is None and not r.bibo_stable
    assert "beta + gamma > 0" in r.reason and "beta + gamma = -300" in r.reason


def test_the_benchmark_training_data_give_the_true_parameters_with_a_small_swarm():
    d = np.loadtxt(DATA / "train-multisine.csv", delimiter=",", skiprows=1)
    res = osc.identify_oscillator(d[:, 0], d[:, 1], d[:, 2], particles=8, iters=6, seed=0)
    assert res.periods == 5
    np.testing.assert_allclose(res.theta[:6], osc.TRUE_PARAMS[:6], rtol=5e-3)
    for name, value, true in zip(osc.NAMES[:6], res.theta, osc.TRUE_PARAMS, strict=False):
        assert abs(value - true) < 6 * res.std_errors[name], name  # the errors are what the noise allows
    assert res.rmse_m < 4e-6  # the period-averaged noise: ~8 µm / √5
    b = res.bounds
    for name, value in zip(osc.NAMES, osc.TRUE_PARAMS, strict=True):
        assert b[name][0] < value < b[name][1], name
    assert b["b"][0] + b["d"][0] < 0  # the search space allows β+γ < 0 in the seed's form


def test_a_simulated_class_i_oscillator_is_recovered():
    """Different, known parameters (class I in the seed's form) on a short simulated periodic record."""
    truth = np.array([1.0, 4.0, 3e4, 2e4, 500.0, -200.0, 1.0])
    u = multisine(1024, range(4, 200), 30.0, seed=5)
    y = osc.simulate_periodic_steady(truth, u, FS, warmup_periods=2)
    rng = np.random.default_rng(6)
    periods = 2
    t = np.arange(1024 * periods) / FS
    y_meas = np.tile(y, periods) + 1e-6 * rng.standard_normal(t.size)
    res = osc.identify_oscillator(t, np.tile(u, periods), y_meas, particles=10, iters=8, seed=1)
    np.testing.assert_allclose(res.theta, truth, rtol=1e-2)
    r = classify_coefficients(A=res.theta[3], beta=res.theta[4], gamma=res.theta[5], n=res.theta[6])
    assert r.bw_class == "I"
