"""The pieces of the dynamic identification (piezod/identify/linear.py, dynamic.py), each against
an independent reference."""

import math

import numpy as np
import pytest
from scipy.signal import cont2discrete, lfilter

from piezod.identify.dynamic import _slow, slow_factor, spectral_noise_floor_nm, warmup_index
from piezod.identify.linear import FrfFitter, branch_matrices, filter_rows, frequency_response
from piezod.model.dynamic import StageMode, discretize, filter_zoh

DT = 5e-5
MODES = (StageMode(1800.0, 0.02, 0.8), StageMode(5200.0, 0.05, 0.2))


@pytest.mark.parametrize("lag_s", [0.0, 2e-5])
@pytest.mark.parametrize("delay_s", [0.0, 1.35 * DT, 3 * DT])
def test_the_structured_filter_is_the_model_s_zoh_filter(lag_s, delay_s):
    """The identification's O(n) filter (lag state driving uncoupled 2×2 mode blocks) against the
    model's dense one (piezod.model.dynamic.filter_zoh): equal to rounding."""
    u = np.cumsum(np.random.default_rng(1).normal(size=4000))
    ref = filter_zoh(discretize(DT, lag_s, delay_s=delay_s, modes=MODES), u)
    row = np.array([[delay_s, lag_s, 1800.0, 0.02, 5200.0, 0.05, 0.8, 0.2]])
    out = np.empty((1, u.size))
    filter_rows(*branch_matrices(DT, row, 2), np.zeros(1, dtype=np.int64), u[None, :], out)
    assert np.max(np.abs(out[0] - ref)) <= 1e-12 * np.max(np.abs(ref))


def test_the_frequency_response_of_a_linear_stage_is_its_g_with_the_hold():
    """No hysteresis: y = 𝓛[x] exactly (scipy's ZOH of each branch, a sample late as the hold
    says), white-noise drive. H(f) must be G(j2πf)·(e^{jωT} − 1)/(jωT) within the estimate's error."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=60_000)
    y = np.zeros_like(x)
    for m in MODES:
        w = m.omega_rad_s
        b, a, _ = cont2discrete(([m.residue * w * w], [1.0, 2 * m.damping_ratio * w, w * w]), DT, method="zoh")
        y += lfilter(np.ravel(b), a, np.concatenate([x[1:], [0.0]]))  # reading k responds to x_k held before it
    frf = frequency_response(x, y, DT)
    w = 2 * np.pi * frf.f_hz
    G = sum(m.residue * m.omega_rad_s**2 / (m.omega_rad_s**2 - w**2 + 2j * m.damping_ratio * m.omega_rad_s * w)
            for m in MODES)
    hold = (np.exp(1j * w * DT) - 1) / (1j * w * DT)
    band = (frf.f_hz > 200) & (frf.f_hz < 8000)
    rel = np.abs(frf.h[band] / (G[band] * hold[band]) - 1)
    assert np.median(rel) < 0.02 and frf.coherence[band].min() > 0.9


def test_the_modal_fit_finds_the_modes_and_the_latency_of_a_linear_stage():
    rng = np.random.default_rng(4)
    x = rng.normal(size=40_000)
    L = 2.25 * DT
    y = filter_zoh(discretize(DT, 1e-5, delay_s=L, modes=MODES), x) + rng.normal(0, 0.01, x.size)
    fitter = FrfFitter(frequency_response(x, y, DT), delay_range_s=(0, 8 * DT), lag_range_s=(0, 10 * DT),
                       f_range_hz=(10.0, 9000.0), zeta_range=(1e-3, 1.0))
    part = fitter.fit(2).part
    assert part.freqs_hz == pytest.approx([1800.0, 5200.0], rel=0.005)
    assert part.residues == pytest.approx([0.8, 0.2], abs=0.02)
    assert part.delay_s + part.lag_s == pytest.approx(L + 1e-5, abs=0.2 * DT)


def test_the_spectral_noise_floor_is_not_fooled_by_a_misfit_in_a_band():
    """White noise of 0.5 nm plus a 3 nm sine (a model error concentrated at one frequency): the
    residual's RMS is 2.2 nm, the median spectral level still says 0.5 nm."""
    rng = np.random.default_rng(5)
    t = np.arange(40_000) * DT
    r = rng.normal(0, 0.5, t.size) + 3.0 * np.sin(2 * np.pi * 2400 * t)
    assert math.sqrt(np.mean(r**2)) > 2.0
    assert spectral_noise_floor_nm(r, DT) == pytest.approx(0.5, rel=0.05)


def test_the_slow_record_keeps_a_staircase_monotone_between_its_levels():
    """The swarm's slow record: a staircase stays monotone across each step (no invented loops),
    the levels are kept, and D keeps the band below a quarter of the lowest mode."""
    steps = np.repeat([0.0, 3.0, -2.0, 5.0], 400)
    s = _slow(steps, 20)
    for a, b in ((0, 20), (20, 40), (40, 60)):
        d = np.diff(s[a:b])
        assert np.all(d >= -1e-12) or np.all(d <= 1e-12)
    assert s[5] == pytest.approx(0.0) and s[-5] == pytest.approx(5.0)
    D = slow_factor(DT, 1800.0, 40_000)
    assert 0.4 / (D * DT) <= 0.25 * 1800.0 * 1.001 and 40_000 // D >= 2000


def test_the_warm_up_uses_quantiles_not_the_extremes():
    """A noise record reaches its very extremes late; its 2 % quantiles early."""
    rng = np.random.default_rng(6)
    x = rng.normal(size=10_000)
    x[9_990] = 10.0  # the maximum, at the end
    k = warmup_index(x)
    assert k < 1_000
