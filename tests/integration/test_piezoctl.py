"""piezoctl against a real daemon: the commands a lab engineer types."""

import json
import sys
from pathlib import Path

from piezod.testing import tied_run

PIEZOCTL = Path(sys.executable).parent / "piezoctl"


def ctl(d, *args, timeout=120):
    return tied_run([str(PIEZOCTL), "--axis", d.axis, "--connect", d.endpoint, *args],
                    capture_output=True, text=True, timeout=timeout)


def test_status_run_follow_commands_and_errors(daemon_factory, tmp_path):
    d = daemon_factory()
    st = ctl(d, "--json", "status")
    assert st.returncode == 0 and json.loads(st.stdout)["state"] == "idle"
    spec = tmp_path / "sine.yaml"
    spec.write_text("kind: sine\namplitude_nm: 30\nfrequency_hz: 100\nduration_s: 0.1\n")
    run = ctl(d, "--json", "run", str(spec), "--follow")
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    # 0.1 s at 10 kHz: at most 1001 ticks on the clock; a busy machine's missed deadlines skip some
    # (each a reference step the law recovers from), which is no failure here: the run finished
    # in its ticks and was measured (tracking quality: lockstep tests, and test_bus on unskipped ticks)
    assert summary["end"] == "run_finished" and 0 < summary["ticks"] <= 1001
    assert summary["rms_error_nm"] > 0.2  # at least the sensor's noise
    assert ctl(d, "--json", "stop").returncode == 0
    assert json.loads(ctl(d, "--json", "alive").stdout)["axes"] == [d.axis]
    runs = json.loads(ctl(d, "runs").stdout)["runs"]
    assert runs and runs[-1]["outcome"].startswith("finished")
    bad = tmp_path / "bad.yaml"
    bad.write_text("kind: square\nhigh_nm: 999\n")
    r = ctl(d, "run", str(bad))
    assert r.returncode == 2 and "trajectory.high_nm" in r.stderr
    assert ctl(d, "reset").returncode == 1  # not in fault: refused by the daemon


def test_no_daemon_exits_2(free_tcp_port):
    r = tied_run([str(PIEZOCTL), "--connect", f"tcp/127.0.0.1:{free_tcp_port}", "--timeout", "1", "status"],
                 capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no_daemon" in r.stderr


def test_stream_setpoints_from_a_file(daemon_factory, tmp_path):
    d = daemon_factory()
    sp = tmp_path / "setpoints.csv"
    # t_s,position_nm paced lines: 25 nm for 50 ms, then 10 nm, well inside the 0.1 s watchdog
    sp.write_text("t_s,position_nm\n" + "".join(f"{i * 0.01:.2f},{25.0 if i < 5 else 10.0}\n" for i in range(10)))
    r = ctl(d, "--json", "stream", str(sp))
    assert r.returncode == 0, r.stderr
    st = d.status()
    assert st["state"] == "holding" and st["setpoint_nm"] == 10.0  # the last streamed setpoint, held
    assert abs(st["position_nm"] - 10.0) < 3.0


def test_run_follow_reports_the_figures_the_run_index_keeps(daemon_factory):
    """The summary's errors leave out the first 20 ms as the index's metrics do (the same ticks)."""
    d = daemon_factory()
    run = ctl(d, "--json", "run", "trapezoid", "--follow")
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    assert summary["metrics_from_s"] == 0.02
    assert d.terminate() == 0  # closes the recording: the index has the run's metrics
    from piezod.runlog.index import RunIndex

    rec = next(r for r in RunIndex(d.dir / "runs", d.axis).runs() if r["run_id"] == summary["run_id"])
    m = rec["metrics"]
    assert m["metrics_from_s"] == summary["metrics_from_s"]
    assert abs(summary["rms_error_nm"] - m["rms_error_nm"]) <= 1e-9 * m["rms_error_nm"]
    assert summary["max_error_nm"] == m["max_error_nm"]
    assert summary["peak_voltage_v"] == m["peak_voltage_v"]
