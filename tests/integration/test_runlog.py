"""Every run recorded to Rerun: real .rrd files read back with Rerun's own reader, ``rerun rrd
verify`` on each, a kill -9 mid-run, and the run index."""

import json
import os
import signal
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from piezod.client import Client
from piezod.runlog.index import RunIndex
from piezod.runlog.read import read_run
from piezod.testing import tied_run

RERUN = Path(sys.executable).parent / "rerun"
PIEZOCAL = Path(sys.executable).parent / "piezocal"
PIEZOCTL = Path(sys.executable).parent / "piezoctl"


def verify(path: Path, footers: bool = True) -> None:
    args = [] if footers else ["--check-footers", "false"]
    r = tied_run([str(RERUN), "rrd", "verify", *args, str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.serial  # counts the ticks a run gets: a busy machine's missed deadlines take some
def test_a_run_is_recorded_once_per_tick_with_properties_and_timelines(daemon_factory):
    d = daemon_factory()
    with Client(d.axis, connect=[d.endpoint]) as c:
        res = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.2})
        live = next(r for r in c.runs() if r["run_id"] == res.run["run_id"])
    assert live["outcome"].startswith("finished")
    assert d.terminate() == 0  # closes the recording
    runs = RunIndex(d.dir / "runs", d.axis).runs()  # the index outlives the daemon
    path = Path(res.run["file"])
    assert path.exists() and path.parent.name == d.axis and path.name == f"{res.run['run_id']}.rrd"
    verify(path)
    f = read_run(path)
    assert f.application_id == "piezod" and f.recording_id == res.run["run_id"]
    props = f.properties
    assert props["axis"] == d.axis and props["profile"] == "lab-plate" and props["driver"] == "sim"
    assert props["controller"]["controller"] == "fl" and props["controller"]["lambda_dt"] == 0.5
    assert props["trajectory"]["kind"] == "trapezoid" and "version" in props
    assert {"time", "tick"} <= f.timelines
    a = d.axis
    tick, t, setpoint = f.scalars[f"{a}/position/setpoint"]
    n = res.seq.size
    np.testing.assert_array_equal(tick, np.arange(n))  # every tick of the run, once
    # the same values the client received live, tick by tick
    np.testing.assert_array_equal(setpoint, res.telemetry["setpoint_nm"])
    np.testing.assert_array_equal(f.scalars[f"{a}/voltage"][2], res.telemetry["voltage_v"])
    np.testing.assert_allclose(t, res.telemetry["t_s"] - res.telemetry["t_s"][0], atol=1e-9)
    for entity in ("position/measured", "error", "hysteresis/z", "loop/lateness_us", "loop/compute_us"):
        assert f.scalars[f"{a}/{entity}"][0].size == n
    loop_tick, loop_pts = f.points[f"{a}/hysteresis/loop"]
    assert loop_tick.size == n
    np.testing.assert_array_equal(loop_pts[:, 0], res.telemetry["voltage_v"].astype(np.float32))
    # the tracking plane: (setpoint, position) for every tick with a reading (the sim reads every tick)
    trk_tick, trk = f.points[f"{a}/tracking/measured"]
    np.testing.assert_array_equal(trk_tick, loop_tick)
    np.testing.assert_array_equal(trk[:, 0], res.telemetry["setpoint_nm"].astype(np.float32))
    np.testing.assert_array_equal(trk[:, 1], res.telemetry["position_nm"].astype(np.float32))
    assert any("started" in x for x in f.texts) and any("finished" in x for x in f.texts)
    entry = next(r for r in runs if r["run_id"] == res.run["run_id"])
    assert entry["outcome"].startswith("finished") and entry["ticks"] == n and entry["file"] == str(path)
    # the metrics are those of the recorded ticks (after the first 20 ms), whatever ticks a busy machine
    # missed; tracking quality itself is tested in lockstep and on the ticks the clock did not skip
    tt, err = res.telemetry["t_s"], res.telemetry["error_nm"]
    e = err[(tt - tt[0] >= 0.02) & np.isfinite(err)]
    m = entry["metrics"]
    assert m["rms_error_nm"] == pytest.approx(np.sqrt(np.mean(e * e)), rel=1e-9)
    assert m["max_error_nm"] == pytest.approx(np.abs(e).max(), rel=1e-9)
    assert m["rms_error_nm"] > 0.2  # at least the sensor's noise: something real was measured


