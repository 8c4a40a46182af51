"""The piecewise 1-D kinds: ``staircase`` (levels held for a step each) and a point ``table``
(t_s, position_nm) with linear or previous-value interpolation, from a spec, arrays or CSV.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from piezod.control.trajectories.base import MAX_TABLE_POINTS, Trajectory, TrajectoryError
from piezod.control.trajectories.checks import brief, message, number


@dataclass(frozen=True)
class Staircase(Trajectory):
    """levels_nm[i] during [i·step_s, (i+1)·step_s); holds the last level to duration_s."""

    kind: ClassVar[str] = "staircase"
    levels_nm: tuple[float, ...] = (0.0, 25.0, 50.0, 75.0, 100.0)
    step_s: float = 0.01
    duration_s: float = 0.05

    def position_nm(self, t):
        idx = np.clip((np.asarray(t) / self.step_s).astype(np.int64), 0, len(self.levels_nm) - 1)
        return np.asarray(self.levels_nm, dtype=np.float64)[idx]

    def rate_nm_per_s(self, t):
        return np.zeros(np.shape(t))

    def jumps_s(self) -> np.ndarray:
        return np.arange(len(self.levels_nm)) * self.step_s

    def spec(self) -> dict:
        return {"kind": self.kind, "levels_nm": list(self.levels_nm), "step_s": self.step_s,
                "duration_s": self.duration_s}

    def _range_field(self, upper: bool) -> str:
        return "levels_nm"

    def _rate_field(self) -> str:
        return "levels_nm"

    def segments(self):
        return [("step_s", self.step_s, "a step step_s")] if len(self.levels_nm) > 1 else []


@dataclass(frozen=True)
class Table(Trajectory):
    """A point table (t_s, position_nm), interpolated linearly or holding the previous value."""

    kind: ClassVar[str] = "table"
    t_s: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0]))
    position_nm_: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0]))
    interpolation: str = "linear"
    duration_s: float = 1.0

    def position_nm(self, t):
        t = np.asarray(t, dtype=np.float64)
        if self.interpolation == "linear":
            return np.interp(t, self.t_s, self.position_nm_)
        idx = np.clip(np.searchsorted(self.t_s, t, side="right") - 1, 0, self.t_s.size - 1)
        return self.position_nm_[idx]

    def jumps_s(self) -> np.ndarray:
        return self.t_s.copy() if self.interpolation == "previous" else np.empty(0)

    def rate_nm_per_s(self, t):
        if self.interpolation != "linear":
            return np.zeros(np.shape(t))
        t = np.asarray(t, dtype=np.float64)
        slopes = np.diff(self.position_nm_) / np.diff(self.t_s)
        idx = np.clip(np.searchsorted(self.t_s, t, side="right") - 1, 0, slopes.size - 1)
        return np.where((t < self.t_s[0]) | (t >= self.t_s[-1]), 0.0, slopes[idx])

    def spec(self) -> dict:
        return {"kind": self.kind, "points": int(self.t_s.size), "interpolation": self.interpolation,
                "duration_s": self.duration_s}

    def _range_field(self, upper: bool) -> str:
        return "position_nm"

    def _rate_field(self) -> str:
        return "t_s"


def table_arrays(points) -> tuple[np.ndarray, np.ndarray]:
    """A 1-D spec's points [[t_s, position_nm], ...] as (t, y) arrays, checked."""
    if not isinstance(points, list | tuple) or not points:
        raise TrajectoryError("points", "a non-empty list of [t_s, position_nm] pairs")
    if len(points) > MAX_TABLE_POINTS:
        raise TrajectoryError("points", f"{len(points)} points exceed the limit of {MAX_TABLE_POINTS}")
    t = np.empty(len(points))
    y = np.empty(len(points))
    for i, p in enumerate(points):
        if not isinstance(p, list | tuple) or len(p) != 2:
            raise TrajectoryError(f"points[{i}]", f"a [t_s, position_nm] pair, got {brief(p)}")
        t[i] = number(f"points[{i}].t_s", p[0])
        y[i] = number(f"points[{i}].position_nm", p[1])
    return t, y


def make_table(t_s, position_nm, interpolation: str = "linear", duration_s: float | None = None) -> Table:
    """A table trajectory from arrays; t_s must start at 0 and increase strictly."""
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(position_nm, dtype=np.float64)
    if t.size > MAX_TABLE_POINTS:
        raise TrajectoryError("t_s", f"{t.size} points exceed the limit of {MAX_TABLE_POINTS}")
    if t.size < 2 or t.shape != y.shape:
        raise TrajectoryError("t_s", "a table needs at least 2 points and as many positions as times")
    for name, arr in (("t_s", t), ("position_nm", y)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise TrajectoryError(f"{name}[{bad[0]}]", f"must be finite, got {arr[bad[0]]!r}")
    if t[0] != 0.0:
        raise TrajectoryError("t_s[0]", f"a table starts at t = 0, got {t[0]!r}")
    steps = np.flatnonzero(np.diff(t) <= 0)
    if steps.size:
        raise TrajectoryError(f"t_s[{steps[0] + 1}]", "times must increase strictly")
    return Table(t_s=t, position_nm_=y, interpolation=interpolation,
                 duration_s=float(t[-1]) if duration_s is None else float(duration_s))


def load_csv(text: str, src: str) -> Table:
    """A 1-D table from CSV text (header ``t_s,position_nm``); errors name src and the line."""
    rows = list(csv.reader(text.splitlines()))
    if not rows or [c.strip() for c in rows[0]] != ["t_s", "position_nm"]:
        raise TrajectoryError("header", "the first line must be 't_s,position_nm'", src)
    body = [r for r in rows[1:] if r and any(c.strip() for c in r)]
    if len(body) > MAX_TABLE_POINTS:
        raise TrajectoryError("t_s", f"{len(body)} rows exceed the limit of {MAX_TABLE_POINTS}", src)
    t = np.empty(len(body))
    y = np.empty(len(body))
    for i, r in enumerate(body):
        line = i + 2
        if len(r) != 2:
            raise TrajectoryError(f"line {line}", f"two columns expected, got {len(r)}", src)
        try:
            t[i], y[i] = float(r[0]), float(r[1])
        except ValueError:
            raise TrajectoryError(f"line {line}", f"numbers expected, got {r!r}", src) from None
    try:
        return make_table(t, y)
    except TrajectoryError as exc:
        raise TrajectoryError(exc.field, message(exc), src) from None
