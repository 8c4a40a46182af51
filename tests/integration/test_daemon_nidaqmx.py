"""The daemon on the NI-DAQmx driver, paced by the DAQ's sample clock (realtime.clock: driver),
with the fake nidaqmx package standing in for nidaqmx in the daemon's own process (PYTHONPATH); and
the daemon with the REAL package and no NI-DAQmx runtime, which must say what to install and exit 2."""

import os
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from piezod.client import Client
from piezod.testing import tied_run

FAKES = str(Path(__file__).resolve().parents[1] / "fakes")
# the fake's watchdog runs on the wall clock: a 1 s timeout that a busy machine's stalls do not reach
CONFIG = {"driver": "nidaqmx", "driver_config": {"rate_hz": 2000.0, "nm_per_v": 100.0, "watchdog": {"timeout_s": 1.0}},
          "rate_hz": 2000.0,
          "realtime": {"clock": "driver"}, "safety": {"max_error_nm": 10.0}}


def test_a_trajectory_runs_on_the_daq_clock(daemon_factory):
    d = daemon_factory(CONFIG, env={"PYTHONPATH": FAKES})
    st = d.status()
    assert st["driver"] == "nidaqmx" and st["rate_hz"] == 2000.0
    with Client(d.axis, connect=[d.endpoint]) as c:
        res = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.2})
    assert res.finished
    t = res.telemetry["t_s"]
    steps = (t[1:] - t[:-1]) * 2000.0
    assert abs(steps - 1.0).max() < 1e-6  # every tick on the DAQ's own clock: k / rate
    err = res.telemetry["error_nm"]
    assert abs(err[t - t[0] >= 0.02]).max() < 3.0


def test_a_late_sample_faults_to_the_safe_output_with_nis_text(daemon_factory):
    d = daemon_factory(CONFIG, env={"PYTHONPATH": FAKES, "FAKE_NIDAQMX_LATE_AT": "3000"})
    st = d.wait_fault("driver_fault")
    assert st["voltage_v"] == 0.0
    log = d.log_text()
    assert "driver: " in log and "-209802" in log


def test_a_two_axis_stage_on_one_device_runs_a_raster_on_the_daq_clock(daemon_factory):
    """x and y on one DAQ (ao0/ai0, ao1/ai1): one AI and one AO task with both channels, one
    watchdog guarding both outputs (piezod_nidaqmx.device); the loop opens both axes before it
    starts either, so the device's tasks are whole when they start."""
    dc = CONFIG["driver_config"]
    cfg = {**{k: v for k, v in CONFIG.items() if k != "driver_config"},
           "axes": {"x": {"driver_config": {**dc, "ao_channel": "ao0", "ai_channel": "ai0"}},
                    "y": {"driver_config": {**dc, "ao_channel": "ao1", "ai_channel": "ai1"}}},
           "safety": {"max_error_nm": 20.0}}
    d = daemon_factory(cfg, env={"PYTHONPATH": FAKES})
    st = d.status()
    assert list(st["axes"]) == ["x", "y"] and st["state"] == "idle"
    with Client(d.axis, connect=[d.endpoint]) as c:
        res = c.run_and_wait({"kind": "raster", "fast_range_nm": [10.0, 50.0], "slow_range_nm": [10.0, 50.0],
                               "lines": 4, "line_rate_hz": 20.0})
    assert res.finished, res.end_event
    for a in ("x", "y"):
        t = res.axes[a]["t_s"]
        assert abs((t[1:] - t[:-1]) * 2000.0 - 1.0).max() < 1e-6  # both on the DAQ's clock
        e = res.axes[a]["error_nm"]
        assert np.isfinite(e).all() and np.sqrt(np.mean(e[t - t[0] >= 0.05] ** 2)) < 3.0, a


RUNTIME_MESSAGE = "nidaqmx package installed, NI-DAQmx runtime not found: install NI-DAQmx from ni.com"


def test_with_the_real_package_and_no_runtime_the_daemon_names_what_to_install_and_exits_2(tmp_path, free_tcp_port):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH" and not k.startswith("FAKE_NIDAQMX")}
    probe = tied_run([sys.executable, "-c", "import nidaqmx.system; nidaqmx.system.System.local()"],
                     capture_output=True, text=True, env=env, timeout=60)
    if probe.returncode == 0:
        pytest.skip("this host has the NI-DAQmx runtime")
    assert "DaqNotFoundError" in probe.stderr, probe.stderr  # the real package, without NI's library
    cfg = tmp_path / "piezod.yaml"
    runs = tmp_path / "runs"
    cfg.write_text(yaml.safe_dump({**CONFIG, "axis": "x", "zenoh": {"listen": [f"tcp/127.0.0.1:{free_tcp_port}"]},
                                   "runs_dir": str(runs)}))
    piezod = Path(sys.executable).parent / "piezod"
    r = tied_run([str(piezod), "--config", str(cfg)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.strip() == f"piezod: error: {cfg}: driver: nidaqmx: {RUNTIME_MESSAGE}"
    assert "Traceback" not in r.stdout + r.stderr
    assert not runs.exists()  # refused before the axis was locked or a loop process started
