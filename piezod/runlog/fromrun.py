"""Identification data from a past run's recording (``piezocal identify --from-run RUN_ID``).

A run's .rrd (docs/runlog.md) holds, per tick k, the reading y_k [nm] taken at the start of the tick
(``<axis>/position/measured``; no row where there was none) and the voltage x_k [V] written at its
end (``<axis>/voltage``), which the driver then holds until tick k + 1. The reading that shows x_k is
therefore y_{k+1}: sample i of the dataset is (t_{k+1}, x_k, y_{k+1}) — as ``piezocal collect``
pairs a held drive sample with the reading after it (docs/sim.md, acquire). Ticks without a reading
(NaN, dropped by the recorder) are left out. The result is a ``piezod.identify.data.Dataset``
checked as ``read_csv`` checks a CSV (too few samples, time not increasing, a flat voltage, a
constant displacement), with the recording's settings and provenance: run id, axis, the .rrd path
(``Dataset.path``) and its sha256 (``Dataset.sha256``).

It lives in ``piezod.runlog`` and not ``piezod.identify``: the layers (pyproject
``[tool.importlinter]``) put runlog above identify, so identify cannot read a recording.
"""

from __future__ import annotations

import difflib
import hashlib
from pathlib import Path

import numpy as np

from piezod.identify.data import MIN_SAMPLES, DataError, Dataset
from piezod.runlog.index import RunIndex

__all__ = ["RunDataError", "dataset_from_run", "find_run"]

# recording properties that describe how the data was taken, copied into the dataset's settings
PROPERTY_SETTINGS = ("axis", "profile", "controller", "trajectory", "driver", "driver_config", "version")


class RunDataError(DataError):
    """A run that cannot be identified from: unknown id, no recording, missing columns, too few samples."""


def _axes(runs_dir: Path, axis: str | None) -> list[str]:
    if axis is not None:
        return [axis]
    if not runs_dir.is_dir():
        return []
    return sorted(p.parent.name for p in runs_dir.glob("*/index.jsonl"))


def find_run(runs_dir: str | Path, run_id: str, axis: str | None = None) -> dict:
    """The run index entry of ``run_id`` under ``runs_dir`` (``<runs_dir>/<axis>/index.jsonl``), in
    ``axis`` or, without one, in every axis there. ``RunDataError`` when it is not there (naming the
    closest ids and the latest ones), when its recording was deleted, or when the file is missing."""
    root = Path(runs_dir)
    runs: list[dict] = []
    for a in _axes(root, axis):
        if (root / a / "index.jsonl").is_file():  # RunIndex() would create the directory
            runs += [{**r, "axis": r.get("axis") or a} for r in RunIndex(root, a).runs()]
    where = f"{root}/{axis}" if axis is not None else str(root)
    found = [r for r in runs if r["run_id"] == run_id]
    if not found:
        if not runs:
            raise RunDataError(where, f"run {run_id!r}: no runs recorded here (is --runs-dir the daemon's "
                               "runs_dir?)")
        ids = [str(r["run_id"]) for r in runs]
        near = difflib.get_close_matches(run_id, ids, n=3, cutoff=0.5)
        latest = ", ".join(ids[-5:])
        hint = f"closest: {', '.join(near)}; " if near else ""
        raise RunDataError(where, f"unknown run {run_id!r}; {hint}latest: {latest} ({len(ids)} runs)")
    if len(found) > 1:
        axes = ", ".join(sorted({str(r["axis"]) for r in found}))
        raise RunDataError(where, f"run {run_id!r} is in several axes ({axes}): choose one with --axis")
    entry = found[0]
    if not entry.get("file"):
        raise RunDataError(where, f"run {run_id!r}: its recording was deleted (retention)")
    if not Path(entry["file"]).is_file():
        raise RunDataError(entry["file"], f"run {run_id!r}: the recording file is missing")
    return entry


def dataset_from_run(runs_dir: str | Path, run_id: str, axis: str | None = None) -> Dataset:
    """The identification data of a recorded run (module docstring): t_s [s, run time],
    voltage_v [V] (the drive held before each reading), displacement_nm [nm]."""
    from piezod.runlog.read import read_run

    entry = find_run(runs_dir, run_id, axis)
    path = str(entry["file"])
    with open(path, "rb") as fh:
        sha256 = hashlib.file_digest(fh, "sha256").hexdigest()
    try:
        rec = read_run(path)
    except Exception as exc:  # noqa: BLE001 - Rerun's reader: RuntimeError, OSError, arrow errors
        raise RunDataError(path, f"run {run_id!r}: the recording cannot be read ({exc}); a file cut by a crash "
                           "is repaired when the daemon next starts") from None
    a = str(rec.properties.get("axis") or entry["axis"])
    want = {"voltage_v": f"{a}/voltage", "position_nm": f"{a}/position/measured"}
    missing = [f"{col} ({ent})" for col, ent in want.items() if ent not in rec.scalars]
    if missing:
        raise RunDataError(path, f"run {run_id!r}: the recording has no {' and no '.join(missing)} column: "
                           "nothing to identify from")
    v_tick, v_t, v = rec.scalars[want["voltage_v"]]
    y_tick, y_t, y = rec.scalars[want["position_nm"]]
    # the voltage written at tick k - 1, held until the reading of tick k
    before = np.searchsorted(v_tick, y_tick - 1)
    ok = (before < v_tick.size) & np.isfinite(y)
    ok[ok] &= v_tick[before[ok]] == y_tick[ok] - 1
    t_s, x, y_nm = y_t[ok], v[before[ok]], y[ok]
    ticks = int(max(v_tick.size, y_tick.max() + 1 if y_tick.size else 0))
    if t_s.size < MIN_SAMPLES:
        raise RunDataError(path, f"run {run_id!r}: {t_s.size} samples with a reading and the voltage before it "
                           f"(of {ticks} ticks): too few to identify (at least {MIN_SAMPLES})")
    back = np.flatnonzero(np.diff(t_s) <= 0)
    if back.size:
        raise RunDataError(path, f"run {run_id!r}: time does not increase at tick {y_tick[ok][back[0] + 1]}")
    if np.ptp(x) < 1e-6:
        raise RunDataError(path, f"run {run_id!r}: the voltage is flat ({x[0]} V throughout): nothing to "
                           "identify a hysteresis from")
    if np.ptp(y_nm) <= 0:
        raise RunDataError(path, f"run {run_id!r}: the displacement is constant: the sensor recorded nothing")
    props = rec.properties
    settings = {"source": "run", "run_id": run_id, "axis": a, "rrd": path,
                **{k: props[k] for k in PROPERTY_SETTINGS if k in props and k != "axis"},
                "outcome": entry.get("outcome"), "ticks": ticks, "samples": int(t_s.size),
                "dropped_samples": ticks - int(t_s.size)}
    if "rate_hz" in props:
        settings["rate_hz"] = float(props["rate_hz"])
    for key in ("sensor_delay_s", "delay_s"):  # the sensor's latency [s], where the recording has it
        if isinstance(props.get(key), int | float):
            settings["delay_s"] = float(props[key])
            break
    return Dataset(t_s=np.asarray(t_s, dtype=np.float64), voltage_v=np.asarray(x, dtype=np.float64),
                   displacement_nm=np.asarray(y_nm, dtype=np.float64), settings=settings,
                   sha256=sha256, path=path)
