"""The driver contract (piezod/driver.py): lifecycle enforcement, closed results, registry."""

import math

import pytest

from piezod.driver import (
    OK,
    DriverNotFoundError,
    LifecycleError,
    Reason,
    State,
    Status,
    UnsupportedError,
    available_drivers,
    create_driver,
    driver_class,
    error,
)
from piezod.testing import RecordingDriver


def recording() -> RecordingDriver:
    """A driver whose output_v lists every voltage that reached the 'hardware'."""
    return RecordingDriver(voltage_range_v=(-5.0, 5.0), max_tick_rate_hz=1e4, safe_voltage_v=0.5, position_nm=1.0)


def test_write_before_start_is_refused_and_touches_nothing():
    d = recording()
    assert d.write(0.0, 1e-4, 1.0) is error(Reason.NOT_STARTED)
    d.open({})
    r = d.write(0.0, 1e-4, 1.0)
    assert r.status is Status.ERROR and r.reason is Reason.NOT_STARTED
    assert d.output_v == []


def test_lifecycle_order_is_enforced():
    d = recording()
    with pytest.raises(LifecycleError, match="start\\(\\) needs state open"):
        d.start()
    d.open({})
    with pytest.raises(LifecycleError):
        d.open({})
    d.start()
    assert d.write(0.0, 1e-4, 2.0) is OK
    d.stop()
    assert d.state is State.OPEN
    assert d.output_v == [2.0, 0.5]  # stop drives the declared safe output
    assert d.write(1e-4, 1e-4, 2.0).reason is Reason.NOT_STARTED


def test_close_stops_first():
    d = recording()
    d.open({})
    d.start()
    d.close()
    assert d.state is State.CLOSED and d.output_v == [0.5]
    d.close()  # harmless twice


@pytest.mark.parametrize(("voltage", "reason"), [(math.nan, Reason.NON_FINITE_OUTPUT),
                                                 (math.inf, Reason.NON_FINITE_OUTPUT),
                                                 (5.01, Reason.OUTPUT_OUT_OF_RANGE),
                                                 (-7.0, Reason.OUTPUT_OUT_OF_RANGE)])
def test_write_refuses_what_the_hardware_must_never_see(voltage, reason):
    d = recording()
    d.open({})
    d.start()
    assert d.write(0.0, 1e-4, voltage) is error(reason)
    assert d.output_v == []


def test_results_are_interned():
    assert error(Reason.SENSOR_DROPOUT) is error(Reason.SENSOR_DROPOUT)
    assert OK.ok and not error(Reason.SENSOR_DROPOUT).ok
    assert str(error(Reason.SENSOR_DROPOUT)) == "error: sensor_dropout"


def test_undeclared_capabilities_raise():
    d = recording()
    d.open({})
    with pytest.raises(UnsupportedError):
        d.wait_tick()
    with pytest.raises(UnsupportedError):
        d.sweep([1.0], 1.0)


def test_registry_lists_the_sim_driver():
    assert "sim" in available_drivers()
    assert driver_class("sim").name == "sim"


def test_unknown_driver_lists_the_installed_ones():
    with pytest.raises(DriverNotFoundError, match=r"unknown driver 'nidaq-x'; installed drivers: .*sim"):
        create_driver("nidaq-x")
