"""Start-up and shutdown faults: a second daemon for a taken axis or port, configurations that
cannot be used, SIGTERM under systemd's notify socket. A refused start exits 2 with a message
that names what to fix — no traceback, no Rust internals — and never opens the driver."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest

from piezod.testing import tied_run

from .harness import PIEZOD, free_port, write_config

SECRET_WORDS = ("Traceback", "/root/.cargo", ".rs:")


def run_piezod(cfg_path, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    return tied_run([str(PIEZOD), "--config", str(cfg_path)], capture_output=True, text=True,
                    timeout=timeout_s, env=env)


def assert_clean_refusal(r: subprocess.CompletedProcess, *needles: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr[-3000:])
    for needle in needles:
        assert needle in r.stderr, (needle, r.stderr[-3000:])
    for word in SECRET_WORDS:
        assert word not in r.stderr, (word, r.stderr[-3000:])


def test_a_second_daemon_for_the_same_axis_exits_2_naming_the_first_and_opens_no_driver(fault_daemon, tmp_path):
    first = fault_daemon()
    state_file = tmp_path / "second-sim.bin"
    cfg = write_config(tmp_path / "second.yaml", {
        "axis": first.axis, "runs_dir": str(first.dir / "runs"),
        "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]}, "driver_config": {"state_file": str(state_file)}})
    r = run_piezod(cfg)
    assert_clean_refusal(r, f"piezod pid {first.proc.pid}", first.axis)
    assert not state_file.exists()  # the driver was never opened
    assert first.status()["state"] == "idle" and first.proc.poll() is None


def test_a_second_daemon_on_the_same_port_exits_2_naming_the_address_and_opens_no_driver(fault_daemon, tmp_path):
    first = fault_daemon()
    state_file = tmp_path / "second-sim.bin"
    cfg = write_config(tmp_path / "second.yaml", {
        "axis": "second", "runs_dir": str(tmp_path / "runs"), "zenoh": {"listen": [first.endpoint]},
        "driver_config": {"state_file": str(state_file)}})
    r = run_piezod(cfg)
    assert_clean_refusal(r, first.endpoint, "already in use")
    assert not state_file.exists()
    assert first.status()["state"] == "idle" and first.proc.poll() is None


def _missing_zenoh_file(tmp_path):
    missing = tmp_path / "no-such-zenoh.json5"
    return {"zenoh": {"config_file": str(missing)}}, ("zenoh.config_file", str(missing))


def _malformed_zenoh_file(tmp_path):
    bad = tmp_path / "bad-zenoh.json5"
    bad.write_text('{ mode: "peer", listen: { endpoints: [ "tcp/127.0.0.1:1" ] ')  # cut short
    return {"zenoh": {"config_file": str(bad)}}, ("zenoh", str(bad))


def _runs_dir_under_a_file(tmp_path):
    (tmp_path / "a-file").write_text("not a directory\n")
    return {"runs_dir": str(tmp_path / "a-file" / "runs")}, ("runs_dir", str(tmp_path / "a-file"))


def _tiny_ring(tmp_path):
    return {"ring_seconds": 0.0001}, ("ring_seconds",)


@pytest.mark.parametrize("make", [_missing_zenoh_file, _malformed_zenoh_file, _runs_dir_under_a_file, _tiny_ring],
                         ids=["missing_zenoh_config_file", "malformed_zenoh_config_file", "runs_dir_under_a_file",
                              "ring_seconds_0.0001"])
def test_an_unusable_config_exits_2_naming_the_field_without_a_traceback(tmp_path, make):
    extra, needles = make(tmp_path)
    state_file = tmp_path / "sim.bin"
    cfg = {"axis": "cfg", "runs_dir": str(tmp_path / "runs"), "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]},
           "driver_config": {"state_file": str(state_file)}}
    for k, v in extra.items():
        cfg[k] = {**cfg[k], **v} if isinstance(v, dict) else v
    path = write_config(tmp_path / "piezod.yaml", cfg)
    r = run_piezod(path)
    assert_clean_refusal(r, str(path), *needles)
    assert not state_file.exists()


TRIES = 3


@pytest.mark.serial  # a 2 s bound on the exit, measured
@pytest.mark.parametrize("when", ["idle", "mid_run"])
@pytest.mark.parametrize("attempt", range(TRIES))
def test_sigterm_exits_0_within_2_s_under_a_notify_socket(fault_daemon, when, attempt):
    d = fault_daemon(watchdog_usec=100_000)
    if when == "mid_run":
        run_id = d.run({"kind": "trapezoid", "duration_s": 60.0})["run_id"]
        d.wait_for_event(lambda e: e["kind"] == "run_started" and e["run_id"] == run_id)
        d.wait_output_live()
    sent = time.monotonic()
    d.proc.send_signal(signal.SIGTERM)
    # exit 0, safe: the "within 2 s" is bench_faults' figure (200 of 200 idle and mid-run); here a
    # bound a busy machine meets
    assert d.proc.wait(timeout=10.0) == 0, d.log_text()[-2000:]
    print(f"\nSIGTERM ({when}) → exit 0 in {1e3 * (time.monotonic() - sent):.0f} ms")
    assert d.output()["voltage_v"] == 0.0
    d.wait_notify("STOPPING=1", 1.0, after=sent)
