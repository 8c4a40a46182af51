"""A stage on one NI-DAQmx device (piezod_nidaqmx.device): the axes that name the same device share
one AI task, one AO task and one watchdog, so a tick is one AI read and one AO write for all of
them — against the fake nidaqmx package (tests/fakes/nidaqmx), which, as a real multifunction DAQ,
refuses a second timed AI task on a device (NI-DAQmx −50103) and gives each channel pair a plate of
its own (ao1 drives what ai1 reads)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from piezod.config import DaemonConfig, axis_configs
from piezod.driver import DriverConfigError, Reason, Status
from piezod.model import simulate
from piezod.model.profile import load_profile
from piezod.runtime.clock import DriverClock
from piezod.runtime.engine import Engine, build_controller
from piezod.runtime.link import CommandRecord, Link
from piezod.runtime.ring import COLUMNS
from piezod.runtime.states import Command

FAKES = str(Path(__file__).resolve().parents[1] / "fakes")
RATE = 2000.0
DT = 1.0 / RATE
AXES = ("x", "y", "z")
# axis i: AO channel aoi and AI channel aii; each with its own scale so a mix-up shows
CHANNELS = [{"ao_channel": f"ao{i}", "ai_channel": f"ai{i}", "ao_scale": 1.0 + 0.25 * i,
             "ao_limits_v": [-10.0, 10.0], "voltage_range_v": [-4.0, 4.0], "safe_voltage_v": 0.5 * i}
            for i in range(3)]
AI, AO, WD = "piezod-ai-Dev1", "piezod-ao-Dev1", "piezod-wd-Dev1"


def stage(n: int = 3, **common):
    """n drivers opened on Dev1 (axis i on aoi/aii), none started."""
    from piezod_nidaqmx import NidaqmxDriver

    out = []
    for i in range(n):
        d = NidaqmxDriver()
        d.open({"rate_hz": RATE, **CHANNELS[i], **common})
        out.append(d)
    return out


def pin(i: int, voltage_v: float) -> float:
    return (1.0 + 0.25 * i) * voltage_v


def calls(ni, task, action):
    return [c for c in ni.CALLS if c[0] == task and c[1] == action]


def io(ni) -> tuple[int, int]:
    return ni.IO.get((AI, "read"), 0), ni.IO.get((AO, "write"), 0)


def tick(ds, t, volts):
    """One loop tick: every axis read, then every axis written, in the stage's order."""
    res = [d.read(t, DT) for d in ds]
    return res, [d.write(t, DT, v) for d, v in zip(ds, volts, strict=True)]


def test_the_fake_refuses_a_second_timed_ai_task_on_one_device_as_a_daq_does(fake_ni):
    """Why the axes share: one AI timing engine per device (NI-DAQmx −50103)."""
    tasks = []
    for ch in ("ai0", "ai1"):
        t = fake_ni.Task(f"per-axis-{ch}")
        t.ai_channels.add_ai_voltage_chan(f"Dev1/{ch}")
        t.timing.cfg_samp_clk_timing(RATE, sample_mode=fake_ni.constants.AcquisitionType.HW_TIMED_SINGLE_POINT)
        tasks.append(t)
    tasks[0].start()
    with pytest.raises(fake_ni.errors.DaqError, match="resource is reserved") as exc:
        tasks[1].start()
    assert exc.value.error_code == -50103


