"""Simulation of seed eq. (1) from a voltage path: exactness, rate independence, stiffness, escape."""

import math

import numpy as np
import pytest

from piezod.errors import FiniteEscapeError
from piezod.model import BoucWenParams, simulate, simulate_batch, step_z

LAB = BoucWenParams(alpha=0.7, k=18.0, D=1.0, A=1.0, beta=0.12, gamma=0.08, n=1.0)
TABLE1 = BoucWenParams(alpha=0.3575, k=1.9567e5, D=1.7339e-6, A=1.0, beta=0.0364, gamma=0.0272, n=1.0)
EXAMPLE1 = BoucWenParams(alpha=0.5, k=1.0, D=1.0, A=1.0, beta=0.5, gamma=-1.5, n=2.0)
EXAMPLE2 = BoucWenParams(alpha=0.5, k=1.0, D=1.0, A=2.0, beta=0.5, gamma=0.1, n=1.1)


def with_n(p, n):
    return BoucWenParams(**{**p.as_dict(), "n": n})


def sine_path(rate_hz, amplitude_v=10.0, freq_hz=1.0, duration_s=2.0):
    """x = a sin(2π f t) sampled at rate_hz; the turning points fall on samples at both rates."""
    t = np.arange(round(duration_s * rate_hz) + 1) / rate_hz
    return t, amplitude_v * np.sin(2 * np.pi * freq_hz * t)


def seed_input_path(rate_hz, duration_s):
    """Seed Examples 1-2: u = π/2 sin t, so x = π/2 (1 − cos t) [V] from x(0) = 0."""
    t = np.arange(round(duration_s * rate_hz) + 1) / rate_hz
    return t, np.pi / 2 * (1 - np.cos(t))


def test_n1_is_exact_against_a_fine_reference(reference):
    _, x = sine_path(200.0, duration_s=1.5)
    z = simulate(LAB, x, z_init=-2.0).z
    np.testing.assert_allclose(z, reference(LAB, x, -2.0), rtol=0, atol=1e-10 * LAB.z0)


@pytest.mark.parametrize("n", [1.5, 2.5])
def test_n_above_one_meets_the_documented_bound(reference, n):
    # piezod.model.simulate docstring: <= 1e-7 relative at the default rtol
    p = with_n(LAB, n)
    _, x = sine_path(500.0, duration_s=1.5)
    z = simulate(p, x).z
    zr = reference(p, x)
    assert np.max(np.abs(z - zr)) / np.max(np.abs(zr)) < 1e-7


@pytest.mark.parametrize("n", [1.0, 1.5])
def test_rate_independent_1khz_vs_100khz(n):
    p = with_n(LAB, n)
    _, x_slow = sine_path(1_000.0)
    _, x_fast = sine_path(100_000.0)
    y_slow = simulate(p, x_slow).y_nm
    y_fast = simulate(p, x_fast).y_nm[::100]
    assert y_fast.shape == y_slow.shape
    assert np.max(np.abs(y_fast - y_slow)) / np.max(np.abs(y_slow)) < 1e-6


def test_rate_independent_when_the_same_path_is_slower():
    # the same voltage path traversed at half the speed (each sample repeated) gives the same y
    _, x = sine_path(1_000.0)
    y = simulate(with_n(LAB, 1.5), x).y_nm
    y_slow = simulate(with_n(LAB, 1.5), np.repeat(x, 2)).y_nm[::2]
    np.testing.assert_array_equal(y, y_slow)


def test_table1_stiff_d_same_result_at_several_rates():
    results = []
    for rate_hz in (100.0, 1_000.0, 10_000.0, 100_000.0):
        t = np.arange(round(2 * rate_hz) + 1) / rate_hz
        x = 5.0 * (1 - np.cos(2 * np.pi * t))  # 0..10 V, the seed's identification range
        sim = simulate(TABLE1, x)
        assert not sim.escaped and np.all(np.isfinite(sim.y_nm))
        assert np.max(np.abs(sim.z)) <= TABLE1.z0 * (1 + 1e-12)
        results.append(sim.y_nm[:: round(rate_hz / 100)])
    for y in results[1:]:
        assert np.max(np.abs(y - results[0])) / np.ptp(results[0]) < 1e-9


def test_stiff_d_with_n_above_one_is_stable_and_rate_independent():
    stiff = BoucWenParams(**{**TABLE1.as_dict(), "n": 1.5})
    y = []
    for rate_hz in (1_000.0, 20_000.0):
        t = np.arange(round(rate_hz) + 1) / rate_hz
        sim = simulate(stiff, 5.0 * (1 - np.cos(2 * np.pi * t)))
        assert not sim.escaped
        assert np.max(np.abs(sim.z)) <= stiff.z0 * (1 + 1e-9)
        y.append(sim.y_nm[:: round(rate_hz / 1000)])
    assert np.max(np.abs(y[1] - y[0])) / np.ptp(y[0]) < 1e-6


