"""Stage paths: references for several axes at once — raster, spiral, Lissajous, multi-axis tables,
or one 1-D trajectory per axis — each axis's reference a 1-D ``Trajectory`` validated unchanged.

A ``StagePath`` maps the axes it names to their trajectories; its run lasts the longest of them.
``stage_from_spec(spec, axes)`` builds one from a mapping (strictly typed like
``spec.from_spec``; ``checks``); ``limits.validate_stage`` validates every axis against its own limits
and returns the references on one time base; ``named_stage`` gives piezoctl's defaults;
``load_stage_path`` reads a YAML/JSON spec or a CSV table (header ``t_s,x_nm,y_nm``).

The kinds live in ``raster``, ``spiral`` and ``lissajous``; tables, per-axis and one-axis paths here.

Errors are ``TrajectoryError``; a per-axis spec's carry the field ``axes.<axis>.<field>`` and a
message starting ``axis <axis>: ``; ``validate_stage``'s the field ``<axis>.<field>``.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from piezod.control.trajectories.base import MAX_TABLE_POINTS, StagePath, TrajectoryError
from piezod.control.trajectories.checks import axis, axis_list, brief, check_fields, choice, message, number, positive
from piezod.control.trajectories.lissajous import lissajous
from piezod.control.trajectories.raster import raster
from piezod.control.trajectories.spec import ONE_D_FIELDS, from_spec, read_spec_file
from piezod.control.trajectories.spiral import spiral
from piezod.control.trajectories.tables import Table, make_table

STAGE_KINDS = ("raster", "spiral", "lissajous", "table")  # 2-D/3-D kinds
ONE_D_KINDS = tuple(ONE_D_FIELDS)  # spec.from_spec's kinds
NAMED = ("raster", "spiral", "lissajous")


_TABLE = ("axes", "points", "interpolation", "duration_s")


def _tables(t: np.ndarray, columns: dict[str, np.ndarray], interpolation: str, duration: float | None,
            where) -> dict[str, Table]:
    """One make_table per axis; its errors renamed by where(row index or None, column) -> field."""
    out = {}
    for name, y in columns.items():
        try:
            out[name] = make_table(t, y, interpolation=interpolation, duration_s=duration)
        except TrajectoryError as exc:
            f = exc.field
            idx = f[f.index("[") + 1:-1] if f.endswith("]") and "[" in f else None
            col = "t_s" if f.startswith("t_s") else f"{name}_nm"
            field_name, msg = where(int(idx) if idx is not None and idx.isdigit() else None, col)
            raise TrajectoryError(field_name, f"{msg}{message(exc)}") from None
    return out


def _table(spec: Mapping, axes: Sequence[str]) -> StagePath:
    check_fields("table", spec, _TABLE)
    names = axis_list("axes", spec["axes"], axes, None) if "axes" in spec else list(axes)
    interpolation = choice("interpolation", spec.get("interpolation", "linear"), ("linear", "previous"))
    duration = positive("duration_s", spec["duration_s"]) if "duration_s" in spec else None
    if "points" not in spec:
        raise TrajectoryError("points", f"a table needs points: [[t_s, {', '.join(n + '_nm' for n in names)}], ...]")
    points = spec["points"]
    width = 1 + len(names)
    row_form = f"[t_s, {', '.join(n + '_nm' for n in names)}]"
    if not isinstance(points, list | tuple) or len(points) < 2:
        raise TrajectoryError("points", f"a list of at least 2 rows {row_form} is needed")
    if len(points) > MAX_TABLE_POINTS:
        raise TrajectoryError("points", f"{len(points)} points exceed the limit of {MAX_TABLE_POINTS}")
    data = np.empty((len(points), width))
    cols = ["t_s", *(f"{n}_nm" for n in names)]
    for i, row in enumerate(points):
        if not isinstance(row, list | tuple) or len(row) != width:
            raise TrajectoryError(f"points[{i}]", f"a row {row_form} of {width} numbers, got {brief(row)}")
        for j, v in enumerate(row):
            data[i, j] = number(f"points[{i}].{cols[j]}", v)

    def where(i, col):
        return (f"points[{i}].{col}" if i is not None else "points"), ""

    trajs = _tables(data[:, 0], {n: data[:, j + 1] for j, n in enumerate(names)}, interpolation, duration, where)
    return _table_path(trajs, names, interpolation, axes)


def _table_path(trajs: dict[str, Table], names: list[str], interpolation: str, axes: Sequence[str]) -> StagePath:
    duration = max(t.duration_s for t in trajs.values())
    params = {"kind": "table", "axes": names, "points": int(next(iter(trajs.values())).t_s.size),
              "interpolation": interpolation, "duration_s": duration}
    return StagePath("table", {a: trajs[a] for a in axes if a in trajs}, duration, params)


def _per_axis(spec: Mapping, axes: Sequence[str]) -> StagePath:
    check_fields("per-axis", spec, ("axes",))
    if "axes" not in spec:
        raise TrajectoryError("axes", "a per-axis path needs axes: {axis: <trajectory spec>, ...}")
    table = spec["axes"]
    if not isinstance(table, Mapping) or not table:
        raise TrajectoryError("axes", f"a mapping axis → trajectory spec is needed ({', '.join(axes)}), "
                                      f"got {brief(table)}")
    trajs = {}
    for name, sub in table.items():
        if not isinstance(name, str) or name not in axes:
            shown = name if isinstance(name, str) and len(name) <= 40 else brief(name)
            raise TrajectoryError(f"axes.{shown}", f"unknown axis {brief(name)}; the stage's axes: {', '.join(axes)}")
        try:
            trajs[name] = from_spec(sub)
        except TrajectoryError as exc:
            raise TrajectoryError(f"axes.{name}.{exc.field}", f"axis {name}: {message(exc)}") from None
    params = {"kind": "axes", "axes": {a: trajs[a].spec() for a in axes if a in trajs}}
    return StagePath("axes", {a: trajs[a] for a in axes if a in trajs}, max(t.duration_s for t in trajs.values()),
                     params)


def _one_axis(spec: Mapping, axes: Sequence[str]) -> StagePath:
    sub = dict(spec)
    if "axis" in sub:
        name = axis("axis", sub.pop("axis"), axes)
    elif len(axes) == 1:
        name = axes[0]
    else:
        raise TrajectoryError("kind", f"a {spec['kind']} trajectory drives one axis: a stage of {len(axes)} axes "
                                      f"({', '.join(axes)}) needs a path per axis ({{'axes': {{...}}}}), a stage kind "
                                      f"({', '.join(STAGE_KINDS)}) or 'axis' naming the one to drive")
    traj = from_spec(sub)
    return StagePath(traj.kind, {name: traj}, traj.duration_s, {**traj.spec(), "axis": name})


_BUILDERS = {"raster": raster, "spiral": spiral, "lissajous": lissajous}


def _check_stage_axes(axes: Sequence[str]) -> list[str]:
    if isinstance(axes, str) or not isinstance(axes, Sequence) or not axes:
        raise TrajectoryError("stage", f"the stage's axes must be a non-empty list of names, got {brief(axes)}")
    out = list(axes)
    if not all(isinstance(a, str) and a for a in out) or len(set(out)) != len(out):
        raise TrajectoryError("stage", f"the stage's axes must be distinct non-empty names, got {brief(out)}")
    return out


def _dispatch(spec: Any, axes: list[str]) -> StagePath:
    if not isinstance(spec, Mapping):
        raise TrajectoryError("spec", f"a mapping with a 'kind' (or 'axes') is needed, got {type(spec).__name__}")
    kind = spec.get("kind")
    known = (*STAGE_KINDS, "axes", *(k for k in ONE_D_KINDS if k not in STAGE_KINDS))
    if isinstance(kind, str) and kind in _BUILDERS:
        return _BUILDERS[kind](spec, axes)
    if "axis" in spec:
        if kind is None:
            raise TrajectoryError("kind", f"required with 'axis'; a 1-D kind: {', '.join(ONE_D_KINDS)}")
        return _one_axis(spec, axes)
    if kind == "table":
        return _table(spec, axes)
    if kind == "axes" or (kind is None and "axes" in spec):
        return _per_axis(spec, axes)
    if kind is None:
        raise TrajectoryError("kind", f"required; one of {', '.join(known)}")
    if isinstance(kind, str) and kind in ONE_D_KINDS:
        return _one_axis(spec, axes)
    raise TrajectoryError("kind", f"unknown kind {brief(kind)}; known: {', '.join(known)}")


def stage_from_spec(spec: Any, axes: Sequence[str], source: str | None = None) -> StagePath:
    """A StagePath from a spec mapping, for a stage whose axes are ``axes`` (in order).

    Forms: a stage kind (``raster``, ``spiral``, ``lissajous``, ``table``); per-axis
    ``{"axes": {axis: <1-D spec>, ...}}``; a 1-D spec (any ``trajectory.from_spec`` kind) on a
    one-axis stage, or with ``"axis": name`` to drive that axis. Errors are TrajectoryError naming
    the field and the constraint (and the source, when given)."""
    try:
        with np.errstate(all="ignore"):  # derived quantities are checked for finiteness instead
            return _dispatch(spec, _check_stage_axes(axes))
    except TrajectoryError as exc:
        if source and exc.source is None:
            raise TrajectoryError(exc.field, message(exc), source) from None
        raise
    except RecursionError:
        raise TrajectoryError("spec", "nested too deeply", source) from None
    except (ArithmeticError, ValueError) as exc:  # a safety net: overflow in derived quantities
        raise TrajectoryError("spec", f"values out of range ({type(exc).__name__})", source) from None


# -- named defaults and files -----------------------------------------------------------------

def named_stage(name: str, axes: Sequence[str]) -> StagePath:
    """piezoctl's defaults: ``raster`` (200 × 200 nm, 10 lines at 100 Hz, 0.1 s), ``spiral`` (CAV,
    100 nm, 10 turns at 50 Hz, 0.2 s), ``lissajous`` (±100 nm, 50 × 40 Hz, 0.1 s)."""
    if not isinstance(name, str) or name not in NAMED:
        raise TrajectoryError("name", f"unknown stage path {brief(name)}; named: {', '.join(NAMED)}")
    return stage_from_spec({"kind": name}, axes)


def load_stage_path(path: str | Path, axes: Sequence[str]) -> StagePath:
    """A stage path from a spec file (.yaml/.yml/.json) or a CSV table: header ``t_s,<axis>_nm,...``
    (``t_s,position_nm`` on a one-axis stage), one row per point; errors name the file and line."""
    src, text, spec = read_spec_file(path)
    if text is not None:
        try:
            return _load_csv(text, _check_stage_axes(axes), src)
        except TrajectoryError as exc:
            if exc.source is None:
                raise TrajectoryError(exc.field, message(exc), src) from None
            raise
    return stage_from_spec(spec, axes, source=src)


def _load_csv(text: str, axes: list[str], src: str) -> StagePath:
    try:
        rows = [(i + 1, r) for i, r in enumerate(csv.reader(text.splitlines()))]
    except csv.Error as exc:
        raise TrajectoryError("file", f"not valid CSV: {exc}", src) from None
    if not rows:
        raise TrajectoryError("header", f"empty; the first line must be 't_s,{','.join(a + '_nm' for a in axes)}'")
    header = [c.strip() for c in rows[0][1]]
    if not header or header[0] != "t_s":
        example = ",".join(a + "_nm" for a in axes)
        raise TrajectoryError("header", f"the first column must be t_s, as in 't_s,{example}'")
    names: list[str] = []
    for col in header[1:]:
        if col == "position_nm" and len(axes) == 1 and len(header) == 2:
            name = axes[0]
        elif col.endswith("_nm") and col[:-3] in axes:
            name = col[:-3]
        else:
            raise TrajectoryError("header", f"column {brief(col)} names no axis of the stage; columns are "
                                            f"<axis>_nm with axis one of {', '.join(axes)}")
        if name in names:
            raise TrajectoryError("header", f"column {col!r}: axis {name} named twice")
        names.append(name)
    if not names:
        raise TrajectoryError("header", "no axis columns after t_s")
    body = [(n, r) for n, r in rows[1:] if r and any(c.strip() for c in r)]
    if len(body) > MAX_TABLE_POINTS:
        raise TrajectoryError("rows", f"{len(body)} rows exceed the limit of {MAX_TABLE_POINTS}")
    cols = ["t_s", *(f"{n}_nm" for n in names)]
    data = np.empty((len(body), len(cols)))
    for i, (line, r) in enumerate(body):
        if len(r) != len(cols):
            raise TrajectoryError(f"line {line}", f"{len(cols)} columns expected, got {len(r)}")
        for j, c in enumerate(r):
            try:
                data[i, j] = float(c)
            except ValueError:
                raise TrajectoryError(f"line {line}", f"{cols[j]}: a number expected, got {brief(c)}") from None
            if not math.isfinite(data[i, j]):
                raise TrajectoryError(f"line {line}", f"{cols[j]}: must be finite, got {c.strip()!r}")

    def where(i, col):
        if i is None or i >= len(body):
            return "rows", ""
        return f"line {body[i][0]}", f"{col}: "

    trajs = _tables(data[:, 0], {n: data[:, j + 1] for j, n in enumerate(names)}, "linear", None, where)
    return _table_path(trajs, names, "linear", axes)
