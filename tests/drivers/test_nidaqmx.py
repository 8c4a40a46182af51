"""The NI-DAQmx driver against the fake nidaqmx package at its boundary (tests/fakes/nidaqmx, held
to the real package by test_nidaqmx_conformance.py): the driver's code path is the one that runs on
hardware."""

import sys
from pathlib import Path

import numpy as np
import pytest

from piezod.driver import DriverConfigError, Reason, Status, UnsupportedError, describe_drivers
from piezod.testing import tied_run

DT = 5e-4  # one tick at the tests' 2 kHz [s]
# the command reaches the pin as 0.5 · x + 1 V: the safe 1 V command is 1.5 V at the pin
SCALED = {"ao_scale": 0.5, "ao_offset_v": 1.0, "ao_limits_v": [-5.0, 7.0], "safe_voltage_v": 1.0}
SAFE_PIN_V = 1.5

FAKES = str(Path(__file__).resolve().parents[1] / "fakes")


def driver(**config):
    from piezod_nidaqmx import NidaqmxDriver

    d = NidaqmxDriver()
    d.open({"rate_hz": 2000.0, **config})
    return d


def ticks(d, now, n, t0=0.0, dt=DT, voltage_v=0.0):
    """n loop ticks (read, then write) from tick time t0, the hardware's clock moving with them;
    returns the next tick's time [s]."""
    base = now[0] - t0
    for k in range(n):
        t = t0 + k * dt
        now[0] = base + t
        assert d.read(t, DT).ok, d.last_error
        assert d.write(t, DT, voltage_v).ok, d.last_error
    now[0] = base + t0 + n * dt
    return t0 + n * dt


def calls(ni, task, action):
    return [c for c in ni.CALLS if c[0] == task and c[1] == action]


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
    assert fake_ni.plate().x == 0.0  # stop() wrote the safe output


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


@pytest.mark.serial  # hil_check times the loop (late reads, tick p99): alone on the machine
def test_hil_check_passes_on_the_fake_device(tmp_path):
    cfg = tmp_path / "x.yaml"
    cfg.write_text("driver: nidaqmx\ndriver_config: {rate_hz: 2000.0, nm_per_v: 100.0}\nrate_hz: 2000\n")
    script = Path(__file__).resolve().parents[2] / "tools" / "hil_check.py"
    r = tied_run([sys.executable, str(script), "--config", str(cfg)], capture_output=True, text=True,
                 timeout=120, env={**__import__("os").environ, "PYTHONPATH": FAKES})
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("[PASS]") == 7 and "all steps passed" in r.stdout
    assert "[PASS] NI-DAQmx runtime: version 25.5.0; 1 device(s)" in r.stdout
    assert "Dev1 (PCIe-6363): hardware-timed single point yes; AO watchdog expiration states yes" in r.stdout
    # before anything touches an output: the configured device must be there and able to do what is asked
    bad = tied_run([sys.executable, str(script), "--config", str(cfg)], capture_output=True, text=True,
                   timeout=120, env={**__import__("os").environ, "PYTHONPATH": FAKES,
                                     "FAKE_NIDAQMX_DEVICES": "Dev7"})
    assert bad.returncode == 1
    assert "[FAIL] configured device: device 'Dev1' not found; devices on this host: Dev7" in bad.stdout
    assert "device found" not in bad.stdout  # nothing was opened
    slow = tied_run([sys.executable, str(script), "--config", str(cfg)], capture_output=True, text=True,
                    timeout=120, env={**__import__("os").environ, "PYTHONPATH": FAKES,
                                      "FAKE_NIDAQMX_NO_HWTSP": "Dev1"})
    assert slow.returncode == 1
    assert ("[FAIL] configured device: timing: hw_single_point, but Dev1 has no hardware-timed single point: "
            "set timing: on_demand") in slow.stdout
    # a stage's axis, checked on its own channels (ao1/ai1 of the device the stage shares)
    xy = tmp_path / "xy.yaml"
    xy.write_text(STAGE_YAML)
    r = tied_run([sys.executable, str(script), "--config", str(xy), "--axis", "y"], capture_output=True, text=True,
                 timeout=120, env={**__import__("os").environ, "PYTHONPATH": FAKES})
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("[PASS]") == 7 and "all steps passed" in r.stdout