def test_kill_9_mid_run_leaves_a_readable_file_and_an_incomplete_run(daemon_factory):
    # a loaded machine's stall must not end the run with a fault before the kill (it is about the file)
    d = daemon_factory({"safety": {"max_gap_s": 2.0, "max_error_nm": None}, "supervision": {"loop_dead_s": 10.0}})
    batch = threading.Event()

    def on_disk(path: Path) -> int:
        """Ticks of the run the open file holds now (0 while a write is cut mid-message)."""
        try:
            return read_run(path).scalars[f"{d.axis}/position/setpoint"][0].size
        except (RuntimeError, ValueError, KeyError, IndexError, OSError):  # not there yet, cut mid-message
            return 0

    with Client(d.axis, connect=[d.endpoint]) as c:
        c.on_telemetry(lambda b: batch.set())
        run = c.run({"kind": "sine", "amplitude_nm": 50, "frequency_hz": 10, "duration_s": 30})
        path = Path(run["file"])
        # the logger flushes at least every rerun.flush_s: wait (on telemetry batches, 20 ms apart)
        # until the file holds 0.5 s of the run, however busy the machine, then kill the daemon
        for _ in range(3000):
            if (before := on_disk(path)) >= 5_000:
                break
            batch.wait(1.0)
            batch.clear()
        assert before >= 5_000
        os.kill(d.proc.pid, signal.SIGKILL)
        d.proc.wait(timeout=10)
    verify(path, footers=False)  # a killed writer leaves no footer; the data must load all the same
    f = read_run(path)
    tick = f.scalars[f"{d.axis}/position/setpoint"][0]
    # what had been flushed before the kill is all there, without gaps
    assert tick.size >= before
    np.testing.assert_array_equal(tick, np.arange(tick.size))
    runs = RunIndex(d.dir / "runs", d.axis).runs()
    assert runs[-1]["run_id"] == run["run_id"] and runs[-1]["outcome"] == "incomplete"
    # the next start of the daemon gives the file its footer, in the background (READY does not wait
    # for it). The index notes it, then a recording_repaired event says so: either it is noted by the
    # time the test's subscription (made at READY) is up, or the event comes after; the run stays
    # marked incomplete
    again = daemon_factory({"axis": d.axis, "runs_dir": str(d.dir / "runs")})
    assert again.status()["state"] == "idle"
    if not RunIndex(d.dir / "runs", d.axis).runs()[-1].get("recovered"):
        again.wait_event(lambda e: e["kind"] == "recording_repaired" and e["run_id"] == run["run_id"], 120)
    verify(path)
    assert read_run(path).scalars[f"{d.axis}/position/setpoint"][0].size == tick.size
    after = RunIndex(d.dir / "runs", d.axis).runs()[-1]
    assert after["outcome"] == "incomplete" and after["recovered"]


def test_piezocal_simulate_writes_an_rrd(tmp_path):
    out = tmp_path / "sim.rrd"
    r = tied_run([str(PIEZOCAL), "simulate", "--trajectory", "square", "--json", "--rrd", str(out)],
                 capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    verify(out)
    f = read_run(out)
    tick = f.scalars["x/position/setpoint"][0]
    assert tick.size == json.loads(r.stdout)["ticks"] == 801
    assert f.properties["controller"]["controller"] == "fl" and f.properties["driver"] == "sim"


def test_piezoctl_replay_opens_the_file_in_rerun(daemon_factory):
    d = daemon_factory()
    with Client(d.axis, connect=[d.endpoint]) as c:
        res = c.run_and_wait({"kind": "square", "duration_s": 0.05})
    r = tied_run([str(PIEZOCTL), "--axis", d.axis, "--connect", d.endpoint, "replay", res.run["run_id"],
                  "--print"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"rerun {res.run['file']}"
    bad = tied_run([str(PIEZOCTL), "--axis", d.axis, "--connect", d.endpoint, "replay", "nope", "--print"],
                   capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "nope" in bad.stderr


@pytest.fixture(autouse=True)
def _no_rerun_analytics(monkeypatch):
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


@pytest.mark.serial  # counts the ticks a run gets: a busy machine's missed deadlines take some
@pytest.mark.parametrize(("rate_hz", "least"), [(20_000.0, 0.5), (50_000.0, 0.25)], ids=["20kHz", "50kHz"])
def test_a_20_and_a_50_khz_run_keep_every_tick_in_telemetry_and_recording(daemon_factory, rate_hz, least):
    """Twice the default rate (issue 19), and 50 kHz (issue 32: the compiled tick): the telemetry the
    client gets (run_and_wait raises on a sequence gap) and the .rrd hold the same ticks, each once,
    one period apart (or a multiple of it: a busy machine may skip a deadline, and a skipped
    deadline is no tick). least: the share of the run's deadlines that must have ticked — a 20 µs
    period on a machine beside a CPU hog misses more."""
    from piezod import runs

    d = daemon_factory({"rate_hz": rate_hz, "safety": {"max_gap_s": 2.0, "max_error_nm": None},
                        "supervision": {"loop_dead_s": 10.0}})
    with Client(d.axis, connect=[d.endpoint]) as c:
        res = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.2})
    assert res.finished
    assert d.terminate(timeout_s=10) == 0
    tab = runs.load(Path(res.run["file"]))
    n = res.seq.size
    np.testing.assert_array_equal(tab.column("tick").to_numpy(), np.arange(n))
    np.testing.assert_array_equal(tab.column("setpoint_nm").to_numpy(), res.telemetry["setpoint_nm"])
    steps = np.diff(res.telemetry["t_s"]) * rate_hz
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
    assert round(float(np.median(steps))) == 1 and n > least * 0.2 * rate_hz
