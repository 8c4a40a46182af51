"""piezod.runs on recordings made with the daemon's own RunRecorder (seeded, synthetic): run ids,
the table of a single axis and of a stage, incomplete runs (no footer, cut mid-message, an index
without the run's end) with the original never modified, every export read back with its own
library, and the refusals — a missing optional library among them."""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from piezod import runs
from piezod.cli import EXIT_BAD_INPUT
from piezod.cli import export as cli_export
from piezod.runlog.index import RunIndex
from piezod.runlog.read import read_run
from piezod.runlog.recorder import RunRecorder
from piezod.testing import tied_run

DT_S = 1e-4
T0_S = 1234.5  # the loop's clock at the run's first tick
AXIS_COLS = ("setpoint_nm", "position_nm", "error_nm", "voltage_v", "z")


def signals(n: int, seed: int, phase: float = 0.0) -> dict[str, np.ndarray]:
    """One axis's telemetry columns as the logger hands them to the recorder (readings missing here and there)."""
    rng = np.random.default_rng(seed)
    t = T0_S + np.arange(n) * DT_S
    sp = 100.0 * np.sin(2 * np.pi * 10.0 * (t - T0_S) + phase)
    pos = sp + rng.normal(0.0, 0.3, n)
    pos[rng.random(n) < 0.02] = np.nan
    return {"t_s": t, "setpoint_nm": sp, "position_nm": pos, "error_nm": pos - sp, "voltage_v": sp / 12.0,
            "z": np.tanh(sp / 50.0), "lateness_us": rng.exponential(3.0, n).astype(np.float32),
            "compute_us": rng.normal(8.0, 0.5, n).astype(np.float32)}


def record(path: Path, per_axis: dict[str, dict], name: str | None = None, batch: int = 1000,
           close: bool = True, props: dict | None = None) -> RunRecorder:
    """Record the columns the way the logger does (batches of send_columns); per_axis: {axis: columns}."""
    axes = list(per_axis)
    name = name or axes[0]
    rec = RunRecorder(path, path.stem, name, {"controller": {"controller": "fl"}, "rate_hz": 10_000.0,
                                              "axes": axes, **(props or {})}, T0_S, axes=axes)
    n = next(iter(per_axis.values()))["t_s"].size
    for i in range(0, n, batch):
        rec.write_stage({a: {k: v[i:i + batch] for k, v in cols.items()} for a, cols in per_axis.items()})
    if close:
        rec.close()
    return rec


def same(a: pa.Table, b: pa.Table) -> bool:
    """The same columns and values, NaN where NaN (pyarrow's equals takes NaN for unequal)."""
    return a.column_names == b.column_names and all(
        np.array_equal(a.column(n).to_numpy(), b.column(n).to_numpy(), equal_nan=True) for n in a.column_names)


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """A finished run of axis 'x-1' (a '-' in its name) in a runs dir with its index."""
    base = tmp_path_factory.mktemp("runs")
    axis = "x-1"
    rid = f"{axis}-20250102T030405-0007"
    index = RunIndex(base, axis)
    cols = signals(4000, seed=3)
    index.started(rid, axis, {"kind": "sine"}, 0.4, {"profile": "lab-plate"})
    record(index.rrd_path(rid), {axis: cols})
    index.ended(rid, "finished: trajectory finished", {"rms_error_nm": 0.3}, 4000)
    return base, rid, cols


@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    path = tmp_path_factory.mktemp("stage") / "xy-20250102T030405-0001.rrd"
    per_axis = {"x": signals(2500, seed=5), "y": signals(2500, seed=6, phase=1.0)}
    record(path, per_axis, name="xy")
    return path, per_axis


