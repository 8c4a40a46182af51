"""A stage of two axes in one real daemon process (docs/daemon.md#stages): both axes in every tick
of the telemetry and of the .rrd, scans in the XY plane, a fault on one axis bringing both to safe in
the same tick, streamed setpoints per axis, and the refusals a stage gives."""

from __future__ import annotations

import json
import math
import queue
import time

import numpy as np
import pytest

from piezod.bus import telemetry
from piezod.client import Client
from piezod.runlog.index import RunIndex
from piezod.runlog.read import read_run
from piezod.runtime.states import State
from piezod.testing import tied_run

DT = 1e-4  # the default 10 kHz loop
SLEW_STEP_V = 20_000.0 * DT  # the default slew limit, per tick


def stage_config(d_dir, y_extra: dict | None = None, **top) -> dict:
    """Axes x and y, each its own simulated plate with its own output register; y couples 2 % of x."""
    axes = {"x": {"driver_config": {"sensor": {"seed": 1}, "state_file": str(d_dir / "x.bin")}},
            "y": {"driver_config": {"sensor": {"seed": 2}, "coupling": {"x": 0.02},
                                    "state_file": str(d_dir / "y.bin"), **(y_extra or {})}}}
    # a loaded test machine may miss ticks: this test is about the stage, not the loop's timing
    return {"axes": axes, "safety": {"max_gap_s": 2.0, "max_error_nm": None}, "supervision": {"loop_dead_s": 10.0},
            **top}


@pytest.fixture
def stage(daemon_factory, tmp_path):
    def make(y_extra: dict | None = None, **top):
        return daemon_factory(stage_config(tmp_path, y_extra, **top))
    return make


def outputs(tmp_path) -> dict[str, float]:
    from piezod_sim import read_state

    return {a: read_state(str(tmp_path / f"{a}.bin"))["voltage_v"] for a in ("x", "y")}


def collect_telemetry(d):
    q: queue.Queue = queue.Queue()
    sub = d.session.declare_subscriber(f"piezod/{d.axis}/telemetry", lambda s: q.put(s.payload.to_bytes()))
    return q, sub


def drain(q) -> list[telemetry.TelemetryBatch]:
    out = []
    while True:
        try:
            out.append(telemetry.decode(q.get_nowait()))
        except queue.Empty:
            return out


@pytest.mark.parametrize("kind", ["raster", "lissajous"])
def test_a_scan_holds_both_axes_in_every_tick_of_telemetry_and_recording(stage, tmp_path, kind):
    d = stage()
    st = d.status()
    assert st["stage"] == d.axis and list(st["axes"]) == ["x", "y"]
    q, sub = collect_telemetry(d)
    with Client(d.axis, [d.endpoint]) as c:
        res = c.run_and_wait(kind)
    sub.undeclare()
    assert res.finished, res.end_event
    assert set(res.axes) == {"x", "y"}
    batches = drain(q)
    assert batches and all(b.axes == ("x", "y") for b in batches)  # schema 2: every axis in every batch
    seq = np.concatenate([b.seq for b in sorted(batches, key=lambda b: b.first_seq)])
    assert np.all(np.diff(seq) == 1)  # no tick missing between batches
    for b in batches:  # the same tick, every axis: one time base
        assert np.array_equal(b.axis("x")["t_s"], b.axis("y")["t_s"])
    # the run's samples: the path's reference, approached from where the axes were
    assert res.run["trajectory"]["kind"] == kind and res.run["trajectory"]["approach_s"] > 0
    for a in ("x", "y"):
        e = res.axes[a]["error_nm"]
        assert np.isfinite(e).all() and e.size == res.seq.size
    # the recording: every tick of the run for both axes, and the XY path
    assert d.terminate(timeout_s=10) == 0  # closes the recording (a busy machine: it may take a second)
    assert outputs(tmp_path) == {"x": 0.0, "y": 0.0}
    rec = next(r for r in RunIndex(d.dir / "runs", d.axis).runs() if r["run_id"] == res.run["run_id"])
    assert rec["outcome"].startswith("finished"), rec
    ticks = res.seq.size  # the run's ticks that ran (a loaded machine may miss some: they are in neither)
    assert rec["ticks"] == ticks
    f = read_run(rec["file"])
    for a in ("x", "y"):
        for ent in ("position/setpoint", "voltage", "error"):
            tick, _, _ = f.scalars[f"{a}/{ent}"]
            assert np.array_equal(tick, np.arange(ticks)), (a, ent)
    ptick, xy = f.points[f"{d.axis}/path/setpoint"]
    assert np.array_equal(ptick, np.arange(ticks))
    f32 = np.float32  # Rerun keeps 2-D positions in float32
    assert np.array_equal(xy[:, 0], f.scalars["x/position/setpoint"][2].astype(f32))
    assert np.array_equal(xy[:, 1], f.scalars["y/position/setpoint"][2].astype(f32))
    assert f.properties["axes"] == ["x", "y"]
    m = rec["metrics"]["axes"]
    assert set(m) == {"x", "y"} and all(m[a]["rms_error_nm"] < 50.0 for a in m)  # ~0.5 nm quiet; the bench quotes it