def test_three_axes_on_one_device_are_one_ai_and_one_ao_task_and_a_tick_is_one_call_each(fake_ni):
    ds = stage(watchdog={"enabled": False})
    ai_tasks, ao_tasks = calls(fake_ni, AI, "Task"), calls(fake_ni, AO, "Task")
    assert len(ai_tasks) == len(ao_tasks) == 3  # rebuilt as each axis opened; the last holds all three
    last_build = max(i for i, c in enumerate(fake_ni.CALLS) if c == (AI, "Task"))
    chans = [(c[1], c[2]) for c in fake_ni.CALLS[last_build:] if c[1].startswith("add_")]
    assert chans == [("add_ai_voltage_chan", f"Dev1/ai{i}") for i in range(3)] + \
        [("add_ao_voltage_chan", f"Dev1/ao{i}") for i in range(3)]
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(i, 0.5 * i) for i in range(3)]  # safe
    for d in ds:
        d.start()  # one AI task on the device: no −50103
    assert len(calls(fake_ni, AI, "start")) == 1
    volts = [1.0, 2.5, 3.5]
    reads0, writes0 = io(fake_ni)
    for k in range(200):
        t = ds[0].wait_tick()
        assert t == k / RATE
        res, w = tick(ds, t, volts)
        assert all(r.ok for r in res) and all(x.ok for x in w), [d.last_error for d in ds]
    reads, writes = io(fake_ni)
    assert (reads - reads0, writes - writes0) == (200, 200)  # one AI read, one AO write a tick, for 3 axes
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(i, v) for i, v in enumerate(volts)]
    p = load_profile("lab-plate").params
    for i, d in enumerate(ds):  # each axis reads its own plate, driven by its own pin
        expected = simulate(p, [0.0, pin(i, 0.5 * i), pin(i, volts[i])]).y_nm[-1]
        assert d.position_nm == pytest.approx(expected, abs=2.0), i
        assert d.voltage_v == volts[i] and d.measured_at_s == 199 / RATE
    for d in ds:
        d.close()
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(i, 0.5 * i) for i in range(3)]
    assert len(calls(fake_ni, AI, "close")) == 3 and len(calls(fake_ni, AI, "stop")) == 1


def test_each_axis_writes_at_once_with_the_last_axis_and_stops_alone(fake_ni):
    ds = stage(watchdog={"enabled": False}, timing="on_demand")
    for d in ds:
        d.start()
    assert ds[0].write(0.0, DT, 2.0).ok and ds[1].write(0.0, DT, 2.0).ok
    assert fake_ni.ao_pin_v("Dev1/ao0") == 0.0  # staged: not written yet
    assert ds[2].write(0.0, DT, 2.0).ok
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(i, 2.0) for i in range(3)]
    ds[1].stop()  # y to its safe output now; x and z hold theirs, the tasks run on
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(0, 2.0), pin(1, 0.5), pin(2, 2.0)]
    assert not calls(fake_ni, AO, "stop")
    res, w = tick([ds[0], ds[2]], DT, [3.0, 3.0])
    assert all(r.ok for r in res) and all(x.ok for x in w)
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(0, 3.0), pin(1, 0.5), pin(2, 3.0)]
    ds[0].stop()
    ds[2].stop()
    assert len(calls(fake_ni, AO, "stop")) == 1
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(i, 0.5 * i) for i in range(3)]


def test_a_late_sample_is_every_axis_fault_with_nis_text(fake_ni):
    ds = stage(watchdog={"enabled": False})
    for d in ds:
        d.start()
    fake_ni.LATE_AT.add(5)
    statuses = []
    for _ in range(8):
        t = ds[0].wait_tick()
        res, _ = tick(ds, t, [1.0, 1.0, 1.0])
        statuses.append([r.status for r in res])
    assert statuses[:5] == [[Status.OK] * 3] * 5
    assert statuses[5] == [Status.FAULT] * 3  # the one read of the device was late: all three axes
    assert statuses[6:] == [[Status.OK] * 3] * 2  # reported once, as for one axis
    for d in ds:
        assert "-209802" in d.last_error or "missed sample clocks" in d.last_error
        assert np.isfinite(d.position_nm)