def assert_table_is(table: pa.Table, per_axis: dict[str, dict], n: int | None = None) -> None:
    single_axis = len(per_axis) == 1
    for a, cols in per_axis.items():
        for c in AXIS_COLS:
            name = c if single_axis else f"{a}_{c}"
            want = cols[c][:table.num_rows if n is None else n]
            np.testing.assert_array_equal(table.column(name).to_numpy(), want, err_msg=name)  # NaN where NaN
    first = next(iter(per_axis.values()))
    k = table.num_rows
    for c in ("lateness_us", "compute_us"):
        np.testing.assert_array_equal(table.column(c).to_numpy(), first[c][:k].astype(np.float64), err_msg=c)
    np.testing.assert_array_equal(table.column("tick").to_numpy(), np.arange(k))
    np.testing.assert_allclose(table.column("t_s").to_numpy(), first["t_s"][:k] - T0_S, rtol=0, atol=1.001e-9)


# -- run ids ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("run_id", "axis", "number"), [
    ("x-20250101T120000-0001", "x", 1),
    ("stage-a-20250101T120000-0042", "stage-a", 42),
    ("a-b-c-20251231T235959-12345", "a-b-c", 12345),
    ("x-1-20250101T120000-0001", "x-1", 1),
    ("x-20250101T120000-0001-20250102T000000-0002", "x-20250101T120000-0001", 2),  # parsed from the right
])
def test_a_run_id_is_parsed_from_the_right(run_id, axis, number):
    rid = runs.parse_run_id(run_id)
    assert (rid.axis, rid.number) == (axis, number)
    assert rid.stamp == run_id.split("-")[-2]


@pytest.mark.parametrize("bad", ["", "x", "x-20250101T120000", "x-2025-0001", "-20250101T120000-0001",
                                 "x-20250101T1200-0001", "x-20250101T120000-01", "x_20250101T120000_0001", None])
def test_what_is_not_a_run_id_is_refused_by_name(bad):
    with pytest.raises(runs.RunsError, match="not a run id"):
        runs.parse_run_id(bad)


def test_a_run_id_resolves_through_its_axis_index(single):
    base, rid, cols = single
    table = runs.load(rid, runs_dir=base)
    assert_table_is(table, {"x-1": cols})
    assert table.column_names == list(runs.COLUMNS)
    props = runs.properties(table)
    assert props["run_id"] == rid and props["axis"] == "x-1" and props["axes"] == ["x-1"]
    assert props["incomplete"] is False and "incomplete_why" not in props
    assert props["controller"] == {"controller": "fl"} and props["rate_hz"] == 10_000.0
    assert props["outcome"] == "finished: trajectory finished" and props["metrics"] == {"rms_error_nm": 0.3}
    assert runs.units(table) == {"tick": "1", "t_s": "s", "setpoint_nm": "nm", "position_nm": "nm", "error_nm": "nm",
                                 "voltage_v": "V", "z": "1", "lateness_us": "us", "compute_us": "us"}
    # the same by path (a Path, or a string naming the .rrd), with the index next to it
    path = base / "x-1" / f"{rid}.rrd"
    for run in (path, str(path)):
        again = runs.load(run)
        assert same(again, table) and runs.properties(again)["outcome"] == props["outcome"]


def test_an_unknown_run_lists_the_latest_of_its_axis(single, tmp_path):
    base, rid, _ = single
    with pytest.raises(runs.RunsError) as err:
        runs.load("x-1-20250102T030405-0099", runs_dir=base)
    assert "x-1-20250102T030405-0099" in str(err.value) and rid in str(err.value) and "no such run" in str(err.value)
    with pytest.raises(runs.RunsError, match="no run index"):
        runs.load("y-20250102T030405-0001", runs_dir=base)
    assert not (base / "y").exists()  # a look-up creates nothing
    with pytest.raises(runs.RunsError, match="does not exist"):
        runs.load(rid, runs_dir=tmp_path / "nowhere")
    with pytest.raises(runs.RunsError, match="no such run in the daemon's run index"):
        runs.load(rid, index=[{"run_id": "x-1-20250102T030405-0001", "file": "f"}])


