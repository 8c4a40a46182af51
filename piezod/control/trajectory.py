"""Reference trajectories y_m(t) [nm] and their rates ẏ_m(t) [nm/s], validated before use.

Kinds: the seed's Trajectory 1 (``square``, 0–10 nm, Fig. 10) and Trajectory 2 (``trapezoid``,
±100 nm, Fig. 11), plus ``sine``, ``triangle``, ``staircase`` and a point ``table`` (t_s,
position_nm) with linear or previous-value interpolation. The seed gives no periods: piezod's
defaults are a 20 ms period for both paper trajectories (50 Hz), 5 ms per trapezoid segment.

Specs load from YAML or JSON (``{kind: square, low_nm: 0, high_nm: 10, period_s: 0.02,
duration_s: 0.08}``), tables from CSV with the header ``t_s,position_nm``; spec values are
strictly typed (``"50"`` and ``true`` are not numbers). ``validate`` checks a trajectory against
the device and loop before it reaches the loop — bounded duration and size; fundamental below the
loop's Nyquist frequency and within the plate's band 1/(2π·lag_s), every piece at least one tick
long (``check_content``); then, on the very samples the loop takes (``reference_nm``: each tick's
reference instant, the sensor latency's offset included), finite, inside the reachable range and
position limits, no faster than the slew limit allows — and returns those samples. Errors name
the field and the limit.

At a discontinuity (the square's edges) ẏ_m is a Dirac impulse; ``rate_nm_per_s`` returns 0
there. The loop uses the discrete-time rate (y_m(t + dt) − y_m(t))/dt, which is exact for steps.
"""

from __future__ import annotations

import abc
import csv
import json
import math
import numbers
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import yaml

from piezod.errors import PiezodError

MAX_DURATION_S = 3600.0
MAX_TABLE_POINTS = 100_000
MAX_SAMPLES = 50_000_000


class TrajectoryError(PiezodError, ValueError):
    """A trajectory spec or table that cannot be run; names the field and the constraint."""

    def __init__(self, field: str, message: str, source: str | None = None) -> None:
        self.field = field
        self.source = source
        prefix = f"{source}: " if source else ""
        super().__init__(f"{prefix}{field}: {message}")


def _finite(name: str, v: Any) -> float:
    """A real number as float: int or float (numpy's too), never a bool or a string ("50" is not 50)."""
    if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Real):
        raise TrajectoryError(name, f"a number is needed, got {_brief(v)} ({type(v).__name__})")
    try:
        x = float(v)
    except OverflowError:
        digits = int(abs(int(v)).bit_length() * math.log10(2)) + 1
        raise TrajectoryError(name, f"must be finite, got an integer of about {digits} digits") from None
    if not math.isfinite(x):
        raise TrajectoryError(name, f"must be finite, got {x!r}")
    return x


def _brief(v: Any, n: int = 40) -> str:
    text = repr(v)
    return text if len(text) <= n else text[:n - 3] + "..."


def _positive(name: str, v: Any) -> float:
    v = _finite(name, v)
    if v <= 0:
        raise TrajectoryError(name, f"must be > 0, got {v!r}")
    return v


@dataclass(frozen=True)
class Trajectory(abc.ABC):
    """A reference: ``position_nm(t)`` and ``rate_nm_per_s(t)`` for t [s] arrays of any shape."""

    kind: ClassVar[str]
    duration_s: float

    @property
    def period_s(self) -> float | None:
        """The period for periodic kinds, else None."""
        return None

    @abc.abstractmethod
    def position_nm(self, t) -> np.ndarray: ...

    def jumps_s(self) -> np.ndarray:
        """Times [s] in [0, duration] where y_m jumps (ẏ_m is an impulse there); none by default."""
        return np.empty(0)

    def fundamental(self) -> tuple[str, float, str] | None:
        """A periodic kind's (spec field, fundamental frequency [Hz], how the spec gives it); None
        for the others. ``check_content`` holds it against the loop's Nyquist frequency and the
        plate's band."""
        return None

    def segments(self) -> list[tuple[str, float, str]]:
        """(spec field, duration [s], what) of each piece of the shape the loop must resolve: at
        least one tick each (``check_content``)."""
        return []

    @abc.abstractmethod
    def rate_nm_per_s(self, t) -> np.ndarray: ...

    def spec(self) -> dict:
        d = {"kind": self.kind}
        for k, v in asdict(self).items():
            d[k] = v.tolist() if isinstance(v, np.ndarray) else v
        return d

    # which spec field to blame when validation fails
    def _range_field(self, upper: bool) -> str:
        return "high_nm" if upper else "low_nm"

    def _rate_field(self) -> str:
        return "period_s"