def test_z_init_is_settable():
    x = np.linspace(0.0, 5.0, 501)
    at_z0 = simulate(LAB, x, z_init=LAB.z0)
    # z0 is the fixed point of the rising branch: dz/dx = (A − (β+γ) z)/D = 0 there
    np.testing.assert_allclose(at_z0.z, LAB.z0, rtol=1e-12)
    below = simulate(LAB, x, z_init=-3.0)
    assert below.z[0] == -3.0
    assert below.y_nm[0] == pytest.approx((1 - LAB.alpha) * LAB.D * LAB.k * -3.0)
    assert below.z[-1] < at_z0.z[-1]


def test_example1_escape_is_detected_not_spilled():
    # seed Example 1: on the rising branch dz/dx = 1 + z² from z(0) = 0, so z = tan x and
    # z escapes at x = π/2 V, i.e. at t = π/2 s for x = π/2 (1 − cos t)
    t, x = seed_input_path(1_000.0, 10.0)
    sim = simulate(EXAMPLE1, x)
    assert sim.escaped
    assert np.all(np.isfinite(sim.y_nm)) and np.all(np.isfinite(sim.z))
    assert sim.escape_voltage_v == pytest.approx(np.pi / 2, abs=2e-3)
    assert t[sim.escape_index] == pytest.approx(np.pi / 2, abs=2e-3)
    with pytest.raises(FiniteEscapeError, match="x = 1.57"):
        sim.require_bounded()


def test_example2_is_bounded_by_z0():
    # seed Example 2, docs/science.md#bibo-stability-classes: |z| <= z0 = (2/0.6)^(1/1.1) ≈ 2.99
    _, x = seed_input_path(1_000.0, 20.0)
    sim = simulate(EXAMPLE2, x)
    assert not sim.escaped
    assert EXAMPLE2.z0 == pytest.approx(2.99, abs=0.01)
    assert np.max(np.abs(sim.z)) <= EXAMPLE2.z0


def test_batch_equals_single_runs_and_flags_escapes():
    _, x = seed_input_path(500.0, 6.0)
    sets = [LAB, with_n(LAB, 1.7), EXAMPLE1, EXAMPLE2, TABLE1]
    z_init = np.array([0.0, 1.0, 0.0, -1.0, 0.0])
    batch = simulate_batch(sets, x, z_init=z_init)
    assert batch.y_nm.shape == (5, x.shape[0])
    np.testing.assert_array_equal(batch.escaped, [False, False, True, False, False])
    for i, p in enumerate(sets):
        single = simulate(p, x, z_init=z_init[i])
        np.testing.assert_array_equal(batch.y_nm[i], single.y_nm)
        assert batch.escape_index[i] == (-1 if single.escape_index is None else single.escape_index)


def test_step_z_matches_simulate():
    _, x = sine_path(1_000.0, duration_s=1.0)
    for p in (LAB, with_n(LAB, 1.5)):
        z = 0.3
        zs = [z]
        for dx in np.diff(x):
            z = step_z(p, z, dx)
            zs.append(z)
        np.testing.assert_allclose(zs, simulate(p, x, z_init=0.3).z, rtol=0, atol=1e-8 * p.z0)


def test_step_z_reports_escape():
    with pytest.raises(FiniteEscapeError):
        step_z(EXAMPLE1, 0.0, 2.0)


def test_non_finite_voltage_is_refused_with_its_index():
    x = np.array([0.0, 1.0, math.nan, 2.0])
    with pytest.raises(ValueError, match=r"x_v\[2\]"):
        simulate(LAB, x)


def test_the_loops_memoized_step_is_the_plain_step_bit_for_bit():
    """kernels.advance_memo and slope_memo (the FL observer's, its Newton steps' and the twin's: z_scale's
    constant part and |z|^(n−1) of the last |z| kept in a memo, the last sub-step's controller pow
    skipped) give kernels.advance's z and slope's value bit for bit, for n = 1 and n > 1, across
    parameter changes with one memo (it refreshes itself), for z = 0, and for the steps an escape
    ends (NaN both)."""
    from piezod.model import kernels

    rng = np.random.default_rng(20261224)
    memo = np.zeros(kernels.MEMO_LEN + 3)
    sets = [LAB, TABLE1, EXAMPLE1, EXAMPLE2, with_n(LAB, 1.1), with_n(LAB, 1.7)]
    escapes = 0
    for _ in range(4000):
        p = sets[rng.integers(len(sets))].as_array()
        z = float(rng.normal(0.0, 2.0))
        h = float(rng.choice([rng.normal(0.0, 1e-3), rng.normal(0.0, 1.0), rng.normal(0.0, 50.0)]))
        if rng.random() < 0.3:  # the same |z| again (as the FL's Newton steps), or z = 0
            z = -z if rng.random() < 0.5 else 0.0
        direction = 1.0 if rng.random() < 0.5 else -1.0
        assert kernels.slope_memo(p, memo, 3, z, direction) == kernels.slope(p, z, direction)
        plain = kernels.advance(p, z, h, 1e-8)
        memoized = kernels.advance_memo(p, memo, 3, z, h, 1e-8)
        if math.isnan(plain):
            escapes += 1
            assert math.isnan(memoized)
        else:
            assert memoized == plain, (p, z, h)
    assert escapes > 0  # EXAMPLE1 (γ < −β) escapes on large steps: that path is covered too
    assert memo[3 + 7] >= 1.0 and np.array_equal(memo[3:10], p)  # the memo holds the last set's scale