def test_a_run_without_a_file_says_why(tmp_path):
    index = RunIndex(tmp_path, "x")
    for i in (1, 2):
        index.started(f"x-20250101T000000-000{i}", "x", {}, 0.1, {})
    index.deleted("x-20250101T000000-0001", "max_age_days", 10)
    with pytest.raises(runs.RunsError, match="x-20250101T000000-0001: no recording: .*retention"):
        runs.load("x-20250101T000000-0001", runs_dir=tmp_path)
    # no end line and no file: the index says what the disk shows, not a deletion it cannot know of
    assert runs.runs("x", tmp_path)[1]["recording"].startswith("none: no recording on disk")
    with pytest.raises(runs.RunsError, match="x-20250101T000000-0002: no recording: it was not recorded "
                                             r"\(no recording on disk"):
        runs.load("x-20250101T000000-0002", runs_dir=tmp_path)
    index.started("x-20250101T000000-0004", "x", {}, 0.1, {})
    index.ended("x-20250101T000000-0004", "finished", {}, 1)
    with pytest.raises(runs.RunsError, match="x-20250101T000000-0004: its recording .* is not there"):
        runs.load("x-20250101T000000-0004", runs_dir=tmp_path)  # ended with its recording complete: removed
    with pytest.raises(runs.RunsError, match="not recorded"):  # a daemon with rerun.enabled false
        runs.load("x-20250101T000000-0003", index=[{"run_id": "x-20250101T000000-0003", "file": None}])


@pytest.mark.parametrize("content", [b"", b"not a recording at all\n" * 100])
def test_an_unreadable_file_is_named(tmp_path, content):
    path = tmp_path / "x-20250101T000000-0001.rrd"
    path.write_bytes(content)
    with pytest.raises(runs.RunsError) as err:
        runs.load(path)
    assert str(path) in str(err.value) and "cannot be read" in str(err.value)
    assert path.read_bytes() == content
    with pytest.raises(runs.RunsError, match="no such file"):
        runs.load(tmp_path / "missing.rrd")


# -- stages -----------------------------------------------------------------------------------------
def test_a_stage_has_a_column_per_axis_and_shares_the_tick_and_its_timing(stage):
    path, per_axis = stage
    table = runs.load(path)
    assert table.column_names == ["tick", "t_s", *(f"x_{c}" for c in AXIS_COLS), *(f"y_{c}" for c in AXIS_COLS),
                                  "lateness_us", "compute_us"]
    assert table.num_rows == 2500
    assert_table_is(table, per_axis)
    props = runs.properties(table)
    assert props["axes"] == ["x", "y"] and props["axis"] == "xy" and props["incomplete"] is False
    assert runs.units(table)["y_voltage_v"] == "V" and runs.units(table)["x_z"] == "1"
    rms = runs.rms_error_nm(table)
    for a in ("x", "y"):
        t, e = per_axis[a]["t_s"] - T0_S, per_axis[a]["error_nm"]
        e = e[(t >= 0.02) & np.isfinite(e)]
        assert rms[a] == pytest.approx(np.sqrt(np.mean(e * e)), rel=1e-12)


# -- incomplete runs -----------------------------------------------------------------------------------
def test_a_file_without_its_footer_loads_incomplete(tmp_path):
    path = tmp_path / "x-20250101T000000-0001.rrd"
    cols = signals(6000, seed=8)
    rec = record(path, {"x": {k: v[:4000] for k, v in cols.items()}}, close=False)
    rec.flush()
    copy = tmp_path / "copy" / path.name  # what a killed writer leaves: complete messages, no footer
    copy.parent.mkdir()
    shutil.copyfile(path, copy)
    rec.close()
    before = digest(copy)
    table = runs.load(copy)
    props = runs.properties(table)
    assert props["incomplete"] is True and "no footer" in props["incomplete_why"]
    assert table.num_rows == 4000
    assert_table_is(table, {"x": cols})
    assert digest(copy) == before and sorted(p.name for p in copy.parent.iterdir()) == [path.name]
    assert runs.properties(runs.load(path))["incomplete"] is False