STAGE_YAML = ("stage: xy\ndriver: nidaqmx\nrate_hz: 2000\naxes:\n"
              "  x: {driver_config: {rate_hz: 2000.0, ao_channel: ao0, ai_channel: ai0}}\n"
              "  y: {driver_config: {rate_hz: 2000.0, ao_channel: ao1, ai_channel: ai1}}\n")


@pytest.mark.parametrize(("axis", "message"), [
    (None, "a stage of axes x, y: name the one to check with --axis"),
    ("z", "--axis: 'z' is not an axis of this file (x, y)")])
def test_hil_check_on_a_stage_needs_one_of_its_axes_and_touches_nothing_without(tmp_path, axis, message):
    xy = tmp_path / "xy.yaml"
    xy.write_text(STAGE_YAML)
    script = Path(__file__).resolve().parents[2] / "tools" / "hil_check.py"
    r = tied_run([sys.executable, str(script), "--config", str(xy), *(["--axis", axis] if axis else [])],
                 capture_output=True, text=True, timeout=120, env={**__import__("os").environ, "PYTHONPATH": FAKES})
    assert r.returncode == 2
    assert r.stderr.strip() == f"hil_check: error: {xy}: {message}"
    assert "[PASS]" not in r.stdout and "[FAIL]" not in r.stdout


# -- the package without the NI-DAQmx runtime -------------------------------------------------------
RUNTIME_MESSAGE = "nidaqmx package installed, NI-DAQmx runtime not found: install NI-DAQmx from ni.com"


def test_without_the_runtime_availability_and_the_registry_say_what_to_install(fake_ni, monkeypatch):
    from piezod_nidaqmx import NidaqmxDriver

    assert NidaqmxDriver.availability() is None and describe_drivers()["nidaqmx"] == "available"
    monkeypatch.setenv("FAKE_NIDAQMX_NO_RUNTIME", "1")  # System(), Task(), WatchdogTask(): DaqNotFoundError
    assert NidaqmxDriver.availability() == RUNTIME_MESSAGE
    assert describe_drivers()["nidaqmx"] == f"unavailable: {RUNTIME_MESSAGE}"


def test_without_the_runtime_open_fails_with_the_runtime_message_before_any_task(fake_ni, monkeypatch):
    monkeypatch.setenv("FAKE_NIDAQMX_NO_RUNTIME", "1")
    with pytest.raises(DriverConfigError) as info:
        driver()
    assert str(info.value) == f"nidaqmx driver: {RUNTIME_MESSAGE}"
    assert not [c for c in fake_ni.CALLS if c[1] in ("Task", "WatchdogTask")]
    with pytest.raises(DriverConfigError, match="rate_hz"):  # a config error is still named first
        driver(rate_hz=-1.0)


def test_a_platform_ni_daqmx_does_not_run_on_is_named_with_nis_text(fake_ni, monkeypatch):
    from piezod_nidaqmx import NidaqmxDriver

    def unsupported():
        raise fake_ni.errors.DaqNotSupportedError("NI-DAQmx Python is not supported on this platform: darwin.")

    monkeypatch.setattr(fake_ni.system.System, "local", staticmethod(unsupported))
    assert NidaqmxDriver.availability() == ("nidaqmx package installed, but NI-DAQmx does not run on this "
                                            "platform: NI-DAQmx Python is not supported on this platform: darwin.")
    with pytest.raises(DriverConfigError, match="does not run on this platform"):
        driver()


def test_acquire_reads_with_the_configured_ai_terminal_as_the_loop_does(fake_ni):
    d = driver(ai_terminal="rse")
    d.start()
    d.acquire(np.zeros(50), 1000.0)
    terminals = {c[0]: c[5] for c in fake_ni.CALLS if c[1] == "add_ai_voltage_chan"}
    rse = fake_ni.constants.TerminalConfiguration.RSE
    assert terminals == {"piezod-ai-Dev1": rse, "piezod-acq-ai": rse}