def test_a_fault_on_y_brings_x_to_its_safe_output_in_the_same_tick(stage, tmp_path):
    # y's sensor drops out at loop time 3 s, in the middle of a 20 s scan. The scan stays 20–100 nm
    # from 0 on both axes (centred at 60 nm), so x is away from its safe 0 V whenever the trip
    # comes: about the origin, as an earlier version scanned, the trip found x within 0.05 V of 0
    # at one of its zero crossings now and then (a CI run), and the same-tick ramp could not be told
    d = stage({"faults": [{"kind": "dropout", "start_s": 3.0, "duration_s": 1.0}]})
    q, sub = collect_telemetry(d)
    slow = {"kind": "lissajous", "center_nm": [60.0, 60.0], "amplitude_nm": [40.0, 40.0], "frequency_hz": [5.0, 4.0],
            "duration_s": 20.0}
    accepted = d.get("run", {"schema": 1, "trajectory": slow})
    assert accepted["ok"], accepted
    ev = d.wait_event(lambda e: e["kind"] == "state" and e.get("to") == "fault", 30.0)
    assert ev["fault"]["code"] == "sensor_nonfinite" and ev["fault"]["axis"] == "y"
    st = d.wait_fault("sensor_nonfinite")
    assert st["fault"]["axis"] == "y" and st["axes"]["x"]["voltage_v"] == 0.0 and st["axes"]["y"]["voltage_v"] == 0.0
    deadline = time.monotonic() + 5.0
    batches = drain(q)
    while time.monotonic() < deadline and not any((b.axis("x")["state"] == State.FAULT).any() for b in batches):
        try:
            batches.append(telemetry.decode(q.get(timeout=0.5)))
        except queue.Empty:
            pass
    sub.undeclare()
    seq = np.concatenate([b.seq for b in batches])
    x = {k: np.concatenate([b.axis("x")[k] for b in batches]) for k in ("voltage_v", "u_v_per_s", "state")}
    y = {k: np.concatenate([b.axis("y")[k] for b in batches]) for k in ("read_status", "state")}
    order = np.argsort(seq)
    seq, x, y = seq[order], {k: v[order] for k, v in x.items()}, {k: v[order] for k, v in y.items()}
    bad = np.flatnonzero(y["read_status"] != 0)
    assert bad.size > 6
    k_trip = bad[0] + 5  # the sixth reading in a row without a value: safety.max_bad_readings = 5
    assert np.all(np.diff(bad[:6]) == 1)
    v_before = x["voltage_v"][k_trip - 1]
    assert abs(v_before) > 0.05  # x was away from 0 V, scanning
    # in the trip tick itself x already ramps to safe: its u is the ramp's, its step the slew limit
    assert x["u_v_per_s"][k_trip] == pytest.approx((0.0 - v_before) / DT)
    assert x["voltage_v"][k_trip] == pytest.approx(v_before - np.sign(v_before) * min(abs(v_before), SLEW_STEP_V))
    assert x["u_v_per_s"][k_trip - 1] != pytest.approx((0.0 - x["voltage_v"][k_trip - 2]) / DT)
    assert x["state"][k_trip + 1] == State.FAULT and y["state"][k_trip + 1] == State.FAULT
    assert d.terminate(timeout_s=10) == 0  # a busy machine: the recording's close may take a second
    assert outputs(tmp_path) == {"x": 0.0, "y": 0.0}


def test_a_killed_loop_leaves_every_axis_of_the_stage_at_its_safe_output(stage, tmp_path):
    """kill -9 of the loop process mid-scan: the recovery path drives every axis's output register
    to 0 V (each axis's own driver), the fault is reported, and reset starts a new loop."""
    import os
    import signal

    d = stage()
    slow = {"kind": "lissajous", "amplitude_nm": [60.0, 60.0], "frequency_hz": [5.0, 4.0], "duration_s": 20.0}
    assert d.get("run", {"schema": 1, "trajectory": slow})["ok"]
    d.wait_event(lambda e: e["kind"] == "run_started")
    for _ in range(2000):  # the scan has moved both outputs away from 0 V
        out = outputs(tmp_path)
        if abs(out["x"]) > 0.5 and abs(out["y"]) > 0.5:
            break
    assert abs(out["x"]) > 0.5 and abs(out["y"]) > 0.5, out
    os.kill(d.status()["loop"]["pid"], signal.SIGKILL)
    ev = d.wait_event(lambda e: e["kind"] == "output_safe", 30.0)
    assert "x 0 V, y 0 V" in ev["cause"]  # the recovery path says it for every axis
    st = d.status()
    assert st["state"] == "fault" and st["fault"]["code"] == "loop_died"
    assert outputs(tmp_path) == {"x": 0.0, "y": 0.0}
    assert d.cmd("reset")["state"] == "idle"
    assert d.terminate(timeout_s=10) == 0
    assert outputs(tmp_path) == {"x": 0.0, "y": 0.0}