def test_a_file_cut_mid_message_is_read_from_a_repaired_copy_up_to_the_cut(tmp_path):
    src = tmp_path / "x-20250101T000000-0001.rrd"
    cols = signals(10_000, seed=9)
    record(src, {"x": cols})
    size = src.stat().st_size
    uneven = 0
    for frac in (0.33, 0.35, 0.6, 0.7, 0.9):
        cut = tmp_path / f"cut-{frac}" / src.name
        cut.parent.mkdir()
        cut.write_bytes(src.read_bytes()[:int(size * frac)])
        with pytest.raises(Exception):  # noqa: B017 - Rerun's reader refuses it as it is
            read_run(cut)
        before = digest(cut)
        table = runs.load(cut)
        assert digest(cut) == before and sorted(p.name for p in cut.parent.iterdir()) == [src.name]  # never modified
        props = runs.properties(table)
        assert props["incomplete"] is True and "cut mid-message" in props["incomplete_why"]
        assert 0 < table.num_rows < 10_000
        assert_table_is(table, {"x": cols})
        for c in ("setpoint_nm", "voltage_v", "z", "lateness_us", "compute_us"):  # a cut batch: dropped, not padded
            assert np.isfinite(table.column(c).to_numpy()).all(), (frac, c)
        # the cut leaves the entities of the last batch uneven: some have its ticks, the rest not
        shutil.copyfile(cut, tmp_path / "probe.rrd")
        from piezod.runlog.repair import repair_rrd

        assert repair_rrd(tmp_path / "probe.rrd", min_free_after_bytes=0).ok
        sizes = {v[0].size for v in read_run(tmp_path / "probe.rrd").scalars.values()}
        uneven += len(sizes) > 1
    assert uneven  # at least one cut tested the trimming


def test_a_run_the_index_has_without_an_end_is_incomplete_even_repaired(tmp_path):
    index = RunIndex(tmp_path, "x")
    rid = "x-20250101T000000-0001"
    index.started(rid, "x", {}, 0.1, {})  # killed: no end; its file given a footer at the next start
    record(index.rrd_path(rid), {"x": signals(500, seed=1)})
    props = runs.properties(runs.load(rid, runs_dir=tmp_path))
    assert props["incomplete"] is True and "killed" in props["incomplete_why"] and props["outcome"] == "incomplete"
    assert runs.properties(runs.load(index.rrd_path(rid)))["incomplete"] is True  # by path: the index beside it


# -- export -------------------------------------------------------------------------------------------
def read_back(fmt: str, out: Path) -> tuple[dict[str, np.ndarray], list[str], dict]:
    """(columns, column names in order, properties) of an export, read with the format's own library."""
    if fmt == "parquet":
        t = pq.read_table(out)
        return ({n: t.column(n).to_numpy() for n in t.column_names}, t.column_names,
                json.loads(pq.read_schema(out).metadata[b"piezod"]))
    if fmt == "csv":
        t = pacsv.read_csv(out)
        side = json.loads(Path(str(out) + ".json").read_text())
        return {n: t.column(n).to_numpy() for n in t.column_names}, t.column_names, side["properties"]
    if fmt == "hdf5":
        with h5py.File(out, "r") as h5:
            g = h5["run"]
            names = list(g)
            assert names == json.loads(g.attrs["columns"])
            assert bool(g.attrs["incomplete"]) == json.loads(g.attrs["properties"])["incomplete"]
            return {n: g[n][()] for n in names}, names, json.loads(g.attrs["properties"])
    with np.load(out, allow_pickle=False) as z:
        names = [n for n in z.files if n not in ("properties", "units")]
        assert names == list(json.loads(str(z["units"][0])))
        return {n: z[n] for n in names}, names, json.loads(str(z["properties"][0]))


