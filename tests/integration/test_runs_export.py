"""piezod.runs against real daemons: a run's recording loaded back equals the telemetry the client
received, tick for tick (a finished run, a kill -9'd daemon's run, a 2-axis stage's run), the
exports read back with their own libraries, and ``piezoctl export`` — through the daemon and with
``--runs-dir`` — with its refusals (exit 2, a message, no traceback)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from piezod import runs
from piezod.client import Client, concat, wait_until
from piezod.testing import tied_run

PIEZOCTL = Path(sys.executable).parent / "piezoctl"
PER_AXIS = ("setpoint_nm", "position_nm", "error_nm", "voltage_v", "z")
SHARED = ("lateness_us", "compute_us")


# a loaded test machine stalls the loop now and then: a stall or a burst of missed ticks must not
# end these runs with a fault (loop_stall, tracking_error) — they are about the recording, not timing
STEADY = {"safety": {"max_gap_s": 2.0, "max_error_nm": None}, "supervision": {"loop_dead_s": 10.0}}


def assert_rows_equal(table, telemetry: dict, n: int | None = None, prefix: str = "") -> None:
    """The table's rows (its first n) equal the telemetry's, column by column (NaN where NaN)."""
    n = table.num_rows if n is None else n
    for col in PER_AXIS + (SHARED if not prefix else ()):
        got = table.column(prefix + col).to_numpy()[:n]
        want = np.asarray(telemetry[col][:n], dtype=np.float64)
        if col in SHARED:  # the telemetry sends these as float32, the recording keeps the loop's float64
            np.testing.assert_array_equal(got.astype(np.float32), telemetry[col][:n], err_msg=col)
        elif col == "error_nm":  # the recording's is position − setpoint, computed again by the logger
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, err_msg=col)
        else:
            np.testing.assert_array_equal(got, want, err_msg=col)  # NaN where the telemetry has NaN
    t_tel = telemetry["t_s"][:n]
    t = table.column("t_s").to_numpy()[:n]
    # loop time against run time from the run's first tick (the recording's time is integer ns)
    np.testing.assert_allclose(t - t[0], t_tel - t_tel[0], rtol=0, atol=1e-9 + 1e-12)
    np.testing.assert_array_equal(table.column("tick").to_numpy()[:n], np.arange(n))


def piezoctl(*args: str) -> subprocess.CompletedProcess:
    return tied_run([str(PIEZOCTL), *args], capture_output=True, text=True, timeout=120)


def test_a_finished_run_loads_as_the_telemetry_received_and_exports_through_the_daemon(daemon_factory, tmp_path):
    d = daemon_factory(STEADY)
    with Client(d.axis, connect=[d.endpoint]) as c:
        res = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.1})
        rid = res.run["run_id"]
        # the daemon closes the recording just after the run's end: then the index has its ticks
        assert wait_until(lambda: next(r for r in c.runs() if r["run_id"] == rid)["ticks"] is not None, 30)
    assert res.finished, res.end_event
    out = tmp_path / "run.parquet"
    r = piezoctl("--axis", d.axis, "--connect", d.endpoint, "--json", "export", rid, "--format", "parquet",
                 "--out", str(out))
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["file"] == str(out) and doc["rows"] == res.seq.size and doc["incomplete"] is False
    assert d.terminate(timeout_s=10) == 0
    table = runs.load(rid, runs_dir=d.dir / "runs")
    assert table.num_rows == res.seq.size == res.telemetry["t_s"].size
    assert table.column_names == list(runs.COLUMNS)
    assert_rows_equal(table, res.telemetry)
    props = runs.properties(table)
    assert props["run_id"] == rid and props["axis"] == d.axis and props["incomplete"] is False
    assert props["controller"]["controller"] == "fl" and props["trajectory"]["kind"] == "trapezoid"
    assert props["outcome"].startswith("finished") and props["rate_hz"] == 10_000
    assert np.isnan(res.telemetry["position_nm"]).sum() == np.isnan(table.column("position_nm").to_numpy()).sum()
    # what piezoctl wrote through the daemon (the file named by its runs reply) is that same table
    back = pq.read_table(out)
    assert back.column_names == table.column_names and back.schema.equals(table.schema)  # names, types, units
    for name in table.column_names:
        np.testing.assert_array_equal(back.column(name).to_numpy(), table.column(name).to_numpy())  # NaN-aware
    assert runs.properties(back) == runs.properties(table) and runs.properties(back)["run_id"] == rid


def test_a_kill_9_run_loads_incomplete_as_a_prefix_of_the_telemetry(daemon_factory):
    d = daemon_factory(STEADY)
    batches: list = []
    lock = threading.Lock()
    started: dict = {}
    with Client(d.axis, connect=[d.endpoint]) as c:
        c.on_events(lambda e: started.setdefault("t", e["t_s"]) if e["kind"] == "run_started" else None)

        def on_batch(b):
            with lock:
                batches.append(b)

        c.on_telemetry(on_batch)
        run = c.run({"kind": "sine", "amplitude_nm": 50, "frequency_hz": 10, "duration_s": 30})
        seen = [0]

        def complete_ticks() -> int:  # load reads the open file as it is (or a repaired copy of it)
            try:
                seen[0] = runs.load(Path(run["file"])).num_rows
            except runs.RunsError:  # not there yet, or no tick in it yet
                pass
            return seen[0]

        # killed once the recording holds 5 000 complete ticks (every signal of them): whatever the machine's speed
        assert wait_until(lambda: complete_ticks() >= 5_000, 60), seen
        os.kill(d.proc.pid, signal.SIGKILL)
        d.proc.wait(timeout=10)
        with lock:
            tel, _ = concat(list(batches))
    keep = tel["t_s"] >= started["t"] - 1e-12  # the run's ticks, from its first
    tel = {k: v[keep] for k, v in tel.items()}
    table = runs.load(run["run_id"], runs_dir=d.dir / "runs")
    props = runs.properties(table)
    assert props["incomplete"] is True and props["incomplete_why"]
    assert props["trajectory"]["kind"] == "sine" and props["run_id"] == run["run_id"]
    assert table.num_rows >= seen[0] >= 5_000  # at least what was there before the kill
    n = min(table.num_rows, tel["t_s"].size)  # the logger may have written a batch the client had not yet received
    assert n >= 5_000, (table.num_rows, tel["t_s"].size)
    assert_rows_equal(table, tel, n)
    np.testing.assert_array_equal(table.column("tick").to_numpy(), np.arange(table.num_rows))  # no gap
    assert np.isfinite(table.column("voltage_v").to_numpy()).all()  # a cut batch was dropped, not padded


def test_a_stage_run_has_per_axis_columns_equal_to_each_axis_telemetry(daemon_factory, tmp_path):
    axes = {"x": {"driver_config": {"sensor": {"seed": 1}, "state_file": str(tmp_path / "x.bin")}},
            "y": {"driver_config": {"sensor": {"seed": 2}, "coupling": {"x": 0.02},
                                    "state_file": str(tmp_path / "y.bin")}}}
    d = daemon_factory({"axes": axes, **STEADY})
    with Client(d.axis, connect=[d.endpoint]) as c:
        res = c.run_and_wait({"kind": "lissajous", "amplitude_nm": [60.0, 40.0], "frequency_hz": [20.0, 15.0],
                              "duration_s": 0.15})
    assert res.finished, res.end_event
    assert d.terminate(timeout_s=10) == 0
    table = runs.load(res.run["run_id"], runs_dir=d.dir / "runs")
    assert table.column_names == ["tick", "t_s", *(f"x_{c}" for c in PER_AXIS), *(f"y_{c}" for c in PER_AXIS),
                                  *SHARED]
    assert table.num_rows == res.seq.size
    for a in ("x", "y"):
        assert_rows_equal(table, res.axes[a], prefix=f"{a}_")
    for col in SHARED:  # the tick's own timing, the same for every axis
        np.testing.assert_array_equal(table.column(col).to_numpy().astype(np.float32), res.axes["x"][col])
        np.testing.assert_array_equal(res.axes["x"][col], res.axes["y"][col])
    props = runs.properties(table)
    assert props["axes"] == ["x", "y"] and props["axis"] == d.axis and props["incomplete"] is False
    assert runs.units(table)["y_voltage_v"] == "V" and runs.units(table)["x_position_nm"] == "nm"


# -- piezoctl export --runs-dir: real subprocesses, no daemon -------------------------------------
@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory):
    """An axis named with a '-' and three runs: one recorded, one deleted by retention, one whose
    file is gone."""
    from piezod.runlog.index import RunIndex
    from piezod.runlog.recorder import RunRecorder

    base = tmp_path_factory.mktemp("runs")
    axis = "stage-a"
    index = RunIndex(base, axis)
    ids = [f"{axis}-20250101T120000-{i:04d}" for i in (1, 2, 3)]
    rng = np.random.default_rng(7)
    n = 3000
    t = 50.0 + np.arange(n) * 1e-4
    sp = 80.0 * np.sin(2 * np.pi * 20 * (t - t[0]))
    pos = sp + rng.normal(0, 0.3, n)
    pos[rng.random(n) < 0.02] = np.nan
    cols = {"t_s": t, "setpoint_nm": sp, "position_nm": pos, "error_nm": pos - sp, "voltage_v": sp / 10,
            "z": np.tanh(sp / 80), "lateness_us": rng.random(n).astype(np.float32),
            "compute_us": rng.random(n).astype(np.float32)}
    for rid in ids:
        index.started(rid, axis, {"kind": "sine"}, n * 1e-4, {"profile": "lab-plate"})
        rec = RunRecorder(index.rrd_path(rid), rid, axis, {"controller": {"controller": "fl"}, "axes": [axis]},
                          float(t[0]))
        rec.write(cols)
        rec.close()
        index.ended(rid, "finished: trajectory finished", {}, n)
    index.deleted(ids[1], "max_total_gb", 1)
    index.rrd_path(ids[1]).unlink()
    index.rrd_path(ids[2]).unlink()
    return base, ids


def test_piezoctl_export_with_runs_dir_writes_a_csv_and_its_sidecar(runs_dir, tmp_path):
    base, ids = runs_dir
    out = tmp_path / "run.csv"
    r = piezoctl("export", ids[0], "--format", "csv", "--out", str(out), "--runs-dir", str(base))
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("\n") == 1 and str(out) in r.stdout and "3000 rows" in r.stdout
    assert "incomplete" not in r.stdout
    side = json.loads(Path(str(out) + ".json").read_text())
    assert side["properties"]["run_id"] == ids[0] and side["rows"] == 3000
    import pyarrow.csv as pacsv

    back = pacsv.read_csv(out)
    table = runs.load(ids[0], runs_dir=base)
    assert back.column_names == table.column_names
    for name in table.column_names:
        np.testing.assert_array_equal(back.column(name).to_numpy(), table.column(name).to_numpy())


@pytest.mark.parametrize(("what", "args", "needles"), [
    ("not a run id", ["nonsense"], ["'nonsense'", "not a run id"]),
    ("unknown run", ["stage-a-20250101T120000-0009"], ["stage-a-20250101T120000-0009", "no such run",
                                                       "stage-a-20250101T120000-0001"]),
    ("unknown axis", ["zz-20250101T120000-0001"], ["zz-20250101T120000-0001", "no run index"]),
    ("deleted by retention", ["stage-a-20250101T120000-0002"], ["stage-a-20250101T120000-0002", "retention"]),
    ("file gone", ["stage-a-20250101T120000-0003"], ["stage-a-20250101T120000-0003", "is not there"]),
    ("no such directory", ["stage-a-20250101T120000-0001", "--out-dir", "missing/run.parquet"],
     ["does not exist"]),
    ("a directory", ["stage-a-20250101T120000-0001", "--out-dir", ""], ["is a directory"]),
    ("unknown format", ["stage-a-20250101T120000-0001", "--format", "xlsx"], ["invalid choice", "xlsx"]),
])
def test_piezoctl_export_refuses_with_exit_2_and_a_message(runs_dir, tmp_path, what, args, needles):
    base, _ = runs_dir
    out = tmp_path / "run.parquet"
    if "--out-dir" in args:  # the output path under test, relative to tmp_path
        out = tmp_path / args[args.index("--out-dir") + 1]
        args = args[:args.index("--out-dir")]
    fmt = [] if "--format" in args else ["--format", "parquet"]
    r = piezoctl("export", *args, *fmt, "--out", str(out), "--runs-dir", str(base))
    assert r.returncode == 2, (what, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and r.stdout == ""
    for needle in needles:
        assert needle in r.stderr, (what, r.stderr)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written, not even a temporary file


@pytest.fixture(autouse=True)
def _no_rerun_analytics(monkeypatch):
    monkeypatch.setenv("RERUN_ANALYTICS", "0")