def test_the_watchdog_guards_every_channel_and_one_recovery_restarts_the_device(fake_ni, now):
    ds = stage(watchdog={"timeout_s": 0.1})
    (states,) = [c[2] for c in fake_ni.CALLS if c[1] == "cfg_watchdog_ao_expir_states"][-1:]
    assert [(s[0], s[1]) for s in states] == [(f"Dev1/ao{i}", pin(i, 0.5 * i)) for i in range(3)]
    assert "Dev1/ao0 goes to 0 V" in ds[1].watchdog_note and "Dev1/ao2 goes to 1.5 V" in ds[1].watchdog_note
    for d in ds:
        d.start()
    for _ in range(10):
        t = ds[0].wait_tick()
        now[0] = 100.0 + t
        res, w = tick(ds, t, [2.0, 2.0, 2.0])
        assert all(r.ok for r in res + w), [d.last_error for d in ds]
    pets = len(calls(fake_ni, WD, "reset_timer"))
    assert pets >= 1
    now[0] += 0.3  # a stall: the DAQ drives every guarded channel to its safe pin by itself
    t = ds[0].wait_tick()
    res, w = tick(ds, t, [2.0, 2.0, 2.0])
    assert w[2].status is Status.FAULT and w[2].reason is Reason.DEVICE_FAULT  # the one write of the tick
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(i, 0.5 * i) for i in range(3)]
    t = ds[0].wait_tick()
    res, _ = tick(ds, t, [2.0, 2.0, 2.0])
    assert [r.status for r in res] == [Status.FAULT] * 3  # latched on every axis
    for i, d in enumerate(ds):
        assert "hardware watchdog expired" in d.last_error and f"Dev1/ao{i} to {pin(i, 0.5 * i):g} V" in d.last_error
        assert d.voltage_v == 0.5 * i
    starts = len(calls(fake_ni, AI, "start"))
    for d in ds:  # the engine's reset: every axis, in order
        d.recover()
    assert len(calls(fake_ni, WD, "clear_expiration")) == 1 and all(d.last_error == "" for d in ds)
    for _ in range(50):
        t = ds[0].wait_tick()
        now[0] += DT
        res, w = tick(ds, t, [-1.0, -1.0, -1.0])
        assert all(r.ok for r in res + w), [d.last_error for d in ds]
    assert len(calls(fake_ni, AI, "start")) == starts + 1  # restarted once (at the next tick) for three recoveries
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(i, -1.0) for i in range(3)]


@pytest.mark.parametrize(("extra", "field"), [({"rate_hz": 1000.0}, "rate_hz"), ({"timing": "on_demand"}, "timing"),
                                              ({"watchdog": {"timeout_s": 0.5}}, "watchdog"),
                                              ({"ao_channel": "ao0"}, "ao_channel"),
                                              ({"ai_channel": "ai0"}, "ai_channel")])
def test_an_axis_that_cannot_share_the_device_is_refused_naming_the_field_and_the_others_run_on(fake_ni, extra,
                                                                                                 field):
    from piezod_nidaqmx import NidaqmxDriver

    x = stage(1)[0]
    y = NidaqmxDriver()
    with pytest.raises(DriverConfigError, match=rf"nidaqmx driver config: {field}: .*Dev1"):
        y.open({"rate_hz": RATE, **CHANNELS[1], **extra})
    x.start()
    t = x.wait_tick()
    assert x.read(t, DT).ok and x.write(t, DT, 1.0).ok and fake_ni.ao_pin_v("Dev1/ao0") == 1.0


def test_an_axis_opened_after_the_device_started_is_refused(fake_ni):
    from piezod_nidaqmx import NidaqmxDriver

    x = stage(1)[0]
    x.start()
    with pytest.raises(DriverConfigError, match="open every axis of a device before starting any"):
        NidaqmxDriver().open({"rate_hz": RATE, **CHANNELS[1]})


def test_a_stage_engine_on_one_device_tracks_every_axis_with_one_read_and_one_write_a_tick(fake_ni):
    """The loop's own engine, on the DAQ's clock: three axes of FL, each on its own channel pair."""
    common = {"rate_hz": RATE, "nm_per_v": 100.0, "watchdog": {"enabled": False}}  # the command at the pin (scale 1)
    cfg = DaemonConfig.model_validate({
        "rate_hz": RATE, "realtime": {"clock": "driver"}, "safety": {"max_error_nm": 20.0},
        "stage": "xyz", "driver": "nidaqmx",
        "axes": {a: {"driver_config": {**common, "ao_channel": f"ao{i}", "ai_channel": f"ai{i}"}}
                 for i, a in enumerate(AXES)}})
    from piezod.driver import create_driver

    named = axis_configs(cfg)
    drivers = [create_driver("nidaqmx") for _ in named]
    for d, (_, acfg) in zip(drivers, named, strict=True):
        d.open(acfg.driver_config)
    for d in drivers:
        d.start()
    profiles = [load_profile(acfg.profile) for _, acfg in named]
    ctls = [build_controller(acfg, p, DT) for (_, acfg), p in zip(named, profiles, strict=True)]
    link = Link(1 << 12, in_process=True, ref_samples=4_000, n_axes=3)
    engine = Engine(cfg, link.loop_side(), drivers, ctls, profiles, DriverClock(drivers[0], DT),
                    notes=lambda text: None)
    try:
        n = 600
        targets = [30.0, 60.0, 90.0]  # nm, within lab-plate's reach at ±10 V
        for a, target in enumerate(targets):  # a ramp to the target over 0.1 s, then held
            half = link.daemon.write_reference(np.minimum(np.arange(n) / 200.0, 1.0) * target, a)
        link.daemon.post(CommandRecord(Command.RUN, 1, half, n))
        reads0, writes0 = io(fake_ni)
        for _ in range(n + 20):
            engine.tick_once()
        reads, writes = io(fake_ni)
        assert (reads - reads0, writes - writes0) == (n + 20, n + 20)
        for a, target in enumerate(targets):
            assert drivers[a].position_nm == pytest.approx(target, abs=2.0), AXES[a]
        st = link.daemon.status()
        assert st.fault == 0  # the run ended without a trip
        ring = engine.link.ring.ticks[:n + 20]
        err = ring[300:n, :, COLUMNS.index("position_nm")] - ring[300:n, :, COLUMNS.index("setpoint_nm")]
        assert np.all(np.abs(err) < 2.0), np.abs(err).max(axis=0)  # every axis, every tick of the hold
    finally:
        engine.close()
        link.close()
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [0.0, 0.0, 0.0]  # closed: every axis safe