@pytest.mark.parametrize("fmt", runs.FORMATS)
@pytest.mark.parametrize("which", ["single", "stage-incomplete"])
def test_every_format_reads_back_as_the_table(single, tmp_path, fmt, which):
    if which == "single":
        base, rid, _ = single
        table = runs.load(rid, runs_dir=base)
    else:  # a stage's run without its footer: NaN readings, per-axis names, the incomplete flag
        path = tmp_path / "xy-20250101T000000-0001.rrd"
        rec = record(path, {"x": signals(1500, 11), "y": signals(1500, 12)}, name="xy", close=False)
        rec.flush()
        shutil.copyfile(path, tmp_path / "killed.rrd")
        rec.close()
        table = runs.load(tmp_path / "killed.rrd")
    out = tmp_path / f"run.{fmt}"
    doc = runs.export(table, fmt, out)
    assert doc["file"] == str(out) and doc["rows"] == table.num_rows and doc["columns"] == table.column_names
    assert doc["incomplete"] is runs.properties(table)["incomplete"]
    cols, names, props = read_back(fmt, out)
    assert names == table.column_names and set(cols) == set(names)
    for n in names:
        want = table.column(n).to_numpy()
        assert cols[n].dtype.kind == want.dtype.kind, n
        np.testing.assert_array_equal(cols[n], want, err_msg=n)  # exact, NaN where NaN
    assert props == runs.properties(table)
    assert np.isnan(table.column("position_nm" if which == "single" else "y_position_nm").to_numpy()).any()
    assert sorted(p.name for p in tmp_path.iterdir() if "partial" in p.name) == []


def test_units_go_with_every_format(single, tmp_path):
    base, rid, _ = single
    table = runs.load(rid, runs_dir=base)
    for fmt in runs.FORMATS:
        runs.export(table, fmt, tmp_path / f"r.{fmt}")
    assert pq.read_schema(tmp_path / "r.parquet").field("voltage_v").metadata == {b"unit": b"V"}
    side = json.loads((tmp_path / "r.csv.json").read_text())
    assert {"name": "position_nm", "unit": "nm"} in side["columns"]
    with h5py.File(tmp_path / "r.hdf5") as h5:
        assert h5["run/t_s"].attrs["unit"] == "s" and h5["run"].attrs["run_id"] == rid
    with np.load(tmp_path / "r.npz") as z:
        assert json.loads(str(z["units"][0]))["lateness_us"] == "us"


def test_export_loads_a_run_id_itself_and_checks_before_reading(single, tmp_path):
    base, rid, _ = single
    doc = runs.export(rid, "npz", tmp_path / "a.npz", runs_dir=base)
    assert doc["run_id"] == rid and doc["rows"] == 4000
    with pytest.raises(runs.RunsError, match="unknown format 'xlsx'"):
        runs.export(rid, "xlsx", tmp_path / "a.xlsx", runs_dir=base)
    with pytest.raises(runs.RunsError, match="does not exist"):
        runs.export(rid, "csv", tmp_path / "no" / "a.csv", runs_dir=base)
    with pytest.raises(runs.RunsError, match="is a directory"):
        runs.export(rid, "parquet", tmp_path, runs_dir=base)
    with pytest.raises(runs.RunsError, match="is the recording itself"):
        runs.export(base / "x-1" / f"{rid}.rrd", "parquet", base / "x-1" / f"{rid}.rrd")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]