def _phase(t, period_s):
    return np.mod(np.asarray(t, dtype=np.float64), period_s)


@dataclass(frozen=True)
class Square(Trajectory):
    """The seed's Trajectory 1: high for duty·period from t = 0, then low (Fig. 10: 0–10 nm)."""

    kind: ClassVar[str] = "square"
    low_nm: float = 0.0
    high_nm: float = 10.0
    period_s_: float = field(default=0.02, metadata={"spec": "period_s"})
    duty: float = 0.5
    duration_s: float = 0.08

    @property
    def period_s(self) -> float:
        return self.period_s_

    def position_nm(self, t):
        return np.where(_phase(t, self.period_s_) < self.duty * self.period_s_, self.high_nm, self.low_nm)

    def rate_nm_per_s(self, t):
        return np.zeros(np.shape(t))

    def jumps_s(self) -> np.ndarray:
        starts = np.arange(0.0, self.duration_s + 1e-12, self.period_s_)
        edges = np.sort(np.concatenate([starts, starts + self.duty * self.period_s_]))
        return edges[edges <= self.duration_s]

    def spec(self) -> dict:
        return {"kind": self.kind, "low_nm": self.low_nm, "high_nm": self.high_nm, "period_s": self.period_s_,
                "duty": self.duty, "duration_s": self.duration_s}

    def fundamental(self):
        return "period_s", 1.0 / self.period_s_, f"period_s = {self.period_s_:.6g} s ({1.0 / self.period_s_:.6g} Hz)"

    def segments(self):
        return [("duty", self.duty * self.period_s_, "the high part duty·period_s"),
                ("duty", (1.0 - self.duty) * self.period_s_, "the low part (1 − duty)·period_s")]


@dataclass(frozen=True)
class Trapezoid(Trajectory):
    """The seed's Trajectory 2, periodic: rise low→high, hold, fall, hold (Fig. 11: ±100 nm).

    t = 0 is the start of a rise from low_nm.
    """

    kind: ClassVar[str] = "trapezoid"
    low_nm: float = -100.0
    high_nm: float = 100.0
    rise_s: float = 0.005
    hold_high_s: float = 0.005
    fall_s: float = 0.005
    hold_low_s: float = 0.005
    duration_s: float = 0.08

    @property
    def period_s(self) -> float:
        return self.rise_s + self.hold_high_s + self.fall_s + self.hold_low_s

    def _knots(self):
        t1 = self.rise_s
        t2 = t1 + self.hold_high_s
        t3 = t2 + self.fall_s
        return (np.array([0.0, t1, t2, t3, self.period_s]),
                np.array([self.low_nm, self.high_nm, self.high_nm, self.low_nm, self.low_nm]))

    def position_nm(self, t):
        tk, yk = self._knots()
        return np.interp(_phase(t, self.period_s), tk, yk)

    def rate_nm_per_s(self, t):
        ph = _phase(t, self.period_s)
        span = self.high_nm - self.low_nm
        t1 = self.rise_s
        t2 = t1 + self.hold_high_s
        t3 = t2 + self.fall_s
        return np.where(ph < t1, span / self.rise_s, np.where((ph >= t2) & (ph < t3), -span / self.fall_s, 0.0))

    def _rate_field(self) -> str:
        return "rise_s"

    def fundamental(self):
        p = self.period_s
        return "rise_s", 1.0 / p, (f"the period rise_s + hold_high_s + fall_s + hold_low_s = {p:.6g} s "
                                   f"({1.0 / p:.6g} Hz)")

    def segments(self):
        return [(name, getattr(self, name), name) for name in ("rise_s", "hold_high_s", "fall_s", "hold_low_s")]


