"""The NI-DAQmx driver against a FakeTask at the nidaqmx boundary (tests/fakes/nidaqmx): the
driver's code path is the one that runs on hardware."""

import importlib
import sys
from pathlib import Path

import numpy as np
import pytest

from piezod.driver import DriverConfigError, Reason, Status, UnsupportedError, describe_drivers

FAKES = str(Path(__file__).resolve().parents[1] / "fakes")


@pytest.fixture
def fake_ni(monkeypatch):
    monkeypatch.syspath_prepend(FAKES)
    for name in [m for m in sys.modules if m == "nidaqmx" or m.startswith("nidaqmx.")]:
        monkeypatch.delitem(sys.modules, name)
    ni = importlib.import_module("nidaqmx")
    ni.CALLS.clear()
    ni.PLATE = None
    ni.LATE_AT.clear()
    yield ni
    for name in [m for m in sys.modules if m == "nidaqmx" or m.startswith("nidaqmx.")]:
        sys.modules.pop(name, None)


def driver(**config):
    from piezod_nidaqmx import NidaqmxDriver

    d = NidaqmxDriver()
    d.open({"rate_hz": 2000.0, **config})
    return d


def test_channels_limits_and_timing_are_set_in_the_tasks(fake_ni):
    d = driver(ao_scale=0.5, ao_offset_v=1.0, ao_limits_v=[-5.0, 7.0])
    calls = fake_ni.CALLS
    ai = next(c for c in calls if c[1] == "add_ai_voltage_chan")
    ao = next(c for c in calls if c[1] == "add_ao_voltage_chan")
    assert ai[2] == "Dev1/ai0" and ai[5] == fake_ni.constants.TerminalConfiguration.DIFF
    assert ao[2:5] == ("Dev1/ao0", -5.0, 7.0)  # the AO limits live in the task
    timing = [c for c in calls if c[1] == "cfg_samp_clk_timing"]
    hwtsp = fake_ni.constants.AcquisitionType.HW_TIMED_SINGLE_POINT
    assert [(c[2], c[4]) for c in timing] == [(2000.0, hwtsp), (2000.0, hwtsp)]
    assert timing[1][3] == "/Dev1/ai/SampleClock"  # AO clocked by the AI sample clock
    assert d.capabilities.hardware_clock and d.voltage_v == 0.0
    with pytest.raises(fake_ni.errors.DaqError, match="-200561"):
        d._ao.write(7.5)  # beyond the task's limits: the hardware itself refuses


def test_the_loop_is_paced_by_the_sample_clock_and_values_are_scaled(fake_ni):
    d = driver(nm_per_v=100.0, ao_scale=1.0)
    d.start()
    times = [d.wait_tick() for _ in range(4)]
    assert times == [0.0, 0.0005, 0.001, 0.0015]  # k / rate: the DAQ's clock, not the wall's
    assert d.read(times[-1], 5e-4).ok
    assert abs(d.position_nm) < 2.0  # at 0 V the plate sits at 0 nm, 0.3 nm noise
    assert d.write(0.0, 5e-4, 5.0).ok
    d.wait_tick()
    d.read(0.002, 5e-4)
    expected = load_lab_plate_first_loading(5.0)
    assert d.position_nm == pytest.approx(expected, abs=2.0)
    d.close()
    assert fake_ni.PLATE.x == 0.0  # stop() wrote the safe output


def load_lab_plate_first_loading(v):
    from piezod.model import simulate
    from piezod.model.profile import load_profile

    return simulate(load_profile("lab-plate").params, [0.0, v]).y_nm[-1]


def test_a_late_sample_is_a_fault_carrying_ni_text(fake_ni):
    d = driver()
    fake_ni.LATE_AT.add(2)
    d.start()
    for _ in range(2):
        d.wait_tick()
        assert d.read(0.0, 5e-4).ok
    d.wait_tick()
    r = d.read(0.0, 5e-4)
    assert r.status is Status.FAULT and r.reason is Reason.DEVICE_FAULT
    assert "-209802" in d.last_error and "missed sample clocks" in d.last_error


def test_a_missing_device_is_named_with_the_present_ones(fake_ni, monkeypatch):
    monkeypatch.setenv("FAKE_NIDAQMX_DEVICES", "PXI1Slot2,cDAQ1")
    with pytest.raises(DriverConfigError, match=r"device: 'Dev1' not found; devices on this host: PXI1Slot2, cDAQ1"):
        driver()


def test_config_errors_name_the_field(fake_ni):
    with pytest.raises(DriverConfigError, match="voltage_range_v"):
        driver(voltage_range_v=[-10, 10], ao_scale=2.0)  # ±20 V at the pin: beyond ao_limits_v


def test_acquire_is_one_buffered_clock_for_ao_and_ai(fake_ni):
    d = driver()
    d.start()
    wave = 5.0 * np.sin(np.linspace(0, 2 * np.pi, 500))
    block = d.acquire(wave, 1000.0)
    assert block.position_nm.shape == (500,)
    assert ("piezod-acq-ao", "cfg_dig_edge_start_trig", "/Dev1/ai/StartTrigger") in fake_ni.CALLS
    from piezod.model import simulate
    from piezod.model.profile import load_profile

    model = simulate(load_profile("lab-plate").params, wave).y_nm
    assert np.sqrt(np.mean((block.position_nm - model) ** 2)) < 1.0
    with pytest.raises(UnsupportedError):
        d.sweep([1e5], 1.0)


def test_without_nidaqmx_the_registry_lists_sim_and_explains(monkeypatch):
    monkeypatch.setitem(sys.modules, "nidaqmx", None)  # import nidaqmx → ImportError
    states = describe_drivers()
    assert states["sim"] == "available"
    assert states["nidaqmx"].startswith("unavailable: nidaqmx is not installed: pip install 'piezod[nidaqmx]'")
    from piezod_nidaqmx import NidaqmxDriver

    with pytest.raises(DriverConfigError, match="pip install"):
        NidaqmxDriver().open({})


def test_hil_check_passes_on_the_fake_device(tmp_path):
    import subprocess

    cfg = tmp_path / "x.yaml"
    cfg.write_text("driver: nidaqmx\ndriver_config: {rate_hz: 2000.0, nm_per_v: 100.0}\nrate_hz: 2000\n")
    script = Path(__file__).resolve().parents[2] / "tools" / "hil_check.py"
    r = subprocess.run([sys.executable, str(script), "--config", str(cfg)], capture_output=True, text=True,
                       timeout=120, env={**__import__("os").environ, "PYTHONPATH": FAKES})
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("[PASS]") == 5 and "all steps passed" in r.stdout
    bad = subprocess.run([sys.executable, str(script), "--config", str(cfg)], capture_output=True, text=True,
                         timeout=120, env={**__import__("os").environ, "PYTHONPATH": FAKES,
                                           "FAKE_NIDAQMX_DEVICES": "Dev7"})
    assert bad.returncode == 1 and "[FAIL] device found" in bad.stdout and "Dev7" in bad.stdout