def test_hardware_timed_single_point_on_a_device_without_it_is_nis_refusal(fake_ni, monkeypatch):
    monkeypatch.setenv("FAKE_NIDAQMX_NO_HWTSP", "Dev1")
    with pytest.raises(DriverConfigError, match=r"(?s)DAQmx_SampQuant_SampMode.*HW_TIMED_SINGLE_POINT.*-200077"):
        driver()
    driver(timing="on_demand").close()


# -- what tools/hil_check.py reads before it touches an output -------------------------------------------
def test_the_survey_lists_every_device_with_single_point_and_ao_watchdog_without_touching_an_output(
        fake_ni, monkeypatch):
    from piezod_nidaqmx.survey import survey

    monkeypatch.setenv("FAKE_NIDAQMX_DEVICES", "Dev1,Dev2,cDAQ1,cDAQ1Mod1")
    monkeypatch.setenv("FAKE_NIDAQMX_NO_AO_WATCHDOG", "Dev1")  # an X Series board: a timer for DIO only
    monkeypatch.setenv("FAKE_NIDAQMX_NO_WATCHDOG", "Dev2")
    monkeypatch.setenv("FAKE_NIDAQMX_NO_HWTSP", "Dev2")
    host = survey({**SCALED, "device": "cDAQ1", "ao_channel": "cDAQ1Mod1/ao0", "ai_channel": "cDAQ1Mod1/ai0"})
    assert host.runtime_problem is None and host.driver_version == "25.5.0"
    got = {d.name: (d.hw_single_point, d.ao_watchdog, d.analog_io) for d in host.devices}
    assert got == {"Dev1": (True, False, True), "Dev2": (False, False, True), "cDAQ1": (None, None, False),
                   "cDAQ1Mod1": (True, True, True)}
    assert "-200452" in host.device("Dev1").line() and "-200662" in host.device("Dev2").line()
    assert host.device("cDAQ1").line() == "cDAQ1 (cDAQ-9189): no analog I/O of its own"
    # the module's watchdog is its chassis's, probed with the configured safe voltage at the pin
    probe = [c for c in fake_ni.CALLS if c[1] == "cfg_watchdog_ao_expir_states"]
    assert (probe[-1][0], probe[-1][2][0][:2]) == ("piezod-wd-cDAQ1", ("cDAQ1Mod1/ao0", SAFE_PIN_V))
    # nothing started, nothing written, every watchdog task it made closed
    assert not [c for c in fake_ni.CALLS if c[1] in ("start", "Task", "write_buffer")]
    assert fake_ni.AO_PINS == {} and not fake_ni.system.watchdog.TIMERS
    made = [c[0] for c in fake_ni.CALLS if c[1] == "WatchdogTask"]
    assert made and made == [c[0] for c in fake_ni.CALLS if c[1] == "close"]


def test_the_survey_without_the_runtime_is_the_runtime_message(fake_ni, monkeypatch):
    from piezod_nidaqmx.survey import survey

    monkeypatch.setenv("FAKE_NIDAQMX_NO_RUNTIME", "1")
    host = survey({})
    assert host.runtime_problem == RUNTIME_MESSAGE and host.devices == ()


# -- the hardware watchdog -------------------------------------------------------------------------
WD = "piezod-wd-Dev1"


