"""1-D trajectory specs: ``from_spec`` builds any 1-D kind from a mapping (``{kind: square, low_nm: 0,
high_nm: 10, period_s: 0.02, duration_s: 0.08}``), strictly typed (``checks``); ``read_spec_file``
reads a YAML, JSON or CSV file within its bounds; ``load_trajectory`` a spec file or a CSV table
(header ``t_s,position_nm``); ``named_or_file`` the seed's two by name, or a file.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

from piezod import inputs
from piezod.control.trajectories.base import MAX_TABLE_POINTS, Trajectory, TrajectoryError
from piezod.control.trajectories.checks import brief, check_fields, number, positive, with_source
from piezod.control.trajectories.periodic import Sine, Square, Trapezoid, Triangle
from piezod.control.trajectories.tables import Staircase, Table, load_csv, make_table, table_arrays

ONE_D_FIELDS: dict[str, dict[str, str]] = {
    "square": {"low_nm": "f", "high_nm": "f", "period_s": "+", "duty": "f", "duration_s": "+"},
    "trapezoid": {"low_nm": "f", "high_nm": "f", "rise_s": "+", "hold_high_s": "+", "fall_s": "+",
                  "hold_low_s": "+", "duration_s": "+"},
    "sine": {"offset_nm": "f", "amplitude_nm": "f", "frequency_hz": "+", "phase_rad": "f", "duration_s": "+"},
    "triangle": {"low_nm": "f", "high_nm": "f", "period_s": "+", "duration_s": "+"},
    "staircase": {"levels_nm": "list", "step_s": "+", "duration_s": "+"},
    "table": {"points": "table", "interpolation": "s", "duration_s": "+"},
}
_CLASSES = {"square": Square, "trapezoid": Trapezoid, "sine": Sine, "triangle": Triangle,
            "staircase": Staircase, "table": Table}


def from_spec(spec: Any, source: str | None = None) -> Trajectory:
    """Build a trajectory from a spec mapping; unknown kinds and fields are errors naming them."""
    if not isinstance(spec, dict):
        raise TrajectoryError("spec", f"a mapping with a 'kind' is needed, got {type(spec).__name__}", source)
    if "kind" not in spec:
        raise TrajectoryError("kind", f"required; one of {', '.join(ONE_D_FIELDS)}", source)
    kind = spec["kind"]
    if not isinstance(kind, str) or kind not in ONE_D_FIELDS:
        raise TrajectoryError("kind", f"unknown kind {brief(kind)}; known: {', '.join(ONE_D_FIELDS)}", source)
    allowed = ONE_D_FIELDS[kind]
    try:
        check_fields(kind, spec, tuple(allowed), "trajectory")
    except TrajectoryError as exc:
        raise with_source(exc, source) from None
    try:
        values: dict[str, Any] = {}
        for key, typ in allowed.items():
            if key not in spec:
                continue
            v = spec[key]
            if typ == "f":
                values[key] = number(key, v)
            elif typ == "+":
                values[key] = positive(key, v)
            elif typ == "s":
                if not isinstance(v, str) or v not in ("linear", "previous"):
                    raise TrajectoryError(key, f"'linear' or 'previous', got {brief(v)}")
                values[key] = v
            elif typ == "list":
                if not isinstance(v, list | tuple) or not v:
                    raise TrajectoryError(key, "a non-empty list of positions [nm]")
                if len(v) > MAX_TABLE_POINTS:
                    raise TrajectoryError(key, f"{len(v)} levels exceed the limit of {MAX_TABLE_POINTS}")
                values[key] = tuple(number(f"{key}[{i}]", x) for i, x in enumerate(v))
            elif typ == "table":
                values[key] = v
        if kind == "square" and "duty" in values and not 0 < values["duty"] < 1:
            raise TrajectoryError("duty", f"must be in (0, 1), got {values['duty']}")
        return _build(kind, values)
    except TrajectoryError as exc:
        raise with_source(exc, source) from None


def _build(kind: str, v: dict[str, Any]) -> Trajectory:
    if kind == "square":
        if "period_s" in v:
            v["period_s_"] = v.pop("period_s")
        return Square(**v)
    if kind == "triangle":
        if "period_s" in v:
            v["period_s_"] = v.pop("period_s")
        return Triangle(**v)
    if kind == "table":
        points = v.pop("points", None)
        if points is None:
            raise TrajectoryError("points", "a table spec needs points: [[t_s, position_nm], ...]")
        t, y = table_arrays(points)
        return make_table(t, y, **v)
    if kind == "staircase" and "duration_s" not in v:
        v["duration_s"] = len(v.get("levels_nm", Staircase.levels_nm)) * v.get("step_s", Staircase.step_s)
    return _CLASSES[kind](**v)


class _SpecLoader(yaml.SafeLoader):
    """yaml.SafeLoader that reads ``1e-3`` as a number, as YAML 1.2 and JSON do (YAML 1.1 wants a
    dot, and the string "1e-3" would now be refused: from_spec does not coerce strings)."""


_SpecLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))


def read_spec_file(path: str | Path) -> tuple[str, str | None, Any]:
    """A trajectory file's (source name, CSV text or None, parsed spec or None): a CSV file's text
    for its own loader, else the YAML/JSON spec parsed; every error a TrajectoryError naming the file.
    Bounded before it is read (``piezod.inputs``, docs/safety.md#bounded-inputs): a regular file;
    YAML at most 1 MiB (aliases, depth and nodes counted first), JSON 16 MiB of at most 10⁶
    ``,[{``, CSV 16 MiB of at most 200 000 lines of 4 KiB and 10⁶ commas."""
    path = Path(path)
    src = str(path)
    suffix = path.suffix.lower()
    kind = {".csv": inputs.TRAJECTORY_CSV, ".json": inputs.TRAJECTORY_JSON}.get(suffix, inputs.TRAJECTORY_YAML)

    def refuse(where: str, message: str, line: int | None = None, **_: Any) -> TrajectoryError:
        message = "not found" if message == "file not found" else message
        return TrajectoryError("file", message if line is None else f"line {line}: {message}", where)

    text = inputs.read_text(src, kind, refuse)
    if suffix == ".csv":
        return src, text, None
    if suffix == ".json":
        return src, None, inputs.load_json(text, src, refuse)
    spec, _ = inputs.load_yaml(text, src, refuse, resolvers_of=_SpecLoader)  # 1e-3 a number, as in YAML 1.2
    return src, None, spec


def load_trajectory(path: str | Path) -> Trajectory:
    """A spec file (.yaml/.yml/.json) or a CSV table (header t_s,position_nm)."""
    src, text, spec = read_spec_file(path)
    if text is not None:
        return load_csv(text, src)
    return from_spec(spec, source=src)


PAPER = {"square": Square(), "trapezoid": Trapezoid()}


def named_or_file(name_or_path: str) -> Trajectory:
    """``square`` / ``trapezoid`` (the seed's two, with piezod's periods) or a file."""
    if name_or_path in PAPER:
        return PAPER[name_or_path]
    return load_trajectory(name_or_path)
