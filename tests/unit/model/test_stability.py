"""BIBO classes I–V of seed Table 2 (docs/science.md#bibo-stability-classes), bounds as properties, and loop ratios."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from piezod.model import BoucWenParams, classify, hysteresis_ratio, major_loop, simulate

LAB = BoucWenParams(alpha=0.7, k=18.0, D=1.0, A=1.0, beta=0.12, gamma=0.08, n=1.0)
TABLE1 = BoucWenParams(alpha=0.3575, k=1.9567e5, D=1.7339e-6, A=1.0, beta=0.0364, gamma=0.0272, n=1.0)


def bw(A, beta, gamma, n=1.0, D=1.0):
    return BoucWenParams(alpha=0.5, k=1.0, D=D, A=A, beta=beta, gamma=gamma, n=n)


@pytest.mark.parametrize(
    ("params", "expected", "z0", "z1", "omega"),
    [
        (bw(1.0, 0.12, 0.08), "I", 5.0, None, (-math.inf, math.inf)),
        (bw(1.0, 0.1, 0.5), "II", 1 / 0.6, 1 / 0.4, (-2.5, 2.5)),
        (bw(-1.0, 0.5, 0.1), "III", None, 1 / 0.4, (-math.inf, math.inf)),
        (bw(-1.0, 0.1, -0.5), "IV", 1 / 0.4, 1 / 0.6, (-2.5, 2.5)),
        (bw(0.0, 0.5, 0.1), "V", None, None, (-math.inf, math.inf)),
    ],
)
def test_each_class_of_table2(params, expected, z0, z1, omega):
    r = classify(params)
    assert r.bw_class == expected
    assert r.bibo_stable
    assert r.z0 == (None if z0 is None else pytest.approx(z0))
    assert r.z1 == (None if z1 is None else pytest.approx(z1))
    assert r.omega == pytest.approx(omega)


def test_example1_is_not_bibo_stable_and_says_why():
    r = classify(bw(1.0, 0.5, -1.5, n=2.0))  # seed Example 1
    assert r.bw_class is None and not r.bibo_stable
    assert "beta + gamma = -1" in r.reason


def test_example2_is_class_one_bounded_by_z0():
    r = classify(BoucWenParams(alpha=0.5, k=1.0, D=1.0, A=2.0, beta=0.5, gamma=0.1, n=1.1))
    assert r.bw_class == "I" and r.bound == pytest.approx(2.988, abs=1e-3)


def test_bouc_wen_benchmark_is_outside_every_class():
    # docs/science.md#the-bouc-wen-benchmark: Noël & Schoukens in the seed's form, A = 5e4, beta = 800, gamma = -1100
    r = classify(bw(5e4, 800.0, -1100.0))
    assert not r.bibo_stable and "beta + gamma = -300" in r.reason


def test_z_init_outside_omega_is_not_stable():
    r = classify(bw(1.0, 0.1, 0.5), z_init=3.0)
    assert r.bw_class == "II" and not r.bibo_stable and "outside Omega" in r.reason


# --- properties: |z| stays within the bound for random bounded paths, from z(0) in Omega ---

finite = dict(allow_nan=False, allow_infinity=False)
A_pos = st.floats(0.1, 10.0, **finite)
D_any = st.sampled_from([1e-4, 0.05, 0.5, 1.0, 5.0])
n_any = st.sampled_from([1.0, 1.3, 2.0, 3.0])
unit = st.floats(0.0, 1.0, **finite)


@st.composite
def voltage_paths(draw):
    """Piecewise-linear voltage paths: 2-10 breakpoints in ±10 V, 1-40 samples per piece."""
    points = draw(st.lists(st.floats(-10.0, 10.0, **finite), min_size=2, max_size=10))
    pieces = [np.array([points[0]])]
    for a, b in zip(points[:-1], points[1:], strict=True):
        m = draw(st.integers(1, 40))
        pieces.append(np.linspace(a, b, m + 1)[1:])
    return np.concatenate(pieces)


@st.composite
def class_params(draw, cls):
    n, D = draw(n_any), draw(D_any)
    b = draw(st.floats(0.01, 2.0, **finite))
    f = draw(st.floats(0.05, 0.95, **finite))
    if cls == "I":  # A > 0, β+γ > 0, β−γ ≥ 0: γ in (−β, β]
        return bw(draw(A_pos), b, b * (2 * f - 1), n, D)
    if cls == "II":  # A > 0, β−γ < 0, β ≥ 0
        return bw(draw(A_pos), b * f, b * f + draw(st.floats(0.05, 3.0, **finite)), n, D)
    if cls == "III":  # A < 0, β−γ > 0, β+γ ≥ 0
        return bw(-draw(A_pos), b, b * (2 * f - 1), n, D)
    if cls == "IV":  # A < 0, β+γ < 0, β ≥ 0
        return bw(-draw(A_pos), b * f, -b * f - draw(st.floats(0.05, 3.0, **finite)), n, D)
    return bw(0.0, b, b * (2 * f - 1), n, D)  # V


def _omega_sample(r, frac):
    lo, hi = r.omega
    if math.isinf(hi):
        scale = 3.0 * max(r.z0 or 0.0, r.z1 or 0.0, 1.0)
        return scale * (2 * frac - 1)
    # the edges of a bounded Omega are repelling fixed points, where rounding decides: stay inside
    return lo + (hi - lo) * (1e-6 + (1 - 2e-6) * frac)


@pytest.mark.parametrize("cls", ["I", "II", "III", "IV", "V"])
@given(data=st.data())
def test_z_stays_within_the_table2_bound(cls, data):
    p = data.draw(class_params(cls))
    r0 = classify(p)
    assert r0.bw_class == cls
    z_init = _omega_sample(r0, data.draw(unit))
    r = classify(p, z_init)
    x = data.draw(voltage_paths())
    sim = simulate(p, x, z_init=z_init)
    assert not sim.escaped
    assert np.max(np.abs(sim.z)) <= r.bound * (1 + 1e-9) + 1e-12


@pytest.mark.parametrize("cls", ["II", "IV"])
@given(data=st.data())
def test_escape_from_outside_omega(cls, data):
    p = data.draw(class_params(cls))
    r = classify(p)
    edge = r.omega[1]
    side = data.draw(st.sampled_from([1.0, -1.0]))
    z_init = side * edge * data.draw(st.floats(1.1, 3.0, **finite))
    assert not classify(p, z_init).bibo_stable
    # class II escapes on the branch where |z|^n grows faster than A: z > z1 while x falls (and the
    # mirror image); class IV where z > z0 while x rises. Growth rate ~ |c| edge^(n-1)/D per volt.
    c = abs(p.gamma - p.beta) if cls == "II" else abs(p.beta + p.gamma)
    span = 60.0 * p.D / (c * edge ** (p.n - 1))
    direction = (-side if cls == "II" else side)
    x = np.linspace(0.0, direction * span, 4001)
    sim = simulate(p, x, z_init=z_init)
    assert sim.escaped
    assert np.all(np.isfinite(sim.z))


# --- hysteresis ratio and reach ---

def test_lab_plate_hysteresis_ratio_and_reach():
    loop = major_loop(LAB, -10.0, 10.0)
    assert 0.10 <= loop.ratio <= 0.15  # the seed's §2.1: 10–15 % uncompensated error
    lo, hi = loop.reach_nm
    assert lo <= -120.0 and hi >= 120.0  # ±100 nm trajectory with 20 % margin


def test_table1_is_almost_linear():
    # docs/science.md#table-1-as-printed: a hysteresis width of ~1e-5 of the range
    assert 1e-6 < hysteresis_ratio(TABLE1, 0.0, 10.0) < 1e-4


def test_a_near_linear_plate_has_a_small_ratio():
    almost_linear = BoucWenParams(**{**LAB.as_dict(), "alpha": 0.99})
    assert hysteresis_ratio(almost_linear, -10.0, 10.0) < 0.1 * hysteresis_ratio(LAB, -10.0, 10.0)


def test_escaping_profile_has_no_ratio():
    assert hysteresis_ratio(bw(1.0, 0.5, -1.5, n=2.0), 0.0, math.pi) is None


# classify_coefficients: the raw z-equation coefficients, no BoucWenParams validation


@pytest.mark.parametrize(("A", "beta", "gamma", "n"), [(1.0, 0.12, 0.08, 1.0), (1.0, 0.1, 0.5, 1.0),
                                                       (-1.0, 0.5, 0.1, 1.0), (-1.0, 0.1, -0.5, 2.0),
                                                       (0.0, 0.5, 0.1, 1.0), (1.0, 0.05, -0.2, 1.0)])
def test_classify_is_classify_coefficients_of_its_params(A, beta, gamma, n):
    from piezod.model.stability import classify_coefficients

    for z_init in (0.0, 3.0):
        assert classify(bw(A, beta, gamma, n), z_init) == classify_coefficients(A, beta, gamma, n, z_init)


def test_classify_coefficients_takes_the_benchmark_oscillator_and_says_why_no_class():
    """The Bouc–Wen benchmark's z equation (docs/benchmark.md) in the seed's form: A = α = 5e4 N/m,
    β = βγ = 800 /m, γ = βδ = −1100 /m, n = 1, which BoucWenParams would refuse (α is not in (0, 1))."""
    from piezod.model.stability import classify_coefficients

    r = classify_coefficients(5e4, 800.0, -1100.0, 1.0)
    assert r.bw_class is None and r.bound is None and r.z0 is None
    assert r.z1 is None  # γ − β = −1900 < 0 too
    assert "beta + gamma = -300" in r.reason and "class I needs" in r.reason
    big = classify_coefficients(5e4, 1100.0, 800.0, 1.0)  # the same sizes with the signs of class I
    assert big.bw_class == "I" and big.bound == pytest.approx(5e4 / 1900.0)


def test_classify_coefficients_on_the_class_boundaries_and_bad_input():
    from piezod.model.stability import classify_coefficients

    r = classify_coefficients(1.0, 0.5, -0.5, 1.0)  # β + γ = 0: no z0, and not class I
    assert r.bw_class is None and r.z0 is None and "beta + gamma = 0" in r.reason
    assert classify_coefficients(1.0, 0.5, 0.5, 1.0).z1 is None  # γ = β
    for bad in [(1.0, 0.1, 0.1, 0.0), (math.nan, 0.1, 0.1, 1.0), (1.0, math.inf, 0.1, 1.0)]:
        with pytest.raises(ValueError):
            classify_coefficients(*bad)