def test_the_watchdog_is_armed_with_the_safe_voltage_at_the_pin(fake_ni, now):
    d = driver(**SCALED, watchdog={"enabled": True, "timeout_s": 0.05})
    assert (WD, "WatchdogTask", "Dev1", 0.05) in fake_ni.CALLS
    (cfg,) = calls(fake_ni, WD, "cfg_watchdog_ao_expir_states")
    assert cfg[2] == (("Dev1/ao0", SAFE_PIN_V, fake_ni.constants.WatchdogAOExpirState.VOLTAGE),)
    assert d.capabilities.hardware_watchdog and d.capabilities.watchdog_timeout_s == 0.05
    assert "armed on Dev1" in d.watchdog_note
    d.start()
    now[0] += 5.0  # the loop process sets up between start() and its first tick: nothing runs yet
    assert not calls(fake_ni, WD, "start")
    d.wait_tick()
    # the timer starts first (a cDAQ chassis requires it), then the tasks, and it is still fresh
    assert [c[0] for c in fake_ni.CALLS if c[1] == "start"] == [WD, "piezod-ao-Dev1", "piezod-ai-Dev1"]
    assert d.read(0.0, DT).ok and d.write(0.0, DT, 2.0).ok
    d.stop()  # the output is safe: the timer is disarmed, however long the driver stays open
    assert calls(fake_ni, WD, "stop")
    now[0] += 5.0
    assert fake_ni.ao_pin_v("Dev1/ao0") == SAFE_PIN_V and d.read(0.0, DT).ok
    assert not [c for c in fake_ni.CALLS if c[1] == "watchdog_expired"]
    d.close()
    assert calls(fake_ni, WD, "close")


def test_the_loop_pets_the_watchdog_every_quarter_timeout_not_every_tick(fake_ni, now):
    d = driver(timing="on_demand", watchdog={"timeout_s": 0.1})
    d.start()
    ticks(d, now, 2000, voltage_v=1.0)  # 1 s at 2 kHz
    assert len(calls(fake_ni, WD, "reset_timer")) == 40  # every 25 ms of tick time: 50 ticks, not 2000 pets
    assert fake_ni.ao_pin_v("Dev1/ao0") == 1.0
    # a loop slower than rate_hz (400 Hz): every 25 ms still, by tick time (50 ticks would be 125 ms)
    fake_ni.CALLS.clear()
    t = ticks(d, now, 400, t0=1.0, dt=2.5e-3, voltage_v=1.0)
    assert len(calls(fake_ni, WD, "reset_timer")) == 40
    # a caller whose tick time stands still: every 50 ticks all the same
    fake_ni.CALLS.clear()
    for _ in range(500):
        now[0] += DT
        assert d.read(t, DT).ok and d.write(t, DT, 1.0).ok, d.last_error
    assert len(calls(fake_ni, WD, "reset_timer")) == 10
    assert not [c for c in fake_ni.CALLS if c[1] == "watchdog_expired"]


def test_a_host_stall_lets_the_daq_go_safe_and_the_next_tick_faults(fake_ni, now):
    d = driver(**SCALED, timing="on_demand", watchdog={"enabled": True, "timeout_s": 0.1})
    d.start()
    t = ticks(d, now, 100, voltage_v=5.0)
    assert fake_ni.ao_pin_v("Dev1/ao0") == 3.5
    now[0] += 0.3  # the host stalls for 300 ms: no read, no write, no pet
    assert fake_ni.ao_pin_v("Dev1/ao0") == SAFE_PIN_V  # the DAQ drove its AO safe by itself
    assert fake_ni.plate().x == SAFE_PIN_V
    t += 0.3  # the real-time clock skips the ticks it missed
    r = d.read(t, DT)
    assert r.status is Status.FAULT and r.reason is Reason.DEVICE_FAULT
    assert d.last_error.startswith("hardware watchdog expired")
    assert "-200644" in d.last_error and "cannot be reset" in d.last_error  # NI's text
    assert d.voltage_v == 1.0  # the output the DAQ holds: the safe one
    # latched until recover(): writes do not touch the device, reads keep saying FAULT, even when
    # the expiration is cleared behind the driver's back (NI MAX, another program)
    assert d.write(t, DT, 5.0).status is Status.FAULT and fake_ni.ao_pin_v("Dev1/ao0") == SAFE_PIN_V
    timer = fake_ni.system.watchdog.TIMERS["Dev1"]
    timer.expired, timer.last_pet_s = False, fake_ni.now_s()  # as clear_expiration() leaves it
    assert d.write(t, DT, 5.0).status is Status.FAULT and fake_ni.ao_pin_v("Dev1/ao0") == SAFE_PIN_V
    assert d.read(t + DT, DT).status is Status.FAULT
    timer.expired = True
    d.close()  # stop clears the expiration: the device is left unlocked, at the safe output
    assert calls(fake_ni, WD, "clear_expiration") and fake_ni.ao_pin_v("Dev1/ao0") == SAFE_PIN_V
    other = fake_ni.Task("another-program")
    other.ao_channels.add_ao_voltage_chan("Dev1/ao0")
    other.write(0.5)
    assert fake_ni.ao_pin_v("Dev1/ao0") == 0.5


