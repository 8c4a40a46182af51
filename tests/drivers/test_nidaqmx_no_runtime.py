"""A host with the real nidaqmx package (the dev extra) and no NI-DAQmx runtime — the common first
attempt on a lab PC, and this machine: ``piezod --list-drivers``, ``piezocal collect --driver
nidaqmx`` and ``tools/hil_check.py`` say what to install, in one line, without a traceback. Real
processes with the REAL package importable: no tests/fakes on their path (the daemon's own case is
in tests/integration/test_daemon_nidaqmx.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from piezod.testing import tied_run

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
RUNTIME_MESSAGE = "nidaqmx package installed, NI-DAQmx runtime not found: install NI-DAQmx from ni.com"
DRIVER_CONFIG = "rate_hz: 2000.0\nnm_per_v: 100.0\nwatchdog: {timeout_s: 0.1}\n"


def real_env() -> dict[str, str]:
    """This environment without tests/fakes (PYTHONPATH) or the fake's knobs: ``import nidaqmx`` is
    the real package."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH" and not k.startswith("FAKE_NIDAQMX")}


@pytest.fixture(scope="module")
def no_runtime():
    """The real package imports here and NI's runtime is absent (else these tests do not apply)."""
    probe = tied_run([sys.executable, "-c", "import nidaqmx, nidaqmx.system\nprint(nidaqmx.__file__)\n"
                      "nidaqmx.system.System.local()"], capture_output=True, text=True, env=real_env(),
                     cwd=ROOT, timeout=60)
    if probe.returncode == 0:
        pytest.skip("this host has the NI-DAQmx runtime")
    assert "DaqNotFoundError" in probe.stderr and "site-packages" in probe.stdout, probe.stdout + probe.stderr


def run(args: list[str], **kw) -> subprocess.CompletedProcess:
    return tied_run(args, capture_output=True, text=True, env=real_env(), cwd=ROOT, timeout=120, **kw)


def test_list_drivers_says_the_package_is_there_and_the_runtime_is_not(no_runtime):
    r = run([str(BIN / "piezod"), "--list-drivers"])
    assert r.returncode == 2, r.stderr  # an installed driver cannot run here: said, and exit 2
    lines = r.stdout.splitlines()
    assert f"nidaqmx    unavailable: {RUNTIME_MESSAGE}" in lines and "sim        available" in lines
    assert "Traceback" not in r.stdout + r.stderr


def test_piezocal_collect_on_nidaqmx_prints_the_runtime_message_and_exits_2(no_runtime, tmp_path):
    cfg = tmp_path / "daq.yaml"
    cfg.write_text(DRIVER_CONFIG)
    out = tmp_path / "collect.csv"
    r = run([str(BIN / "piezocal"), "collect", "--driver", "nidaqmx", "--driver-config", str(cfg), "--out", str(out)])
    assert r.returncode == 2
    assert r.stderr.strip() == f"piezocal collect: error: {cfg}: nidaqmx driver: {RUNTIME_MESSAGE}"
    assert not out.exists()


def test_hil_check_prints_the_runtime_message_before_touching_an_output_and_exits_2(no_runtime, tmp_path):
    cfg = tmp_path / "x.yaml"
    cfg.write_text("driver: nidaqmx\ndriver_config: {rate_hz: 2000.0, nm_per_v: 100.0}\nrate_hz: 2000\n")
    r = run([sys.executable, str(ROOT / "tools" / "hil_check.py"), "--config", str(cfg)])
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stdout.splitlines() == [f"[FAIL] NI-DAQmx runtime: {RUNTIME_MESSAGE}"]
    assert "Traceback" not in r.stderr