@dataclass(frozen=True)
class Sine(Trajectory):
    """offset + amplitude·sin(2π f t + phase)."""

    kind: ClassVar[str] = "sine"
    offset_nm: float = 0.0
    amplitude_nm: float = 100.0
    frequency_hz: float = 50.0
    phase_rad: float = 0.0
    duration_s: float = 0.08

    @property
    def period_s(self) -> float:
        return 1.0 / self.frequency_hz

    def position_nm(self, t):
        return self.offset_nm + self.amplitude_nm * np.sin(2 * np.pi * self.frequency_hz * np.asarray(t)
                                                           + self.phase_rad)

    def rate_nm_per_s(self, t):
        w = 2 * np.pi * self.frequency_hz
        return self.amplitude_nm * w * np.cos(w * np.asarray(t) + self.phase_rad)

    def _range_field(self, upper: bool) -> str:
        return "amplitude_nm"

    def _rate_field(self) -> str:
        return "frequency_hz"

    def fundamental(self):
        return "frequency_hz", self.frequency_hz, f"frequency_hz = {self.frequency_hz:.6g} Hz"


@dataclass(frozen=True)
class Triangle(Trajectory):
    """low → high → low linearly, from low at t = 0."""

    kind: ClassVar[str] = "triangle"
    low_nm: float = -100.0
    high_nm: float = 100.0
    period_s_: float = 0.02
    duration_s: float = 0.08

    @property
    def period_s(self) -> float:
        return self.period_s_

    def position_nm(self, t):
        half = self.period_s_ / 2
        return np.interp(_phase(t, self.period_s_), [0.0, half, self.period_s_],
                         [self.low_nm, self.high_nm, self.low_nm])

    def rate_nm_per_s(self, t):
        slope = 2 * (self.high_nm - self.low_nm) / self.period_s_
        return np.where(_phase(t, self.period_s_) < self.period_s_ / 2, slope, -slope)

    def spec(self) -> dict:
        return {"kind": self.kind, "low_nm": self.low_nm, "high_nm": self.high_nm, "period_s": self.period_s_,
                "duration_s": self.duration_s}

    def fundamental(self):  # its half periods last a tick or more when this is below Nyquist
        return "period_s", 1.0 / self.period_s_, f"period_s = {self.period_s_:.6g} s ({1.0 / self.period_s_:.6g} Hz)"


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


# -- specs ------------------------------------------------------------------------------------