def test_stopping_after_an_unseen_expiry_leaves_the_device_unlocked(fake_ni, now):
    d = driver(**SCALED, timing="on_demand")
    d.start()
    ticks(d, now, 10, voltage_v=5.0)
    now[0] += 1.0  # a stall, and then the daemon shuts down without another tick
    d.close()
    assert calls(fake_ni, WD, "clear_expiration") and d.voltage_v == 1.0
    other = fake_ni.Task("another-program")  # the device takes writes again
    other.ao_channels.add_ao_voltage_chan("Dev1/ao0")
    other.write(0.5)
    assert fake_ni.ao_pin_v("Dev1/ao0") == 0.5


def test_recover_clears_the_expiry_and_the_loop_goes_on_on_the_daq_clock(fake_ni, now):
    d = driver(**SCALED, watchdog={"timeout_s": 0.1})  # hardware-timed single point
    d.start()
    for _ in range(10):
        t = d.wait_tick()
        now[0] = 100.0 + t
        assert d.read(t, DT).ok and d.write(t, DT, 5.0).ok
    now[0] += 0.3  # a stall; on the DAQ clock the next tick is the next sample
    t = d.wait_tick()
    assert d.read(t, DT).ok  # the AI still samples; no pet was due yet
    w = d.write(t, DT, 5.0)
    assert w.status is Status.FAULT and w.reason is Reason.DEVICE_FAULT
    assert "hardware watchdog expired" in d.last_error and "-200678" in d.last_error
    assert "Write failed, because the watchdog timer expired" in d.last_error
    assert d.read(d.wait_tick(), DT).status is Status.FAULT
    d.recover()
    assert calls(fake_ni, WD, "clear_expiration") and d.last_error == ""
    t = d.wait_tick()
    assert t == 12 * DT  # tick time goes on from where it was
    now[0] += DT
    assert d.read(t, DT).ok and d.write(t, DT, 2.0).ok
    assert fake_ni.ao_pin_v("Dev1/ao0") == 2.0
    pets = len(calls(fake_ni, WD, "reset_timer"))
    for _ in range(100):
        t = d.wait_tick()
        now[0] += DT
        assert d.read(t, DT).ok and d.write(t, DT, 2.0).ok, d.last_error
    assert len(calls(fake_ni, WD, "reset_timer")) > pets
    assert fake_ni.ao_pin_v("Dev1/ao0") == 2.0


def test_safe_output_after_a_dead_process_clears_the_expiry_and_drives_the_safe_output(fake_ni, now):
    from piezod_nidaqmx import NidaqmxDriver

    cfg = {**SCALED, "timing": "on_demand", "watchdog": {"timeout_s": 0.1}}
    d = driver(**cfg)
    d.start()
    ticks(d, now, 50, voltage_v=5.0)
    del d  # the process dies: nothing stops, closes or pets its tasks
    now[0] += 2.0
    assert fake_ni.ao_pin_v("Dev1/ao0") == SAFE_PIN_V  # its watchdog drove the AO safe, and locked it
    # the operator has since set a safe command of 0 V (1 V at the pin): safe_output must write it
    assert NidaqmxDriver.safe_output({**cfg, "rate_hz": 2000.0, "safe_voltage_v": 0.0}) == 0.0
    assert calls(fake_ni, WD, "clear_expiration")
    assert fake_ni.ao_pin_v("Dev1/ao0") == 1.0
    d = driver(**cfg)  # and the device runs again
    d.start()
    ticks(d, now, 10, voltage_v=2.0)
    assert fake_ni.ao_pin_v("Dev1/ao0") == 2.0


