"""piezocal identify --from-run: a profile from a past run's recording (docs/identify.md#from-a-recorded-run).

The run: the daemon on the sim twin with the open-loop controller (the linear inverse of lab-plate's
gain, so the voltage path is the trajectory's, mapped), at 1 kHz — each tick holds the drive for
1 ms, as ``piezocal collect`` does, so the plate's 59 µs envelope has settled when it is read —
along a table trajectory whose voltage is the collect excitation (two full cycles over ±9.8 V,
then minor loops). A closed-loop trapezoid would pin the voltage to the path the controller needs
for a few setpoints: one loop, few reversals, a weak identification; open loop over most of the
range shows the whole family of loops, so the twin's parameters come back as from a CSV.
"""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from piezod.client import Client
from piezod.control.baselines import linear_gain
from piezod.identify.data import excitation
from piezod.model.profile import load_profile
from piezod.runlog.index import RunIndex
from piezod.runlog.recorder import RunRecorder
from piezod.testing import tied_run

PIEZOCAL = Path(sys.executable).parent / "piezocal"
SIGMA = 1.0 / 3.0  # the MSN-400 emulator's default noise
RATE_HZ = 1000.0
POINTS = 800  # per full-range sweep: ~7.8 s of run at 1 kHz
RANGE_V = 9.8


def piezocal(*args, timeout=600):
    return tied_run([str(PIEZOCAL), *args], capture_output=True, text=True, timeout=timeout)


def excitation_table() -> list[list[float]]:
    """The collect excitation's vertices as a table of setpoints [t_s, position_nm] whose open-loop
    voltage (x = v_min + (y_m − y(v_min))/G, lab-plate's chord) is that excitation."""
    gain, v0, y0 = linear_gain(load_profile("lab-plate"))
    v = excitation(-RANGE_V, RANGE_V, 2, POINTS)
    turn = np.flatnonzero(np.diff(np.sign(np.diff(v))) != 0) + 1
    idx = np.concatenate([[0], turn, [v.size - 1]])
    hold = 0.02  # s at the start: the loop's grace
    t = hold + idx / RATE_HZ
    return [[0.0, y0 + gain * (v[0] - v0)]] + [[float(ti), float(y0 + gain * (v[i] - v0))] for ti, i in zip(t, idx,
                                                                                                           strict=True)]


def test_identify_from_recorded_runs(daemon_factory, tmp_path):
    """One daemon, two runs (open loop over the range; a short FL trapezoid), then everything read
    from the runs directory the daemon left, after it has ended."""
    import hashlib

    from piezod.runlog.fromrun import dataset_from_run
    from piezod.runlog.read import read_run

    d = daemon_factory({"rate_hz": RATE_HZ, "controller": {"kind": "open"},
                        "safety": {"max_error_nm": None, "position_limits_nm": [-300.0, 300.0]}})
    with Client(d.axis, connect=[d.endpoint]) as c:
        res = c.run_and_wait({"kind": "table", "points": excitation_table()})
    assert res.finished, res.end_event
    assert d.terminate(timeout_s=10) == 0  # closes the recording
    runs, axis, run_id = d.dir / "runs", d.axis, res.run["run_id"]
    rrd = runs / axis / f"{run_id}.rrd"

    # the dataset: each reading with the voltage written at the tick before (held until the reading)
    data = dataset_from_run(runs, run_id, axis)
    f = read_run(rrd)
    v_tick, t, v = f.scalars[f"{axis}/voltage"]
    y_tick, y_t, y = f.scalars[f"{axis}/position/measured"]
    # pairs of consecutive ticks only: a deadline a busy machine missed leaves no pair across it
    at = {int(k): i for i, k in enumerate(v_tick)}
    pairs = [(at[int(k) - 1], j) for j, k in enumerate(y_tick) if int(k) - 1 in at and np.isfinite(y[j])]
    np.testing.assert_array_equal(data.voltage_v, v[[i for i, _ in pairs]])
    np.testing.assert_array_equal(data.displacement_nm, y[[j for _, j in pairs]])
    np.testing.assert_array_equal(data.t_s, y_t[[j for _, j in pairs]])
    assert data.sha256 == hashlib.sha256(rrd.read_bytes()).hexdigest() and data.path == str(rrd)

    # identify: the twin's parameters, as from collect's CSV (tests/cli/test_piezocal_identify.py)
    prof = tmp_path / "from-run.yaml"
    r = piezocal("identify", "--from-run", run_id, "--runs-dir", str(runs), "--out", str(prof), "--json",
                 "--seed", "3")  # no --axis: found in any axis under --runs-dir
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    truth = load_profile("sim-twin").params.normalized().as_dict()
    found = report["normalized"]
    weak = set(report["weakly_identified"])
    for name, value in truth.items():
        if name not in weak:
            assert found[name] == pytest.approx(value, rel=0.01), name
    assert report["rmse_nm"] == pytest.approx(SIGMA, rel=0.10)  # the residual is the sensor noise
    assert report["class"] == "I" and report["bibo_stable"]
    assert report["samples"] >= 3000  # of ~7 800 ticks: what a busy machine's missed deadlines leave

    # the profile's provenance: the run, its recording and the recording's sha256
    pv = yaml.safe_load(prof.read_text())["provenance"]
    assert pv["data_file"] == str(rrd) and pv["data_sha256"] == data.sha256
    col = pv["collect"]
    assert col["source"] == "run" and col["run_id"] == run_id and col["axis"] == axis and col["rrd"] == str(rrd)
    assert col["rate_hz"] == RATE_HZ and col["controller"]["controller"] == "open"
    assert col["trajectory"]["kind"] == "table" and col["driver"] == "sim"
    assert piezocal("check", str(prof)).returncode == 0

    # an unknown id: exit 2, the runs there named; an axis with no runs: nothing created
    wrong = run_id + "x"
    r = piezocal("identify", "--from-run", wrong, "--runs-dir", str(runs), "--out", str(tmp_path / "p.yaml"))
    assert r.returncode == 2 and f"unknown run {wrong!r}" in r.stderr and run_id in r.stderr, r.stderr
    r = piezocal("identify", "--from-run", run_id, "--runs-dir", str(runs), "--axis", "nope",
                 "--out", str(tmp_path / "p.yaml"))
    assert r.returncode == 2 and "no runs recorded" in r.stderr
    assert not (runs / "nope").exists()


