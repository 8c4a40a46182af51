"""Rigs for closed-loop tests: the simulated plate, configured per test, and its exact profile."""

import dataclasses
import math

import pytest

from piezod.model.profile import Dynamics, load_profile
from piezod_sim import SimDriver
from piezod_sim.config import DEFAULT_MODES

BASE = DEFAULT_MODES[0]
TAU_S = BASE.q / (math.pi * BASE.frequency_hz)  # the base mode's envelope time constant, 59.2 µs


class TrueSimDriver(SimDriver):
    """The simulated rig, also keeping the noise-free value behind every reading (for tests)."""

    def _read(self, t, dt):
        r = super()._read(t, dt)
        self.true_log.append(self.true_position_nm)
        return r


def rig(static=False, noise=0.0, latency=2, resolution=0.0, seed=0, twin="sim-twin", base_only=False):
    """A started sim driver. static: one overdamped-fast mode (τ ≈ 1 µs), i.e. the seed's static
    hysteresis; base_only: just the 215 kHz mode; else the default three modes."""
    cfg = {"profile": twin, "sensor": {"noise_rms_nm": noise, "latency_samples": latency,
                                       "resolution_nm": resolution, "seed": seed}}
    if static:
        cfg["modes"] = [{"frequency_hz": 215e3, "q": 0.6, "gain": 1.0}]
    elif base_only:
        cfg["modes"] = [BASE.model_dump()]
    d = TrueSimDriver()
    d.true_log = []
    d.open(cfg)
    d.start()
    return d


def exact_profile(static=False, latency=2, twin="sim-twin"):
    """The twin's own profile with the dynamics the controller should know: the exact model."""
    p = load_profile(twin)
    if static:
        return dataclasses.replace(p, dynamics=Dynamics(lag_s=0.0, delay_s=latency * 1e-5))
    return dataclasses.replace(p, dynamics=Dynamics(lag_s=TAU_S, delay_s=latency * 1e-5))


@pytest.fixture
def make_rig():
    return rig


@pytest.fixture
def make_exact_profile():
    return exact_profile