def test_a_new_run_clears_an_expiry_left_by_a_dead_one(fake_ni, now):
    cfg = {**SCALED, "timing": "on_demand"}
    d = driver(**cfg)
    d.start()
    ticks(d, now, 50, voltage_v=5.0)
    del d
    now[0] += 2.0
    d = driver(**cfg)  # open finds the AO locked at its expiration state
    assert d.capabilities.hardware_watchdog
    d.start()
    ticks(d, now, 10, voltage_v=-2.0)
    assert calls(fake_ni, WD, "clear_expiration") and fake_ni.ao_pin_v("Dev1/ao0") == 0.0


@pytest.mark.parametrize(("env", "code"), [("FAKE_NIDAQMX_NO_WATCHDOG", "-200662"),
                                           ("FAKE_NIDAQMX_NO_AO_WATCHDOG", "-200452")])
def test_enabled_true_on_a_device_without_an_ao_watchdog_is_a_config_error(fake_ni, monkeypatch, env, code):
    monkeypatch.setenv("FAKE_NIDAQMX_DEVICES", "Dev1,Dev2")
    monkeypatch.setenv(env, "Dev2")
    with pytest.raises(DriverConfigError, match=rf"(?s)watchdog\.enabled: true, but .*Dev2.*{code}"):
        driver(device="Dev2", watchdog={"enabled": True})
    closed = {c[0] for c in fake_ni.CALLS if c[1] == "close"}
    assert {"piezod-ai-Dev2", "piezod-ao-Dev2"} <= closed  # nothing left reserved
    driver(device="Dev1", watchdog={"enabled": True}).close()  # Dev1 has one


@pytest.mark.parametrize(("env", "code"), [("FAKE_NIDAQMX_NO_WATCHDOG", "-200662"),
                                           ("FAKE_NIDAQMX_NO_AO_WATCHDOG", "-200452")])
def test_auto_on_a_device_without_an_ao_watchdog_runs_without_it_and_says_so(fake_ni, now, monkeypatch, caplog,
                                                                             env, code):
    monkeypatch.setenv(env, "Dev1")
    with caplog.at_level("WARNING", logger="piezod.nidaqmx"):
        d = driver(timing="on_demand")
    assert not d.capabilities.hardware_watchdog and d.capabilities.watchdog_timeout_s is None
    assert d.watchdog_note.startswith("hardware watchdog not armed") and code in d.watchdog_note
    assert any(code in r.getMessage() for r in caplog.records)
    assert {c[0] for c in fake_ni.CALLS if c[1] == "close"} == ({WD} if code == "-200452" else set())
    d.start()
    t = ticks(d, now, 10, voltage_v=2.0)
    now[0] += 5.0
    assert d.read(t, DT).ok and d.write(t, DT, 2.0).ok  # no watchdog, no expiry
    assert not calls(fake_ni, WD, "start") and not calls(fake_ni, WD, "reset_timer")


def test_enabled_false_arms_nothing(fake_ni, now):
    d = driver(timing="on_demand", watchdog={"enabled": False})
    assert not d.capabilities.hardware_watchdog and "off" in d.watchdog_note
    d.start()
    ticks(d, now, 10)
    assert not [c for c in fake_ni.CALLS if c[1] == "WatchdogTask"]


def test_watchdog_config_errors_name_the_field(fake_ni):
    with pytest.raises(DriverConfigError, match=r"watchdog\.enabled"):
        driver(watchdog={"enabled": "maybe"})
    with pytest.raises(DriverConfigError, match=r"watchdog\.timeout_s = 0\.0005 s is under two ticks"):
        driver(watchdog={"timeout_s": 5e-4})  # one tick at 2 kHz: the loop could not pet it
    with pytest.raises(DriverConfigError, match=r"(?s)watchdog:.*-200668"):
        driver(watchdog={"timeout_s": 60.0})  # beyond the timer's counter: NI refuses it