_FIELDS: dict[str, dict[str, str]] = {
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
        raise TrajectoryError("kind", f"required; one of {', '.join(_FIELDS)}", source)
    kind = spec["kind"]
    if not isinstance(kind, str) or kind not in _FIELDS:
        raise TrajectoryError("kind", f"unknown kind {_brief(kind)}; known: {', '.join(_FIELDS)}", source)
    allowed = _FIELDS[kind]
    for key in spec:
        if key != "kind" and key not in allowed:
            raise TrajectoryError(str(key), f"not a field of a {kind} trajectory; fields: {', '.join(allowed)}",
                                  source)
    try:
        values: dict[str, Any] = {}
        for key, typ in allowed.items():
            if key not in spec:
                continue
            v = spec[key]
            if typ == "f":
                values[key] = _finite(key, v)
            elif typ == "+":
                values[key] = _positive(key, v)
            elif typ == "s":
                if not isinstance(v, str) or v not in ("linear", "previous"):
                    raise TrajectoryError(key, f"'linear' or 'previous', got {_brief(v)}")
                values[key] = v
            elif typ == "list":
                if not isinstance(v, list | tuple) or not v:
                    raise TrajectoryError(key, "a non-empty list of positions [nm]")
                if len(v) > MAX_TABLE_POINTS:
                    raise TrajectoryError(key, f"{len(v)} levels exceed the limit of {MAX_TABLE_POINTS}")
                values[key] = tuple(_finite(f"{key}[{i}]", x) for i, x in enumerate(v))
            elif typ == "table":
                values[key] = v
        if kind == "square" and "duty" in values and not 0 < values["duty"] < 1:
            raise TrajectoryError("duty", f"must be in (0, 1), got {values['duty']}")
        return _build(kind, values)
    except TrajectoryError as exc:
        if source and exc.source is None:
            raise TrajectoryError(exc.field, str(exc).split(": ", 1)[1], source) from None
        raise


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
        t, y = _table_arrays(points)
        return make_table(t, y, **v)
    if kind == "staircase" and "duration_s" not in v:
        v["duration_s"] = len(v.get("levels_nm", Staircase.levels_nm)) * v.get("step_s", Staircase.step_s)
    return _CLASSES[kind](**v)


def _table_arrays(points) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(points, list | tuple) or not points:
        raise TrajectoryError("points", "a non-empty list of [t_s, position_nm] pairs")
    if len(points) > MAX_TABLE_POINTS:
        raise TrajectoryError("points", f"{len(points)} points exceed the limit of {MAX_TABLE_POINTS}")
    t = np.empty(len(points))
    y = np.empty(len(points))
    for i, p in enumerate(points):
        if not isinstance(p, list | tuple) or len(p) != 2:
            raise TrajectoryError(f"points[{i}]", f"a [t_s, position_nm] pair, got {_brief(p)}")
        t[i] = _finite(f"points[{i}].t_s", p[0])
        y[i] = _finite(f"points[{i}].position_nm", p[1])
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


class _SpecLoader(yaml.SafeLoader):
    """yaml.SafeLoader that reads ``1e-3`` as a number, as YAML 1.2 and JSON do (YAML 1.1 wants a
    dot, and the string "1e-3" would now be refused: from_spec does not coerce strings)."""


_SpecLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))


def read_spec_file(path: str | Path) -> tuple[str, str, Any]:
    """A trajectory file's (source name, CSV text or None, parsed spec or None): a CSV file's text
    for its own loader, else the YAML/JSON spec parsed; every error a TrajectoryError naming the file."""
    path = Path(path)
    src = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TrajectoryError("file", "not found", src) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajectoryError("file", f"cannot be read: {exc}", src) from None
    if path.suffix.lower() == ".csv":
        return src, text, None
    what = "JSON" if path.suffix.lower() == ".json" else "YAML"
    try:
        spec = json.loads(text) if what == "JSON" else yaml.load(text, Loader=_SpecLoader)  # a SafeLoader
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise TrajectoryError("file", f"not valid {what}: {exc}", src) from None
    except (RecursionError, ValueError) as exc:  # nested thousands deep; an integer beyond 4300 digits
        raise TrajectoryError("file", f"not valid {what}: {type(exc).__name__}", src) from None
    return src, None, spec


def load_trajectory(path: str | Path) -> Trajectory:
    """A spec file (.yaml/.yml/.json) or a CSV table (header t_s,position_nm)."""
    src, text, spec = read_spec_file(path)
    if text is not None:
        return _load_csv(text, src)
    return from_spec(spec, source=src)


def _load_csv(text: str, src: str) -> Table:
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
        raise TrajectoryError(exc.field, str(exc).split(": ", 1)[1], src) from None


PAPER = {"square": Square(), "trapezoid": Trapezoid()}


def named_or_file(name_or_path: str) -> Trajectory:
    """``square`` / ``trapezoid`` (the seed's two, with piezod's periods) or a file."""
    if name_or_path in PAPER:
        return PAPER[name_or_path]
    return load_trajectory(name_or_path)