def test_streamed_setpoints_per_axis_and_what_a_stage_refuses(stage, tmp_path):
    d = stage()
    assert d.cmd("stream")["ok"]
    def put_until(position_nm: dict, applied) -> dict:
        # setpoints coalesce (the newest wins, docs/protocol.md): put until the loop has applied it
        for _ in range(200):
            d.session.put(f"piezod/{d.axis}/setpoint", json.dumps({"schema": 1, "position_nm": position_nm}))
            ax = d.status()["axes"]
            if applied(ax):
                return ax
        raise AssertionError(f"setpoint {position_nm} not applied: {ax}")

    put_until({"x": 20.0, "y": -15.0}, lambda ax: ax["y"]["setpoint_nm"] == -15.0)
    ax = put_until({"y": -10.0}, lambda ax: ax["y"]["setpoint_nm"] == -10.0)
    assert ax["x"]["setpoint_nm"] == 20.0 and ax["y"]["setpoint_nm"] == -10.0  # x kept its last
    assert d.cmd("hold")["ok"]
    # piezoctl streams a file with one column per axis, paced by t_s
    import sys
    from pathlib import Path

    sp = tmp_path / "xy.csv"
    sp.write_text("t_s,x_nm,y_nm\n" + "".join(f"{i * 0.01:.2f},{5.0 * i},{-2.0 * i}\n" for i in range(6)))
    piezoctl = Path(sys.executable).parent / "piezoctl"
    r = tied_run([str(piezoctl), "--connect", d.endpoint, "--stage", d.axis, "--json", "stream", str(sp)],
                 capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    st = d.status()
    assert st["state"] == "holding"
    assert st["axes"]["x"]["setpoint_nm"] == 25.0 and st["axes"]["y"]["setpoint_nm"] == -10.0  # the last line, held
    bad = tmp_path / "bad.csv"
    bad.write_text("0.0,1.0\n0.01,2.0,3.0,4.0\n")
    r = tied_run([str(piezoctl), "--connect", d.endpoint, "--stage", d.axis, "stream", str(bad)],
                 capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "line 2" in r.stderr and "x_nm,y_nm" in r.stderr
    assert d.status()["state"] == "holding"
    # refusals, each naming the axis or the constraint; the daemon stays up
    bad = d.get("run", {"schema": 1, "trajectory": {"kind": "trapezoid"}})
    assert bad["code"] == "trajectory" and "a stage of 2 axes" in bad["message"]
    bad = d.get("run", {"schema": 1, "trajectory": {"kind": "raster", "line_rate_hz": 4000.0}})
    assert bad["code"] == "trajectory" and "axis x" in bad["message"], bad
    bad = d.get("run", {"schema": 1, "trajectory": {"axes": {"z": {"kind": "sine"}}}})
    assert bad["code"] == "trajectory" and "z" in bad["message"]
    bad = d.get("calibrate", {"schema": 1})
    assert bad["code"] == "not_applicable" and "2 axes" in bad["message"]
    bad = d.get("profile", {"schema": 1, "op": "use", "name": "p"})
    assert bad["code"] == "not_applicable"
    # a per-axis run: x a sine, y not named — y holds where it is
    y_before = d.status()["axes"]["y"]["position_nm"]
    with Client(d.axis, [d.endpoint]) as c:
        res = c.run_and_wait({"axes": {"x": {"kind": "sine", "amplitude_nm": 50.0, "frequency_hz": 20.0,
                                             "duration_s": 0.1}}})
    assert res.finished
    assert np.ptp(res.axes["x"]["setpoint_nm"]) > 90.0
    assert np.ptp(res.axes["y"]["setpoint_nm"]) == 0.0
    assert abs(res.axes["y"]["setpoint_nm"][0] - y_before) < 2.0  # its reading when accepted (noise 1/3 nm rms)
    # a table from CSV, one column per axis, sent by the client as the daemon's stage path
    csv = tmp_path / "square.csv"
    csv.write_text("t_s,x_nm,y_nm\n0,0,0\n0.01,20,-10\n0.02,40,0\n0.03,20,10\n0.04,0,0\n")
    with Client(d.axis, [d.endpoint]) as c:
        res = c.run_and_wait(str(csv))
    assert res.finished and res.run["trajectory"]["kind"] == "table"
    # every tick that ran has the table's value at its reading's instant (the setpoint column is
    # y_m there), the approach before it: a busy machine's missed ticks may skip the peaks (the
    # reference index counts deadlines), never shift them
    start = next(e for e in res.events if e["kind"] == "run_started")
    approach_s = res.run["trajectory"].get("approach_s", 0.0)
    tm = res.axes["x"]["measured_at_s"] - start["t_s"] - approach_s  # [s] into the table
    on = tm >= 0.0
    assert on.sum() >= 10
    for a, col in (("x", [0.0, 20.0, 40.0, 20.0, 0.0]), ("y", [0.0, -10.0, 0.0, 10.0, 0.0])):
        table = np.interp(tm[on], [0.0, 0.01, 0.02, 0.03, 0.04], col)
        np.testing.assert_allclose(res.axes[a]["setpoint_nm"][on], table, atol=1e-6, err_msg=a)
    assert d.terminate(timeout_s=10) == 0  # a busy machine: the recording's close may take a second
    assert outputs(tmp_path) == {"x": 0.0, "y": 0.0}


@pytest.mark.parametrize("kind", ["raster", "lissajous"])
def test_a_plain_zenoh_client_runs_a_two_axis_scan(stage, kind):
    """tools/examples/plain_stage_client.py: written from docs/protocol.md ("Stages"), no piezod import."""
    import sys
    from pathlib import Path

    d = stage()
    script = Path(__file__).resolve().parents[2] / "tools" / "examples" / "plain_stage_client.py"
    assert "import piezod" not in script.read_text() and "from piezod" not in script.read_text()
    r = tied_run([sys.executable, "-I", str(script), d.endpoint, kind], capture_output=True, text=True,
                 timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["stage"] == d.axis and out["axes"] == ["x", "y"] and out["end"] == "run_finished"
    assert out["contiguous"] and out["every_axis"] and not out["piezod_imported"]
    assert 0 < out["ticks"] <= out["planned_ticks"]  # the ticks that ran (a loaded machine may miss some)
    assert all(math.isfinite(v) and v < 50.0 for v in out["rms_error_nm"].values())  # a busy machine misses ticks


def test_the_shipped_xy_stage_runs_a_raster_from_piezoctl(daemon_factory, tmp_path):
    """tools/config/sim-stage-xy.yaml as shipped (its port and runs_dir moved for the test), then
    `piezoctl --json run raster --follow` exactly as the README gives it (no --axis: it finds the
    only daemon up)."""
    import sys
    from pathlib import Path

    import yaml

    shipped = Path(__file__).resolve().parents[2] / "tools" / "config" / "sim-stage-xy.yaml"
    cfg = yaml.safe_load(shipped.read_text())
    for a in cfg["axes"]:
        cfg["axes"][a]["driver_config"]["state_file"] = str(tmp_path / f"{a}.bin")
    cfg.update({"safety": {"max_gap_s": 2.0, "max_error_nm": None}, "supervision": {"loop_dead_s": 10.0}})
    cfg["axis"] = cfg.pop("stage")  # the harness names the daemon with `axis`
    del cfg["zenoh"], cfg["runs_dir"]  # the harness gives its own port and directory
    d = daemon_factory(cfg)
    assert d.axis == "xy"
    piezoctl = Path(sys.executable).parent / "piezoctl"
    r = tied_run([str(piezoctl), "--connect", d.endpoint, "--json", "run", "raster", "--follow"],
                 capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["end"] == "run_finished" and set(out["axes"]) == {"x", "y"}
    for a in ("x", "y"):
        assert 0 < out["axes"][a]["rms_error_nm"] < 50.0  # ~0.5 nm on a quiet machine (the bench quotes it)
    assert d.terminate(timeout_s=10) == 0
    assert outputs(tmp_path) == {"x": 0.0, "y": 0.0}


def test_a_run_with_a_start_time_records_its_skew_and_the_clock(stage):
    d = stage()
    start_at = time.time() + 1.0
    with Client(d.axis, [d.endpoint]) as c:
        res = c.run_and_wait({"kind": "lissajous", "duration_s": 0.05}, start_at=start_at)
    started = next(e for e in res.events if e["kind"] == "run_started")
    assert 0.0 <= started["start_skew_s"] < 0.05  # the first tick at or after start_at (a few missed at most)
    assert d.terminate(timeout_s=10) == 0  # a busy machine: the recording's close may take a second
    rec = next(r for r in RunIndex(d.dir / "runs", d.axis).runs() if r["run_id"] == res.run["run_id"])
    start = rec["start"]
    assert start["start_at"] == start_at and start["skew_s"] == pytest.approx(started["start_skew_s"])
    assert start["started_unix"] == pytest.approx(start_at + start["skew_s"])
    assert set(start["clock"]) >= {"synchronized"}  # the kernel's view (adjtimex), whatever it is here
    assert read_run(rec["file"]).properties["start"]["start_at"] == start_at