def test_a_cdaq_chassis_owns_the_watchdog_of_its_ao_module(fake_ni, now, monkeypatch):
    monkeypatch.setenv("FAKE_NIDAQMX_DEVICES", "cDAQ1,cDAQ1Mod1,cDAQ1Mod2")
    d = driver(device="cDAQ1", ao_channel="cDAQ1Mod1/ao0", ai_channel="cDAQ1Mod2/ai0", timing="on_demand")
    wd = "piezod-wd-cDAQ1"
    assert (wd, "WatchdogTask", "cDAQ1", 0.1) in fake_ni.CALLS
    assert calls(fake_ni, wd, "cfg_watchdog_ao_expir_states")[0][2][0][:2] == ("cDAQ1Mod1/ao0", 0.0)
    d.start()
    t = ticks(d, now, 10, voltage_v=4.0)
    assert fake_ni.ao_pin_v("cDAQ1Mod1/ao0") == 4.0
    now[0] += 1.0
    assert fake_ni.ao_pin_v("cDAQ1Mod1/ao0") == 0.0
    assert d.write(t, DT, 4.0).status is Status.FAULT and "hardware watchdog expired" in d.last_error


def test_acquire_pets_the_watchdog_through_the_block(fake_ni, now):
    d = driver(watchdog={"timeout_s": 0.1})
    d.start()
    wave = 5.0 * np.sin(np.linspace(0, 2 * np.pi, 500))
    t0 = now[0]
    block = d.acquire(wave, 1000.0)  # 0.5 s on the DAQ's clock, five timeouts
    assert fake_ni.now_s() - t0 >= 0.5
    assert calls(fake_ni, WD, "start")  # the block ran guarded
    assert len(calls(fake_ni, WD, "reset_timer")) == 20  # every 25 samples at 1 kHz
    assert not [c for c in fake_ni.CALLS if c[1] == "watchdog_expired"]
    from piezod.model import simulate
    from piezod.model.profile import load_profile

    model = simulate(load_profile("lab-plate").params, wave).y_nm
    assert np.sqrt(np.mean((block.position_nm - model) ** 2)) < 1.0


def test_a_late_write_faults_that_tick_and_the_next_read(fake_ni):
    d = driver(watchdog={"enabled": False})
    fake_ni.LATE_WRITE_AT.add(2)
    d.start()
    results = []
    for _ in range(4):
        t = d.wait_tick()
        results.append((d.read(t, DT).status, d.write(t, DT, 0.0).status))
    ok, fault = Status.OK, Status.FAULT
    assert results == [(ok, ok), (ok, ok), (ok, fault), (fault, ok)]  # reported once more, not latched
    assert "-209801" in d.last_error


def test_the_fakes_stall_knob_expires_the_watchdog_at_that_sample(fake_ni):
    d = driver()  # the fake's own clock; FAKE_NIDAQMX_STALL_AT=5 does the same in a daemon's process
    fake_ni.STALL_AT.add(5)
    d.start()
    statuses = []
    for _ in range(8):
        t = d.wait_tick()
        statuses.append((d.read(t, DT).status, d.write(t, DT, 1.0).status))
    ok, fault = Status.OK, Status.FAULT
    assert statuses[:5] == [(ok, ok)] * 5 and statuses[5][1] is fault and statuses[6:] == [(fault, fault)] * 2
    assert "hardware watchdog expired" in d.last_error and fake_ni.ao_pin_v("Dev1/ao0") == 0.0


def test_piezod_refuses_a_stage_axis_whose_driver_cannot_run_here_naming_the_axis(fake_ni, monkeypatch, tmp_path,
                                                                                  capsys):
    from piezod.cli.piezod import main

    cfg = tmp_path / "xy.yaml"
    cfg.write_text("stage: xy\ndriver: sim\nrate_hz: 2000\naxes:\n  x: {}\n  y:\n    driver: nidaqmx\n"
                   f"    driver_config: {{rate_hz: 2000.0}}\nruns_dir: {tmp_path / 'runs'}\n")
    monkeypatch.setenv("FAKE_NIDAQMX_NO_RUNTIME", "1")
    assert main(["--config", str(cfg)]) == 2
    assert capsys.readouterr().err.strip() == f"piezod: error: {cfg}: axes.y.driver: nidaqmx: {RUNTIME_MESSAGE}"
    assert not (tmp_path / "runs").exists()
