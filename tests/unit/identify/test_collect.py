"""The collect policy (piezod.identify.collect) on the simulated rig."""

import math

import pytest

from piezod.driver import State
from piezod.identify.collect import CollectError, check_settings, collect
from piezod.identify.data import excitation
from piezod_sim import SimDriver

TAU_S = 40.0 / (math.pi * 215e3)  # the sim's base mode: tau = Q/(pi f0), Q 40 at 215 kHz


class NoExcitationSim(SimDriver):
    """The simulated rig, declaring no excitation frequency (as a driver with no resonant drive)."""

    @property
    def excitation_hz(self):
        return None


def opened(cls=SimDriver):
    d = cls()
    d.open({"sensor": {"seed": 0}})
    return d


def test_collect_measures_the_lag_and_records_the_settings():
    with opened() as d:
        c = collect(d, cycles=1, points=100, provenance={"driver": "sim"})
    assert list(c.settings)[:1] == ["driver"]
    assert c.settings["lag_s"] == pytest.approx(TAU_S, rel=0.05) and c.settings["q"] == pytest.approx(40, rel=0.05)
    assert c.settings["delay_s"] == pytest.approx(2e-5)  # 2 samples of the 100 kHz sensor
    assert c.settings["samples"] == c.t_s.size == excitation(-10.0, 10.0, 1, 100).size
    assert c.t_s[0] == 0.0 and c.duration_s == pytest.approx((c.t_s.size - 1) / 1000.0)


def test_a_driver_without_an_excitation_frequency_skips_the_lag_sweep():
    with opened(NoExcitationSim) as d:
        c = collect(d, cycles=1, points=100)
    assert "lag_s" not in c.settings and "base_mode_hz" not in c.settings
    assert c.t_s.size == c.settings["samples"] > 100


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"range_v": (-20.0, 10.0)}, "range -20:10 V is outside the driver's (-10.0, 10.0) V"),
    ({"cycles": 0}, "cycles = 0: needs cycles >= 1"),
    ({"points": 10}, "points = 10: needs points >= 50"),
])
def test_settings_out_of_their_domain_are_named(kwargs, needle):
    with opened() as d:
        args = {"range_v": None, "cycles": 2, "points": 1000} | kwargs
        with pytest.raises(CollectError, match=needle.replace("(", r"\(").replace(")", r"\)")):
            check_settings(d, **args)


def test_collect_arms_an_opened_driver_and_leaves_closing_to_the_caller():
    d = opened()
    c = collect(d, cycles=1, points=60, sweep=False)
    assert d.state is State.STARTED and "lag_s" not in c.settings
    d.close()
    assert d.state is State.CLOSED and d.voltage_v == d.capabilities.safe_voltage_v
