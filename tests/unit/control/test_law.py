"""Seed eq. (6)–(7) and docs/science.md#the-control-law-and-its-misprint: with the correct g the
error obeys ė = −λe; with the printed (misprinted) g it does not."""

import math

import numpy as np
import pytest

from piezod.control.law import fl_rate, g_correct, g_printed
from piezod.model import BoucWenParams, step_z
from piezod.model.profile import load_profile

LAB = load_profile("lab-plate").params


def closed_loop_error(p: BoucWenParams, g, lam=2000.0, e0=20.0, t_end=2e-3, dt=1e-7):
    """Integrate eq. (1) under u = (ẏ_m − λe)/g with z known (the law's own assumption).

    y_m(t) = 50 sin(2π 100 t) nm; the plant starts e0 above it. Returns t, e(t).
    """
    steps = int(t_end / dt)
    z = 0.0
    x = e0 / (p.alpha * p.k)  # with z = 0: y(0) = e0 = e(0), since y_m(0) = 0
    y = p.alpha * p.k * x
    ts = np.arange(steps + 1) * dt
    es = np.empty(steps + 1)
    for i, t in enumerate(ts):
        ym = 50.0 * math.sin(2 * math.pi * 100 * t)
        ym_rate = 50.0 * 2 * math.pi * 100 * math.cos(2 * math.pi * 100 * t)
        e = y - ym
        es[i] = e
        if i == steps:
            break
        u = fl_rate(p, z, e, ym_rate, lam, g)
        u = max(-1e6, min(1e6, u))
        dx = u * dt
        z = step_z(p, z, dx)
        x += dx
        y = p.alpha * p.k * x + (1 - p.alpha) * p.D * p.k * z
    return ts, es


def test_correct_g_gives_exponential_decay_eq7():
    ts, es = closed_loop_error(LAB, g_correct)
    expected = es[0] * np.exp(-2000.0 * ts)
    # ė = −λe up to the O(dt) error of the explicit integration above
    assert np.max(np.abs(es - expected)) < 0.01 * abs(es[0])


def test_printed_g_does_not_decay_as_eq7_says():
    ts, es = closed_loop_error(LAB, g_printed)
    expected = es[0] * np.exp(-2000.0 * ts)
    assert np.max(np.abs(es - expected)) > 0.5 * abs(es[0])


def test_g_is_positive_and_bounded_in_class_one():
    # docs/science.md#the-control-law-and-its-misprint: αk ≤ g ≤ αk + 2(1−α)kAβ/(β+γ) for |z| ≤ z0
    p = LAB
    upper = p.alpha * p.k + 2 * (1 - p.alpha) * p.k * p.A * p.beta / (p.beta + p.gamma)
    for z in np.linspace(-p.z0, p.z0, 41):
        for s in (1.0, -1.0):
            assert p.alpha * p.k - 1e-12 <= g_correct(p, z, s) <= upper + 1e-12


def test_printed_g_has_the_wrong_sign():
    assert g_printed(LAB, 0.0, 1.0) < 0 < g_correct(LAB, 0.0, 1.0)


@pytest.mark.parametrize("e", [5.0, -5.0])
def test_branch_follows_ym_rate_minus_lambda_e(e):
    # sgn(u) = sgn(ẏ_m − λe) because g > 0
    u = fl_rate(LAB, 1.0, e, 0.0, 1000.0)
    assert math.copysign(1.0, u) == -math.copysign(1.0, e)