# -- validation -------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrajectoryLimits:
    """What a trajectory must respect, and where the loop samples it.

    position_min_nm, position_max_nm [nm]: the reach ∩ the position limits; slew_v_per_s [V/s];
    gain_min_nm_per_v [nm/V]: the smallest slope αk (class I), for the slew check; dt_s [s]: the
    loop period; offset_s [s]: where in each tick the loop takes its reference, in (−dt_s, 0]
    (``piezod.runtime.lockstep.reference_offset_s``: −(sensor latency mod dt)); lag_s [s]: the
    plate's envelope time constant τ (the profile's ``dynamics.lag_s``; 0: no band limit).
    """

    position_min_nm: float
    position_max_nm: float
    slew_v_per_s: float
    gain_min_nm_per_v: float
    dt_s: float
    max_duration_s: float = MAX_DURATION_S
    offset_s: float = 0.0
    lag_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"dt_s must be finite and > 0, got {self.dt_s!r}")
        if not (math.isfinite(self.offset_s) and -self.dt_s < self.offset_s <= 0):
            raise ValueError(f"offset_s must lie in (−dt_s, 0] = ({-self.dt_s:g}, 0] s, got {self.offset_s!r}")
        if not (math.isfinite(self.lag_s) and self.lag_s >= 0):
            raise ValueError(f"lag_s must be finite and ≥ 0, got {self.lag_s!r}")

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.dt_s

    @property
    def nyquist_hz(self) -> float:
        """Half the loop rate: the highest frequency the loop's samples can represent."""
        return 0.5 / self.dt_s

    @property
    def band_hz(self) -> float:
        """The plate's band 1/(2π·lag_s) [Hz] (inf without a lag): a first-order lag's corner."""
        return math.inf if self.lag_s == 0 else 1.0 / (2 * math.pi * self.lag_s)


def loop_ticks(duration_s: float, dt_s: float) -> int:
    """The ticks of a run of duration_s [s] at period dt_s [s]: t = 0 … duration inclusive."""
    return int(math.floor(duration_s / dt_s + 1e-9)) + 1


def loop_times_s(duration_s: float, limits: TrajectoryLimits) -> np.ndarray:
    """The instants [s] at which the loop takes the reference: tick k (k = 0 … ticks, one more than
    the run for the last tick's rate) at max(k·dt + offset_s, 0)."""
    n = loop_ticks(duration_s, limits.dt_s)
    return np.clip(np.arange(n + 1) * limits.dt_s + limits.offset_s, 0.0, None)