def test_the_shipped_xy_stage_example_is_one_device_with_both_axes(fake_ni):
    """tools/config/nidaqmx-xy-stage.yaml as shipped: a valid daemon config whose two axes, opened
    in its order, share Dev1's tasks (ai0, ai1 / ao0, ao1)."""
    import yaml

    from piezod.driver import create_driver

    path = Path(__file__).resolve().parents[2] / "tools" / "config" / "nidaqmx-xy-stage.yaml"
    cfg = DaemonConfig.model_validate(yaml.safe_load(path.read_text()))
    named = axis_configs(cfg)
    assert [n for n, _ in named] == ["x", "y"]
    ds = [create_driver(acfg.driver) for _, acfg in named]
    for d, (_, acfg) in zip(ds, named, strict=True):
        d.open(acfg.driver_config)
    assert ds[0]._dev is ds[1]._dev and ds[0]._dev.ao_channels == "Dev1/ao0, Dev1/ao1"
    last_build = max(i for i, c in enumerate(fake_ni.CALLS) if c == (AI, "Task"))
    assert [c[2] for c in fake_ni.CALLS[last_build:] if c[1] == "add_ai_voltage_chan"] == ["Dev1/ai0", "Dev1/ai1"]
    for d in ds:
        d.close()


def test_after_the_stages_process_dies_safe_output_axis_by_axis_leaves_every_output_safe(fake_ni, now):
    """The daemon's recovery path for a dead loop (piezod.daemon.loop's safe_outputs): a fresh
    driver per axis, one after the other, each a device of one slot. The dead loop's watchdog
    expired and locked the device; the first axis's safe_output clears it for all."""
    from piezod_nidaqmx import NidaqmxDriver

    cfg = {"timing": "on_demand", "watchdog": {"timeout_s": 0.1}}
    ds = stage(**cfg)
    for d in ds:
        d.start()
    for k in range(20):
        t = k * DT
        now[0] = 100.0 + t
        res, w = tick(ds, t, [3.0, 3.0, 3.0])
        assert all(r.ok for r in res + w), [d.last_error for d in ds]
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(i, 3.0) for i in range(3)]
    del ds, d, res, w  # the loop process dies: nothing stops, closes or pets its tasks
    now[0] += 2.0
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(i, 0.5 * i) for i in range(3)]  # expired
    for i in range(3):  # the operator has since made every safe command 0.2 V
        assert NidaqmxDriver.safe_output({"rate_hz": RATE, **CHANNELS[i], **cfg, "safe_voltage_v": 0.2}) == 0.2
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(i, 0.2) for i in range(3)]
    assert len(calls(fake_ni, WD, "clear_expiration")) == 1  # the first cleared the device's latch
    ds = stage(**cfg)  # and the stage runs again
    for d in ds:
        d.start()
    res, w = tick(ds, 30 * DT, [1.0, 1.0, 1.0])
    assert all(r.ok for r in res + w), [d.last_error for d in ds]
    assert [fake_ni.ao_pin_v(f"Dev1/ao{i}") for i in range(3)] == [pin(i, 1.0) for i in range(3)]