def test_a_closed_loop_run_is_read_the_same_way(daemon_factory, tmp_path):
    # a 0.3 s FL trapezoid at 10 kHz: voltage and displacement are there, too few reversals for a good
    # fit, but it loads and identifies (exit 0 or 1: never bad input)
    d = daemon_factory()
    with Client(d.axis, connect=[d.endpoint]) as c:
        res = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.3})
    assert d.terminate(timeout_s=10) == 0
    r = piezocal("identify", "--from-run", res.run["run_id"], "--runs-dir", str(d.dir / "runs"), "--axis", d.axis,
                 "--out", str(tmp_path / "c.yaml"), "--particles", "6", "--iters", "2", "--json")
    assert r.returncode in (0, 1), r.stderr
    doc = json.loads(r.stdout)
    assert doc["samples"] >= 300  # of 3 000 ticks: whatever missed deadlines leave, it is read


def _fake_run(runs: Path, axis: str, run_id: str, n: int, position=True) -> Path:
    index = RunIndex(runs, axis)
    index.started(run_id, axis, {"kind": "sine"}, n / 1000.0, {})
    rec = RunRecorder(index.rrd_path(run_id), run_id, axis, {"rate_hz": 1000.0}, 0.0)
    t = np.arange(n) / 1000.0
    v = np.sin(2 * np.pi * t)
    nan = np.full(n, np.nan)
    rec.write({"t_s": t, "position_nm": 12.0 * v if position else nan, "setpoint_nm": 12.0 * v, "error_nm": nan,
               "voltage_v": v, "z": nan, "lateness_us": nan, "compute_us": nan})
    rec.close()
    index.ended(run_id, "finished", {}, n)
    return index.rrd_path(run_id)


@pytest.mark.parametrize(("n", "position", "needle"), [
    (1000, False, "no position_nm"),
    (100, True, "too few to identify"),
])
def test_a_run_without_the_data_exits_2_and_says_why(tmp_path, n, position, needle):
    runs = tmp_path / "runs"
    rrd = _fake_run(runs, "x", "r-1", n, position)
    r = piezocal("identify", "--from-run", "r-1", "--runs-dir", str(runs), "--out", str(tmp_path / "p.yaml"))
    assert r.returncode == 2 and needle in r.stderr and str(rrd) in r.stderr, r.stderr
    assert not (tmp_path / "p.yaml").exists()


def test_a_deleted_recording_exits_2(tmp_path):
    runs = tmp_path / "runs"
    rrd = _fake_run(runs, "x", "r-2", 400)
    RunIndex(runs, "x").deleted("r-2", "retention", rrd.stat().st_size)
    rrd.unlink()
    r = piezocal("identify", "--from-run", "r-2", "--runs-dir", str(runs), "--out", str(tmp_path / "p.yaml"))
    assert r.returncode == 2 and "deleted" in r.stderr


def test_data_and_from_run_are_mutually_exclusive(tmp_path):
    r = piezocal("identify", "--data", "a.csv", "--from-run", "r-1", "--out", str(tmp_path / "p.yaml"))
    assert r.returncode == 2 and "not allowed with" in r.stderr
    r = piezocal("identify", "--out", str(tmp_path / "p.yaml"))
    assert r.returncode == 2 and "one of the arguments --data --from-run is required" in r.stderr
