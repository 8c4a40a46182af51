"""Run data where scientists work (docs/analysis.md): a run's recording as a table, and exports.

``load(run, runs_dir=None)`` reads a run's Rerun recording (a run id, resolved through the run
index, or the path of an ``.rrd``) into a :class:`pyarrow.Table`, one row per tick::

    tick  t_s  setpoint_nm  position_nm  error_nm  voltage_v  z  lateness_us  compute_us

``t_s`` is run time [s] from the run's first tick; ``position_nm`` and ``error_nm`` are NaN where
there was no reading. A stage's run (several axes) has ``<axis>_<column>`` for the five per-axis
columns (``x_position_nm``, ``y_voltage_v``, …) and shares ``tick``, ``t_s``, ``lateness_us`` and
``compute_us``. The run's properties are the schema's metadata (``properties(table)``), with
``incomplete`` (true for a run a killed daemon left behind) and the units of every column in each
field's metadata (``unit``).

``export(table_or_run, format, out)`` writes parquet, csv (+ a ``FILE.json`` sidecar of the
properties), hdf5 or npz. pyarrow and numpy come with piezod; pandas (``dataframe``) and h5py (the
hdf5 format) are the ``analysis`` extra, imported only when used.

The recording is never modified: a file cut mid-message is repaired in a temporary copy.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import math
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from piezod.errors import PiezodError

__all__ = ["COLUMNS", "FORMATS", "MissingLibraryError", "RunId", "RunsError", "dataframe", "export", "load",
           "parse_run_id", "properties", "rms_error_nm", "runs", "units"]

DEFAULT_RUNS_DIR = "./runs"
METADATA_KEY = b"piezod"  # the schema metadata's key: the run's properties as JSON
FORMATS = ("parquet", "csv", "hdf5", "npz")
EXTRA = "pip install 'piezod[analysis]'"
HDF5_GROUP = "run"
LATEST = 5  # run ids listed when a run id is not in the index

# (entity under <axis>/, column, unit): piezod/runlog/recorder.py's SCALARS
AXIS_COLUMNS = (
    ("position/setpoint", "setpoint_nm", "nm"),
    ("position/measured", "position_nm", "nm"),
    ("error", "error_nm", "nm"),
    ("voltage", "voltage_v", "V"),
    ("hysteresis/z", "z", "1"),
)
LOOP_COLUMNS = (
    ("loop/lateness_us", "lateness_us", "us"),
    ("loop/compute_us", "compute_us", "us"),
)
COLUMNS = ("tick", "t_s", *(c for _, c, _ in AXIS_COLUMNS), *(c for _, c, _ in LOOP_COLUMNS))
UNITS = {"tick": "1", "t_s": "s", **{c: u for _, c, u in AXIS_COLUMNS + LOOP_COLUMNS}}

RUN_ID = re.compile(r"^(?P<axis>.+)-(?P<stamp>\d{8}T\d{6})-(?P<number>\d{4,})$")


class RunsError(PiezodError, ValueError):
    """A run cannot be loaded or exported: the message names the run id or file and what is wrong."""


class MissingLibraryError(RunsError, ImportError):
    """An optional library (pandas, h5py: the ``analysis`` extra) is not installed."""

    def __init__(self, library: str, needed_for: str) -> None:
        self.library = library
        super().__init__(f"{needed_for} needs {library}, which is not installed: {EXTRA}")


@dataclass(frozen=True)
class RunId:
    """A run id ``<axis>-<YYYYmmddTHHMMSS>-<NNNN>`` taken apart (the axis may contain '-')."""

    axis: str
    stamp: str
    number: int


def parse_run_id(run_id: str) -> RunId:
    """The axis, start stamp and number of a run id; RunsError if it is not one."""
    m = RUN_ID.match(run_id) if isinstance(run_id, str) else None
    if m is None:
        raise RunsError(f"{run_id!r} is not a run id (<axis>-<YYYYmmddTHHMMSS>-<NNNN>, e.g. x-20250101T120000-0001) "
                        "nor the path of an .rrd file")
    return RunId(m["axis"], m["stamp"], int(m["number"]))


def _require(library: str, needed_for: str):
    try:
        return importlib.import_module(library)
    except ImportError as exc:
        raise MissingLibraryError(library, needed_for) from exc


# -- the run index ------------------------------------------------------------------------------
def runs(axis: str, runs_dir: str | os.PathLike | None = None) -> list[dict]:
    """The run index of an axis (a stage: its name), oldest first: ``run_id``, ``outcome``, ``file``,
    ``metrics``, … (docs/protocol.md, the runs reply). Empty if the axis has no index."""
    from piezod.runlog.index import RunIndex

    base = Path(runs_dir if runs_dir is not None else DEFAULT_RUNS_DIR)
    if not (base / axis / "index.jsonl").is_file():  # RunIndex would create the directory
        return []
    return RunIndex(base, axis).runs()


def _resolve(run_id: str, runs_dir, index: list[dict] | None) -> dict:
    """The index entry of a run id, from ``index`` (a daemon's runs reply) or runs_dir's index."""
    rid = parse_run_id(run_id)
    where: str | Path
    if index is None:
        base = Path(runs_dir if runs_dir is not None else DEFAULT_RUNS_DIR)
        where = base / rid.axis / "index.jsonl"
        if not base.is_dir():
            raise RunsError(f"run {run_id}: the runs directory {base} does not exist")
        if not where.is_file():
            raise RunsError(f"run {run_id}: axis {rid.axis!r} has no run index in {base} (no {where})")
        index = runs(rid.axis, base)
    else:
        where = "the daemon's run index"
    entry = next((r for r in index if r.get("run_id") == run_id), None)
    if entry is None:
        mine = [r["run_id"] for r in index if isinstance(r.get("run_id"), str)
                and (m := RUN_ID.match(r["run_id"])) and m["axis"] == rid.axis]
        latest = ", ".join(mine[-LATEST:]) or "none"
        raise RunsError(f"run {run_id}: no such run in {where}; the latest runs of axis {rid.axis}: {latest}")
    if not entry.get("file"):
        rec = entry.get("recording")
        if entry.get("deleted"):
            why = "its recording was deleted by the retention policy (rerun.max_total_gb, rerun.max_age_days)"
        elif isinstance(rec, str) and rec.startswith("none"):
            why = f"it was not recorded ({rec.removeprefix('none: ')})"
        else:
            why = "it was not recorded (rerun.enabled: false)"
        raise RunsError(f"run {run_id}: no recording: {why}")
    return entry


# -- reading ------------------------------------------------------------------------------------
def _read(path: Path, name: str):
    """read_run of the file, or of a repaired temporary copy when it is cut mid-message; returns
    (RunFile, why it is incomplete or None)."""
    from piezod.runlog.read import read_run
    from piezod.runlog.repair import has_footer, repair_rrd

    where = str(path) if name == str(path) else f"{name}: {path}"
    why = None if has_footer(path) else "the recording has no footer (its writer was killed, or it is still open)"
    try:
        return read_run(path), why
    except Exception as first:  # noqa: BLE001 - Rerun's reader raises RuntimeError/ValueError/IndexError
        error = f"{type(first).__name__}: {first}"
    with tempfile.TemporaryDirectory(prefix="piezod-runs-") as tmp:
        copy = Path(tmp) / path.name
        try:
            shutil.copyfile(path, copy)
        except OSError as exc:
            raise RunsError(f"{where} cannot be read ({error}) nor copied to be repaired ({exc.strerror})") from exc
        res = repair_rrd(copy, min_free_after_bytes=0)
        if not res.ok:
            why = res.why.replace(f"{copy}: ", "").replace(str(copy), "the copy").replace("; left as it was", "")
            raise RunsError(f"{where} cannot be read ({error}) nor repaired ({why})")
        try:
            f = read_run(copy)
        except Exception as exc:  # noqa: BLE001
            raise RunsError(f"{where} cannot be read, even repaired: {type(exc).__name__}: {exc}") from exc
    return f, "the recording was cut mid-message (its writer was killed): read up to the cut, from a repaired copy"


def _axes(f, name: str, incomplete: str | None) -> list[str]:
    """The recording's axes: its ``axes`` property, else its ``axis``, else its entities (an axis is
    there when it has any of its per-tick entities: a calibration's voltage playback has no
    setpoint, its reference is the voltage)."""
    ends = tuple(f"/{e}" for e, _, _ in AXIS_COLUMNS)
    have = {k.rsplit(e, 1)[0] for k in f.scalars for e in ends if k.endswith(e)}
    props = f.properties
    for cand in (props.get("axes"), [props.get("axis")]):
        if isinstance(cand, list) and cand and all(isinstance(a, str) and a in have for a in cand):
            return list(cand)
    if len(have) == 1:
        return sorted(have)
    if not have and incomplete:
        raise RunsError(f"{name}: no tick in this recording yet ({incomplete}; the daemon writes a run's ticks "
                        "every 0.5 s and closes its recording just after the run's end)")
    if not have:
        raise RunsError(f"{name}: no piezod run in this recording (no <axis>/position or <axis>/voltage entity)")
    raise RunsError(f"{name}: several axes in this recording ({', '.join(sorted(have))}) and no axes property")


def _table(f, axes: list[str], meta: dict, trim: bool) -> pa.Table:
    """One row per tick of every entity; trim: drop the trailing ticks some always-written entity
    lacks (the last batch of a cut recording)."""
    ents: list[tuple[str, str | None, str]] = [(f"{a}/{e}", a, c) for a in axes for e, c, _ in AXIS_COLUMNS]
    ents += [(f"{axes[0]}/{e}", None, c) for e, c, _ in LOOP_COLUMNS]
    present = [(k, a, c) for k, a, c in ents if k in f.scalars]
    tick = _union([f.scalars[k][0] for k, _, _ in present])
    if trim and tick.size:
        last = []
        for k, _, _ in present:  # an entity with every tick up to its last is written every tick
            t = f.scalars[k][0]
            if t.size and t.size == np.searchsorted(tick, t[-1], side="right"):
                last.append(t[-1])
        if last:
            tick = tick[tick <= min(last)]
    n = tick.size
    t_s = np.full(n, np.nan)
    cols: dict[str, np.ndarray] = {}
    for k, a, c in ents:
        out = np.full(n, np.nan)
        if k in f.scalars:
            tk, tt, vv = f.scalars[k]
            if n and tk.size and tk[-1] > tick[-1]:  # trimmed
                m = np.searchsorted(tk, tick[-1], side="right")
                tk, tt, vv = tk[:m], tt[:m], vv[:m]
            if tk.size == n and (n == 0 or (tk[0] == tick[0] and tk[-1] == tick[-1])):  # every tick (unique)
                out[:] = vv
                if np.isnan(t_s).any():
                    t_s[:] = np.where(np.isnan(t_s), tt, t_s)
            else:
                i = np.searchsorted(tick, tk)
                out[i] = vv
                missing = np.isnan(t_s[i])
                t_s[i[missing]] = tt[missing]
        cols[c if a is None or len(axes) == 1 else f"{a}_{c}"] = out
    names = ["tick", "t_s"] + [c if len(axes) == 1 else f"{a}_{c}" for a in axes for _, c, _ in AXIS_COLUMNS]
    names += [c for _, c, _ in LOOP_COLUMNS]
    data = {"tick": tick.astype(np.int64), "t_s": t_s, **cols}
    fields = [pa.field(c, pa.int64() if c == "tick" else pa.float64(), nullable=False,
                       metadata={"unit": _unit(c, axes)}) for c in names]
    schema = pa.schema(fields, metadata={METADATA_KEY: json.dumps(meta, default=str)})
    return pa.Table.from_arrays([pa.array(data[c]) for c in names], schema=schema)


def _union(ticks: list[np.ndarray]) -> np.ndarray:
    """The sorted union of sorted tick arrays (most often one of them is every tick)."""
    ticks = [t for t in ticks if t.size]
    if not ticks:
        return np.empty(0, dtype=np.int64)
    lo, hi = min(int(t[0]) for t in ticks), max(int(t[-1]) for t in ticks)
    if any(t.size == hi - lo + 1 and t[0] == lo for t in ticks):
        return np.arange(lo, hi + 1, dtype=np.int64)
    return np.unique(np.concatenate(ticks))


def _unit(column: str, axes: list[str]) -> str:
    if column in UNITS:
        return UNITS[column]
    for a in axes:
        if column.startswith(a + "_") and column[len(a) + 1:] in UNITS:
            return UNITS[column[len(a) + 1:]]
    return ""


def load(run: str | os.PathLike, runs_dir: str | os.PathLike | None = None, *,
         index: list[dict] | None = None) -> pa.Table:
    """A run's recording as a table, one row per tick (module docstring; docs/analysis.md).

    run: a run id (``<axis>-<YYYYmmddTHHMMSS>-<NNNN>``), found in ``<runs_dir>/<axis>/index.jsonl``
    (runs_dir default ``./runs``) or in ``index`` (a daemon's runs reply, ``Client.runs()``); or the
    path of an ``.rrd`` (a ``pathlib.Path``, or a string ending in ``.rrd`` or naming a file).
    Raises RunsError naming the run or file and what is wrong."""
    entry: dict = {}
    if isinstance(run, os.PathLike) or (isinstance(run, str) and (run.endswith(".rrd") or
                                                                  (not RUN_ID.match(run) and Path(run).is_file()))):
        path = Path(run)
        name = str(path)
        if not path.is_file():
            raise RunsError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
        entry = _sibling_entry(path)
    else:
        entry = _resolve(run, runs_dir, index)
        path = Path(entry["file"])
        name = f"run {run}"
        if not path.is_file():
            raise RunsError(f"{name}: its recording {path} is not there (deleted by hand, or on another host)")
    try:
        f, why = _read(path, name)
    except OSError as exc:
        raise RunsError(f"{name}: {path} cannot be read ({exc.strerror or exc})") from exc
    if why is None and entry.get("outcome") == "incomplete":
        why = "the run index has no end for this run: the daemon was killed mid-run" + (
            " (its file was given a footer at the daemon's next start)" if entry.get("recovered") else "")
    rec = entry.get("recording")
    stopped = isinstance(rec, str) and rec.startswith("stopped")
    if stopped:  # the file ends where the recording stopped (a full disk); the run went on
        why = why or f"its recording {rec}"
    axes = _axes(f, name, why)
    meta = {"run_id": f.recording_id, **f.properties, "axes": axes, "file": str(path), "incomplete": why is not None}
    traj = meta.get("trajectory")
    meta["reference"] = "voltage_v" if isinstance(traj, dict) and traj.get("kind") == "calibration" else "setpoint_nm"
    if stopped:
        meta["recording"] = rec
    if why is not None:
        meta["incomplete_why"] = why
    for k in ("outcome", "metrics", "start_unix", "duration_s"):
        if entry.get(k) is not None:
            meta.setdefault(k, entry[k])
    return _table(f, axes, meta, trim=why is not None)


def _sibling_entry(path: Path) -> dict:
    """The run's entry in the index next to its file (``<runs_dir>/<axis>/index.jsonl``), if any."""
    idx = path.parent / "index.jsonl"
    if not idx.is_file() or not RUN_ID.match(path.stem):
        return {}
    from piezod.runlog.index import RunIndex

    return next((r for r in RunIndex(path.parent.parent, path.parent.name).runs() if r["run_id"] == path.stem), {})


def properties(table: pa.Table | pa.Schema) -> dict:
    """The run's properties of a table from ``load`` (or a schema read back from Parquet)."""
    schema = table if isinstance(table, pa.Schema) else table.schema
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise RunsError("this table has no piezod run properties in its schema metadata (not made by piezod.runs.load)")
    return json.loads(raw)


def units(table: pa.Table) -> dict[str, str]:
    """Each column's unit (nm, V, s, us; 1: none)."""
    return {f.name: (f.metadata or {}).get(b"unit", b"").decode() for f in table.schema}


def dataframe(run, runs_dir: str | os.PathLike | None = None, *, index: list[dict] | None = None):
    """``load(run).to_pandas()`` with the properties in ``df.attrs["piezod"]`` (needs pandas: the
    ``analysis`` extra)."""
    _require("pandas", "a pandas DataFrame")
    table = run if isinstance(run, pa.Table) else load(run, runs_dir, index=index)
    df = table.to_pandas()
    df.attrs["piezod"] = properties(table)
    df.attrs["units"] = units(table)
    return df


# -- export ------------------------------------------------------------------------------------
def _check_out(out: Path, source: Path | None) -> None:
    if out.is_dir():
        raise RunsError(f"output {out}: is a directory (name a file)")
    parent = out.parent
    if not parent.exists():
        raise RunsError(f"output {out}: the directory {parent} does not exist")
    if not parent.is_dir():
        raise RunsError(f"output {out}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RunsError(f"output {out}: no permission to write in {parent}")
    if out.exists() and not os.access(out, os.W_OK):
        raise RunsError(f"output {out}: no permission to overwrite it")
    if source is not None and out.exists() and out.resolve() == source.resolve():
        raise RunsError(f"output {out}: is the recording itself")


@contextlib.contextmanager
def _atomic(out: Path):
    """A temporary file next to ``out``, renamed over it once written (nothing half-written left)."""
    tmp = out.with_name(f".{out.name}.{os.getpid()}.partial")
    try:
        yield tmp
        os.replace(tmp, out)
    except OSError as exc:
        raise RunsError(f"output {out}: not written ({exc.strerror or exc})") from exc
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def _write_parquet(table: pa.Table, tmp: Path) -> None:
    import pyarrow.parquet as pq

    pq.write_table(table, tmp)


def _write_csv(table: pa.Table, tmp: Path) -> None:
    import pyarrow.csv as pacsv

    pacsv.write_csv(table, tmp, pacsv.WriteOptions(quoting_style="needed"))


def _sidecar(table: pa.Table) -> dict:
    return {"properties": properties(table), "columns": [{"name": k, "unit": v} for k, v in units(table).items()],
            "rows": table.num_rows}


def _write_hdf5(table: pa.Table, tmp: Path, h5py) -> None:
    props = properties(table)
    with h5py.File(tmp, "w", track_order=True) as h5:
        g = h5.create_group(HDF5_GROUP, track_order=True)
        g.attrs["run_id"] = str(props.get("run_id", ""))
        g.attrs["incomplete"] = bool(props.get("incomplete"))
        g.attrs["properties"] = json.dumps(props, default=str)
        g.attrs["columns"] = json.dumps(table.column_names)
        for name, unit in units(table).items():
            ds = g.create_dataset(name, data=table.column(name).to_numpy())
            ds.attrs["unit"] = unit


def _write_npz(table: pa.Table, tmp: Path) -> None:
    arrays = {name: table.column(name).to_numpy() for name in table.column_names}
    props = np.array([json.dumps(properties(table), default=str)])
    unit = np.array([json.dumps(units(table))])  # {column: unit}, in the columns' order
    with tmp.open("wb") as fh:  # a file object: numpy.savez would add .npz to a name
        np.savez(fh, **arrays, properties=props, units=unit)


def export(table_or_run, format: str, out: str | os.PathLike, runs_dir: str | os.PathLike | None = None, *,
           index: list[dict] | None = None) -> dict:
    """Write a run (a table from ``load``, or what ``load`` takes) to ``out`` as ``format``: parquet,
    csv (and ``<out>.json``: the properties and units), hdf5 (needs h5py) or npz. Everything is checked
    before the run is read; the file is written to a temporary name and renamed. Returns what was
    written: {file, format, rows, columns, run_id, incomplete, sidecar (csv)}."""
    fmt = str(format).lower()
    if fmt not in FORMATS:
        raise RunsError(f"unknown format {format!r}: one of {', '.join(FORMATS)}")
    h5py = _require("h5py", "the hdf5 format") if fmt == "hdf5" else None
    out = Path(out)
    source = None if isinstance(table_or_run, pa.Table) or not isinstance(table_or_run, os.PathLike | str) \
        else (Path(table_or_run) if Path(table_or_run).suffix == ".rrd" else None)
    _check_out(out, source)
    sidecar = out.with_name(out.name + ".json") if fmt == "csv" else None
    if sidecar is not None:
        _check_out(sidecar, source)
    table = table_or_run if isinstance(table_or_run, pa.Table) else load(table_or_run, runs_dir, index=index)
    props = properties(table)
    with _atomic(out) as tmp:
        if fmt == "parquet":
            _write_parquet(table, tmp)
        elif fmt == "csv":
            _write_csv(table, tmp)
        elif fmt == "hdf5":
            _write_hdf5(table, tmp, h5py)
        else:
            _write_npz(table, tmp)
    if sidecar is not None:
        with _atomic(sidecar) as tmp:
            tmp.write_text(json.dumps(_sidecar(table), indent=1, default=str) + "\n", encoding="utf-8")
    doc = {"file": str(out), "format": fmt, "rows": table.num_rows, "columns": table.column_names,
           "run_id": props.get("run_id"), "incomplete": bool(props.get("incomplete"))}
    if sidecar is not None:
        doc["sidecar"] = str(sidecar)
    if doc["incomplete"]:
        doc["incomplete_why"] = props.get("incomplete_why")
    return doc


def rms_error_nm(table: pa.Table, from_s: float = 0.02) -> dict[str, float]:
    """Each axis's RMS tracking error over the run from ``from_s`` on (the daemon's metrics leave out
    the first 20 ms), NaN-aware: {axis: nm} (a single axis: its name)."""
    props = properties(table)
    axes = props.get("axes") or [props.get("axis", "")]
    t = table.column("t_s").to_numpy()
    out = {}
    for a in axes:
        e = table.column("error_nm" if len(axes) == 1 else f"{a}_error_nm").to_numpy()
        e = e[(t >= from_s) & np.isfinite(e)]
        out[a] = math.sqrt(float(np.mean(e * e))) if e.size else math.nan
    return out