# -- optional libraries ----------------------------------------------------------------------------------
def test_a_missing_h5py_names_the_extra_and_writes_nothing(single, tmp_path, monkeypatch, capsys):
    base, rid, _ = single
    monkeypatch.setitem(sys.modules, "h5py", None)  # import h5py now raises ImportError
    with pytest.raises(runs.MissingLibraryError) as err:
        runs.export("x-1-20250102T030405-0099", "hdf5", tmp_path / "a.h5", runs_dir=base)  # before the run's look-up
    assert "h5py" in str(err.value) and "pip install 'piezod[analysis]'" in str(err.value)
    assert isinstance(err.value, ImportError) and isinstance(err.value, runs.RunsError)
    args = argparse.Namespace(run_id=rid, format="hdf5", out=str(tmp_path / "a.h5"), runs_dir=str(base), json=False)
    assert cli_export.run(args, None) == EXIT_BAD_INPUT
    msg = capsys.readouterr().err
    assert msg.startswith("piezoctl export: ") and "h5py" in msg and "piezod[analysis]" in msg
    assert list(tmp_path.iterdir()) == []
    runs.export(rid, "parquet", tmp_path / "a.parquet", runs_dir=base)  # the other formats need no extra


def test_a_missing_pandas_names_the_extra(single, monkeypatch):
    base, rid, _ = single
    df = runs.dataframe(rid, runs_dir=base)
    assert list(df.columns) == list(runs.COLUMNS) and len(df) == 4000
    assert df.attrs["piezod"]["run_id"] == rid and df.attrs["units"]["voltage_v"] == "V"
    nan = np.isnan(runs.load(rid, runs_dir=base).column("position_nm").to_numpy())
    assert nan.any() and df["position_nm"].isna().sum() == nan.sum()
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(runs.MissingLibraryError, match=r"pandas.*pip install 'piezod\[analysis\]'"):
        runs.dataframe(rid, runs_dir=base)


def test_the_cli_offers_the_formats_piezod_runs_writes():
    assert cli_export.FORMATS == runs.FORMATS


def test_piezod_runs_imports_neither_pandas_nor_h5py(tmp_path):
    code = ("import sys; import piezod.runs, piezod.cli.export; "
            "print(sorted(m for m in ('pandas', 'h5py') if m in sys.modules))")
    r = tied_run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert r.stdout.strip() == "[]"


def test_the_example_prints_each_runs_rms_and_plots_open_against_fl(tmp_path):
    index = RunIndex(tmp_path, "x")
    want = {}
    for i, controller in enumerate(("open", "fl", "fl")):
        rid = f"x-20250101T00000{i}-0001"
        cols = signals(3000, seed=20 + i)
        index.started(rid, "x", {"kind": "trapezoid"}, 0.3, {})
        record(index.rrd_path(rid), {"x": cols}, props={"controller": {"controller": controller},
                                                        "trajectory": {"kind": "trapezoid"}})
        index.ended(rid, "finished: trajectory finished", {}, 3000)
        t, e = cols["t_s"] - T0_S, cols["error_nm"]
        e = e[(t >= 0.02) & np.isfinite(e)]
        want[rid] = (controller, np.sqrt(np.mean(e * e)))
    index.started("x-20250101T000009-0001", "x", {}, 0.1, {})
    index.deleted("x-20250101T000009-0001", "max_total_gb", 1)  # no file: not among the recorded runs
    out = tmp_path / "img" / "runs.png"
    example = Path(__file__).resolve().parents[2] / "tools" / "examples" / "analyze_runs.py"
    r = tied_run([sys.executable, str(example), "--runs-dir", str(tmp_path), "--axis", "x", "--last", "3",
                  "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rows = {ln.split()[0]: ln.split() for ln in r.stdout.splitlines() if ln.startswith("x-")}
    assert set(rows) == set(want)
    for rid, (controller, rms) in want.items():
        assert rows[rid][1] == controller and float(rows[rid][4]) == pytest.approx(rms, abs=5e-4)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = tied_run([sys.executable, str(example), "--runs-dir", str(tmp_path), "--axis", "x", "--last", "1",
                  "--out", str(tmp_path / "none.png")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no open run" in r.stderr and not (tmp_path / "none.png").exists()