def reference_nm(traj: Trajectory, limits: TrajectoryLimits) -> np.ndarray:
    """The reference the loop follows [nm], shape (ticks + 1,): y_m at ``loop_times_s``. Not
    validated: ``validate`` checks and returns this very array."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.asarray(traj.position_nm(loop_times_s(traj.duration_s, limits)), dtype=np.float64)


def sample(traj: Trajectory, dt_s: float, offset_s: float = 0.0) -> np.ndarray:
    """y_m where a loop of period dt_s [s] with reference offset offset_s [s] takes it (ticks + 1
    samples; ``reference_nm``)."""
    limits = TrajectoryLimits(position_min_nm=-math.inf, position_max_nm=math.inf, slew_v_per_s=math.inf,
                              gain_min_nm_per_v=1.0, dt_s=dt_s, offset_s=offset_s)
    return reference_nm(traj, limits)


def check_content(traj: Trajectory, limits: TrajectoryLimits) -> None:
    """Refuse content the loop cannot represent or the plate cannot follow, before sampling.

    1. Nyquist: a periodic kind's fundamental 1/period (a sine's frequency_hz) must lie below the
       loop's Nyquist frequency rate/2; at or above it the samples alias (a 10 kHz sine sampled at
       10 kHz is a constant).
    2. Resolution: each piece of a shape — a square's high and low parts, a trapezoid's four
       segments, a staircase's step — must last at least one tick dt, or the loop may skip it.
    3. Band: a periodic kind's fundamental must not exceed the plate's band 1/(2π·lag_s). The
       displacement follows the drive through a first-order lag τ = lag_s (a resonantly driven
       plate's envelope: 1/(2πτ) = f0/(2Q), half its resonance's width); above its corner the
       plate attenuates and delays, and following anyway needs a drive √(1 + (2πfτ)²) times the
       displacement (> √2 above the corner) from a model inversion whose errors grow with 2πfτ.
       piezod refuses that rather than run a reference the axis cannot follow.
    Tables are checked only where the loop samples them (``validate``): what lies between two
    ticks is not seen.
    """
    pieces = traj.segments()
    fundamental = traj.fundamental()
    if fundamental is not None:
        name, hz, how = fundamental
        if not hz < limits.nyquist_hz:
            raise TrajectoryError(name, f"{how} is at or above {limits.nyquist_hz:.6g} Hz, the Nyquist frequency of "
                                        f"the {limits.rate_hz:.6g} Hz loop (half its rate): the loop cannot "
                                        "represent it")
    for piece_field, seconds, what in pieces:
        if seconds < limits.dt_s * (1 - 1e-9):
            raise TrajectoryError(piece_field, f"{what} lasts {seconds:.6g} s, shorter than one tick of the "
                                        f"{limits.rate_hz:.6g} Hz loop ({limits.dt_s:.6g} s): the loop cannot "
                                        "resolve it")
    if fundamental is not None and hz > limits.band_hz:
        raise TrajectoryError(name, f"{how} is above {limits.band_hz:.6g} Hz, the plate's band 1/(2π·lag_s) with "
                                    f"lag_s = {limits.lag_s:.6g} s (the profile's dynamics): the displacement "
                                    "cannot follow it")


def validate(traj: Trajectory, limits: TrajectoryLimits) -> np.ndarray:
    """Check traj against the limits; return the reference the loop will follow (``reference_nm``:
    y_m at each tick's reference instant max(k·dt + offset_s, 0), k = 0 … ticks).

    Checks, in order, each error naming the spec field and the limit: duration ≤ max_duration_s
    and ≤ MAX_SAMPLES ticks; ``check_content`` (Nyquist, resolution, band); then on the very
    samples the loop takes: finite, inside [position_min_nm, position_max_nm], and no step from
    one tick to the next needing more than slew_v_per_s at gain_min_nm_per_v.
    """
    if not traj.duration_s <= limits.max_duration_s:
        raise TrajectoryError("duration_s", f"{traj.duration_s} s exceeds the limit of {limits.max_duration_s} s")
    n = traj.duration_s / limits.dt_s
    if n > MAX_SAMPLES:
        raise TrajectoryError("duration_s", f"{n:.3g} loop ticks exceed the limit of {MAX_SAMPLES}")
    check_content(traj, limits)
    t = loop_times_s(traj.duration_s, limits)
    ym = reference_nm(traj, limits)
    bad = np.flatnonzero(~np.isfinite(ym))
    if bad.size:
        raise TrajectoryError(traj._range_field(True), f"not finite at t = {t[bad[0]]:g} s")
    lo, hi = limits.position_min_nm, limits.position_max_nm
    i_hi, i_lo = int(np.argmax(ym)), int(np.argmin(ym))
    if ym[i_hi] > hi:
        raise TrajectoryError(traj._range_field(True), f"reaches {ym[i_hi]:.6g} nm at t = {t[i_hi]:g} s, "
                              f"above the limit {hi:.6g} nm (reachable range and position limits)")
    if ym[i_lo] < lo:
        raise TrajectoryError(traj._range_field(False), f"reaches {ym[i_lo]:.6g} nm at t = {t[i_lo]:g} s,"
                              f" below the limit {lo:.6g} nm (reachable range and position limits)")
    steps = np.abs(np.diff(ym))
    i = int(np.argmax(steps))
    need = steps[i] / limits.dt_s / limits.gain_min_nm_per_v
    if need > limits.slew_v_per_s:
        raise TrajectoryError(traj._rate_field(), f"too fast: {steps[i]:.6g} nm in one {limits.dt_s:g} s tick at "
                              f"t = {t[i]:g} s needs {need:.6g} V/s, above the slew limit "
                              f"{limits.slew_v_per_s:.6g} V/s")
    return ym
