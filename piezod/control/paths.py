"""Stage paths: references for several axes at once — raster, spiral, Lissajous, multi-axis tables,
or one 1-D trajectory per axis — each axis's reference a 1-D ``Trajectory`` validated unchanged.

A ``StagePath`` maps the axes it names to their trajectories; its run lasts the longest of them.
``stage_from_spec(spec, axes)`` builds one from a mapping (strictly typed like
``trajectory.from_spec``); ``validate_stage`` validates every axis against its own limits and
returns the references on one time base; ``named_stage`` gives piezoctl's defaults;
``load_stage_path`` reads a YAML/JSON spec or a CSV table (header ``t_s,x_nm,y_nm``).

Shapes (T_L = 1/line_rate_hz the line period, τ = turnaround the turnaround fraction, T_t = τ·T_L):

* raster, bidirectional: the fast axis sweeps at constant speed v over the central part of each
  line, and turns around in T_t with the half-cosine velocity v·cos(π s/T_t), s ∈ [0, T_t] (velocity
  and acceleration continuous); the turnaround reaches the range's end e = v·T_t/π beyond the
  constant-speed part, so lo…hi is covered exactly and never exceeded:
  v = (hi − lo)·line_rate_hz / (1 − τ + 2τ/π). The run starts at rest at lo (mid-turnaround) and
  ends at rest at lo or hi.
* raster, unidirectional: every line sweeps lo → hi at v; the fly-back takes T_t with the
  raised-cosine velocity (v/τ)·(τ − 1 + cos(2π s/T_t)), which returns −v·(1 − τ)·T_L to the
  scan's start; it overshoots by e = v·T_L/(2π)·(sin φ0 − (1 − τ)·φ0), φ0 = arccos(1 − τ), so
  v = (hi − lo)·line_rate_hz / (1 − τ + (sin φ0 − (1 − τ)·φ0)/π). Its peak fly-back speed is
  v·(2 − τ)/τ (19·v at τ = 0.1): unidirectional rasters want a larger turnaround.
* raster, slow axis: holds at lo + i·pitch, pitch = (hi − lo)/(lines − 1), during line i's scan
  and steps by one pitch during each turnaround: pitch·(1 − cos(π s/T_t))/2 (velocity continuous).
* spiral (Archimedean, r = b·θ, b = radius_nm/(2π·turns), θ ∈ [0, 2π·turns]): x = cx + r cos θ,
  y = cy + r sin θ. CAV: θ = 2π·frequency_hz·t. CLV: the arc length
  s(θ) = (b/2)(θ√(1 + θ²) + asinh θ) grows as speed·t, so ω = speed/(b√(1 + θ²)); near the
  centre ω is capped at 2π·max_frequency_hz (θ = 2π·max_frequency_hz·t until ω falls below it).
* lissajous: x = cx + ax·sin(2π fx t + phase_rad), y = cy + ay·sin(2π fy t), each times the
  envelope (1 − cos(π t/ramp_s))/2 for t < ramp_s.

Errors are ``TrajectoryError``; a per-axis spec's carry the field ``axes.<axis>.<field>`` and a
message starting ``axis <axis>: ``; ``validate_stage``'s the field ``<axis>.<field>``.
"""

from __future__ import annotations

import csv
import json
import math
import numbers
import reprlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from functools import cached_property
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from piezod.control import trajectory as tj
from piezod.control.trajectory import (
    MAX_TABLE_POINTS,
    Table,
    Trajectory,
    TrajectoryError,
    TrajectoryLimits,
    from_spec,
    make_table,
    validate,
)

STAGE_KINDS = ("raster", "spiral", "lissajous", "table")  # 2-D/3-D kinds
ONE_D_KINDS = tuple(tj._FIELDS)  # trajectory.from_spec's kinds
NAMED = ("raster", "spiral", "lissajous")

MAX_LINES = 100_000
MAX_TURNS = 1e6
CLV_CAP_RATIO = 10.0  # CLV default max_frequency_hz: 10 × the outer turn's revolution frequency
LISSAJOUS_MAX_RATIO_TERM = 100  # fx/fy = p/q with p, q ≤ 100: one full figure; else the default
LISSAJOUS_DEFAULT_S = 0.1

_repr = reprlib.Repr()
_repr.maxstring = 30
_repr.maxother = 30
_repr.maxlevel = 3


def _brief(v: Any) -> str:
    """repr, short and safe for any nesting depth."""
    return _repr.repr(v)


def _message(exc: TrajectoryError) -> str:
    """The message of a TrajectoryError without its "source: field: " prefix."""
    text = str(exc)
    prefix = (f"{exc.source}: " if exc.source else "") + f"{exc.field}: "
    return text[len(prefix):] if text.startswith(prefix) else text


# -- per-axis trajectories --------------------------------------------------------------------

CHUNK = 1 << 20  # samples evaluated at once: bounds the temporaries of an hour-long run's reference


def _chunked(fn, t) -> np.ndarray:
    """fn over t [s] (any shape), CHUNK samples at a time."""
    t = np.asarray(t, dtype=np.float64)
    if t.size <= CHUNK:
        return np.asarray(fn(t), dtype=np.float64).reshape(t.shape)
    flat = t.ravel()
    out = np.empty(flat.size)
    for i in range(0, flat.size, CHUNK):
        out[i:i + CHUNK] = fn(flat[i:i + CHUNK])
    return out.reshape(t.shape)


def _clip_t(t, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """t as float array clipped to [0, duration]; and where it was inside (rate ≠ 0 only there)."""
    t = np.asarray(t, dtype=np.float64)
    return np.clip(t, 0.0, duration_s), (t >= 0.0) & (t <= duration_s)


@dataclass(frozen=True)
class _Chunked(Trajectory):
    """position_nm and rate_nm_per_s evaluated CHUNK samples at a time by _position and _rate."""

    def position_nm(self, t):
        return _chunked(self._position, t)

    def rate_nm_per_s(self, t):
        return _chunked(self._rate, t)

    def _position(self, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _rate(self, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError


@dataclass(frozen=True)
class _Raster(_Chunked):
    """Common geometry of a raster's two axes (see the module docstring)."""

    duration_s: float
    low_nm: float
    high_nm: float
    line_rate_hz: float
    lines: int
    bidirectional: bool
    turnaround: float
    range_field: ClassVar[str] = ""

    @property
    def line_period_s(self) -> float:
        return 1.0 / self.line_rate_hz

    @property
    def turnaround_s(self) -> float:
        return self.turnaround * self.line_period_s

    @cached_property
    def _phi0(self) -> float:
        """Unidirectional: the fly-back phase 2π·s0/T_t where the velocity first crosses zero."""
        return math.acos(1.0 - self.turnaround)

    @property
    def lead_in_s(self) -> float:
        """s0: time from the turnaround's start to the fast axis's extreme (zero velocity)."""
        if self.bidirectional:
            return self.turnaround_s / 2
        return self._phi0 * self.turnaround_s / (2 * math.pi)

    @cached_property
    def speed_nm_per_s(self) -> float:
        """The fast axis's constant scan speed v [nm/s]."""
        tau = self.turnaround
        if self.bidirectional:
            k = 1 - tau + 2 * tau / math.pi
        else:
            k = 1 - tau + (math.sin(self._phi0) - (1 - tau) * self._phi0) / math.pi
        return (self.high_nm - self.low_nm) * self.line_rate_hz / k

    @property
    def excursion_nm(self) -> float:
        """e: how far the turnaround goes beyond the constant-speed part, at each end."""
        v, tl = self.speed_nm_per_s, self.line_period_s
        if self.bidirectional:
            return v * self.turnaround_s / math.pi
        return v * tl / (2 * math.pi) * (math.sin(self._phi0) - (1 - self.turnaround) * self._phi0)

    def segments(self):
        return [("turnaround", self.turnaround_s, "the turnaround turnaround/line_rate_hz")]

    def _range_field(self, upper: bool) -> str:
        return self.range_field

    def _rate_field(self) -> str:
        return "line_rate_hz"


@dataclass(frozen=True)
class RasterFast(_Raster):
    """A raster's fast axis: constant-speed sweeps lo ↔ hi (or lo → hi with a fly-back) joined by
    smooth turnarounds; starts at rest at low_nm."""

    kind: ClassVar[str] = "raster_fast"
    range_field: ClassVar[str] = "fast_range_nm"

    @property
    def period_s(self) -> float:
        return self.line_period_s * (2 if self.bidirectional else 1)

    def fundamental(self):
        if self.bidirectional:
            f = self.line_rate_hz / 2
            return "line_rate_hz", f, (f"the raster's fast-axis fundamental line_rate_hz/2 = {f:.6g} Hz "
                                       f"(line_rate_hz = {self.line_rate_hz:.6g}: a trace and a retrace per period)")
        f = self.line_rate_hz
        return "line_rate_hz", f, (f"the raster's fast-axis fundamental line_rate_hz = {f:.6g} Hz "
                                   "(one line and its fly-back per period)")

    def _bidirectional(self, t, rate: bool):
        lo, hi, v, e = self.low_nm, self.high_nm, self.speed_nm_per_s, self.excursion_nm
        tl, tt = self.line_period_s, self.turnaround_s
        h, ts = tt / 2, tl - tt
        u = np.mod(t, 2 * tl)
        back = u >= tl
        w = np.where(back, u - tl, u)  # the forward half period lo → hi
        z = w - h - ts
        if rate:
            g = np.where(w < h, v * np.sin(np.pi * w / tt),
                         np.where(z < 0, v, v * np.cos(np.pi * z / tt)))
            return np.where(back, -g, g)
        g = np.where(w < h, lo + e * (1 - np.cos(np.pi * w / tt)),
                     np.where(z < 0, lo + e + v * (w - h), hi - e + e * np.sin(np.pi * z / tt)))
        return np.where(back, lo + hi - g, g)

    def _unidirectional(self, t, rate: bool):
        v, e, tau = self.speed_nm_per_s, self.excursion_nm, self.turnaround
        tl, tt, s0 = self.line_period_s, self.turnaround_s, self.lead_in_s
        ts = tl - tt
        u = np.mod(t, tl)
        scan = (u >= s0) & (u < s0 + ts)
        s = np.mod(u - s0 - ts, tl)  # time into the fly-back, which starts at the scan's end
        w = 2 * np.pi * s / tt
        if rate:
            return np.where(scan, v, v / tau * (tau - 1 + np.cos(w)))
        a, b = self.low_nm + e, self.high_nm - e
        fly = b + v / tau * ((tau - 1) * s + tt / (2 * np.pi) * np.sin(w))
        return np.where(scan, a + v * (u - s0), fly)

    def _position(self, t):
        t, _ = _clip_t(t, self.duration_s)
        return self._bidirectional(t, False) if self.bidirectional else self._unidirectional(t, False)

    def _rate(self, t):
        t, inside = _clip_t(t, self.duration_s)
        r = self._bidirectional(t, True) if self.bidirectional else self._unidirectional(t, True)
        return np.where(inside, r, 0.0)


@dataclass(frozen=True)
class RasterSlow(_Raster):
    """A raster's slow axis: holds at low_nm + i·pitch during line i, steps during each turnaround."""

    kind: ClassVar[str] = "raster_slow"
    range_field: ClassVar[str] = "slow_range_nm"

    @property
    def pitch_nm(self) -> float:
        return (self.high_nm - self.low_nm) / (self.lines - 1)

    def _step(self, t):
        """(steps completed so far incl. the fraction of the current one, in [0, lines−1]; phase
        within the current step or -1 when holding)."""
        tl, tt = self.line_period_s, self.turnaround_s
        tp = t + (tt - self.lead_in_s)  # step i spans tp ∈ [(i+1)·T_L, (i+1)·T_L + T_t]
        k = np.floor(tp / tl)
        w = tp - k * tl
        stepping = (w < tt) & (k >= 1) & (k <= self.lines - 1)
        frac = np.where(w < tt, (1 - np.cos(np.pi * w / tt)) / 2, 1.0)
        return np.clip(k - 1 + frac, 0.0, self.lines - 1), np.where(stepping, w, -1.0)

    def _position(self, t):
        t, _ = _clip_t(t, self.duration_s)
        level, _ = self._step(t)
        return self.low_nm + self.pitch_nm * level

    def _rate(self, t):
        t, inside = _clip_t(t, self.duration_s)
        _, w = self._step(t)
        tt = self.turnaround_s
        r = np.where(w >= 0, self.pitch_nm * np.pi / (2 * tt) * np.sin(np.pi * np.maximum(w, 0) / tt), 0.0)
        return np.where(inside, r, 0.0)


def _arc(theta, b: float):
    """Arc length [nm] of r = b·θ from 0 to θ: (b/2)(θ√(1 + θ²) + asinh θ)."""
    return b / 2 * (theta * np.sqrt(1 + theta * theta) + np.arcsinh(theta))


def _inverse_arc(s, b: float) -> np.ndarray:
    """θ with _arc(θ, b) = s: Newton from min(√(2x), x), x = s/b, above the root of the convex g
    (g(θ) = θ√(1 + θ²) + asinh θ = 2x ≥ max(θ², 2θ)), so it converges monotonically."""
    x = np.maximum(np.asarray(s, dtype=np.float64) / b, 0.0)
    th = np.minimum(np.sqrt(2 * x), x)
    for _ in range(100):
        step = (th * np.sqrt(1 + th * th) + np.arcsinh(th) - 2 * x) / (2 * np.sqrt(1 + th * th))
        th = np.maximum(th - step, 0.0)
        if not np.any(np.abs(step) > 1e-15 * (1 + th)):
            break
    return th


@dataclass(frozen=True)
class SpiralAxis(_Chunked):
    """One coordinate of an Archimedean spiral: component 0 is c + r cos θ, 1 is c + r sin θ."""

    kind: ClassVar[str] = "spiral_axis"
    duration_s: float
    component: int
    center_nm: float
    radius_nm: float
    turns: float
    mode: str  # "cav" | "clv"
    frequency_hz: float = 0.0  # CAV
    speed_nm_per_s: float = 0.0  # CLV
    max_frequency_hz: float = 0.0  # CLV
    inward: bool = False
    timing_field: str = field(default="frequency_hz", compare=False)

    @property
    def b_nm(self) -> float:
        return self.radius_nm / (2 * math.pi * self.turns)

    @property
    def theta_end(self) -> float:
        return 2 * math.pi * self.turns

    @cached_property
    def _cap(self) -> tuple[float, float]:
        """CLV: (θc, tc), where the capped start θ = 2π·max_frequency_hz·t ends."""
        return _clv_cap(self.speed_nm_per_s, self.max_frequency_hz, self.b_nm, self.theta_end)

    def _theta(self, t):
        """(θ, ω) going outward at time t ∈ [0, duration]."""
        if self.mode == "cav":
            w = 2 * np.pi * self.frequency_hz
            return np.minimum(w * t, self.theta_end), np.full(np.shape(t), w)
        th_c, t_c = self._cap
        v, b, wmax = self.speed_nm_per_s, self.b_nm, 2 * np.pi * self.max_frequency_hz
        free = _inverse_arc(float(_arc(th_c, b)) + v * np.maximum(t - t_c, 0.0), b)
        th = np.minimum(np.where(t < t_c, wmax * t, free), self.theta_end)
        return th, np.where(t < t_c, wmax, v / (b * np.sqrt(1 + th * th)))

    def _eval(self, t, rate: bool):
        t, inside = _clip_t(t, self.duration_s)
        tau = self.duration_s - t if self.inward else t
        th, w = self._theta(tau)
        b = self.b_nm
        c, s = np.cos(th), np.sin(th)
        if not rate:
            return self.center_nm + b * th * (c if self.component == 0 else s)
        r = b * w * ((c - th * s) if self.component == 0 else (s + th * c))
        return np.where(inside, -r if self.inward else r, 0.0)

    def _position(self, t):
        return self._eval(t, False)

    def _rate(self, t):
        return self._eval(t, True)

    def fundamental(self):
        if self.mode == "cav":
            f = self.frequency_hz
            return self.timing_field, f, f"the spiral's revolution frequency {f:.6g} Hz ({self.timing_field})"
        f_centre = self.speed_nm_per_s / (2 * math.pi * self.b_nm)
        if f_centre > self.max_frequency_hz:
            f = self.max_frequency_hz
            return "max_frequency_hz", f, f"the spiral's capped revolution frequency max_frequency_hz = {f:.6g} Hz"
        return self.timing_field, f_centre, (f"the spiral's revolution frequency at its centre {f_centre:.6g} Hz "
                                             f"(speed_nm_per_s/(2π·b), from {self.timing_field})")

    def _range_field(self, upper: bool) -> str:
        return "radius_nm"

    def _rate_field(self) -> str:
        return self.timing_field


def _clv_cap(v: float, fmax: float, b: float, theta_end: float) -> tuple[float, float]:
    """(θc, tc): ω = v/(b√(1 + θ²)) exceeds 2π·fmax for θ < θc = √(ratio² − 1), ratio = v/(2π fmax b)."""
    ratio = v / (2 * math.pi * fmax * b)
    th_c = math.sqrt((ratio - 1) * (ratio + 1)) if ratio > 1 else 0.0
    th_c = min(th_c, theta_end)
    return th_c, th_c / (2 * math.pi * fmax)


def _clv_duration(v: float, fmax: float, b: float, theta_end: float) -> float:
    th_c, t_c = _clv_cap(v, fmax, b, theta_end)
    return t_c + float(_arc(theta_end, b) - _arc(th_c, b)) / v


@dataclass(frozen=True)
class LissajousAxis(_Chunked):
    """center + amplitude·env(t)·sin(2π f t + phase); env = (1 − cos(π t/ramp_s))/2 for t < ramp_s, else 1."""

    kind: ClassVar[str] = "lissajous_axis"
    duration_s: float
    center_nm: float
    amplitude_nm: float
    frequency_hz: float
    phase_rad: float = 0.0
    ramp_s: float = 0.0

    @property
    def period_s(self) -> float:
        return 1.0 / self.frequency_hz

    def _env(self, t):
        if self.ramp_s == 0:
            return np.ones(np.shape(t)), np.zeros(np.shape(t))
        x = np.clip(t / self.ramp_s, 0.0, 1.0)
        inside = (t > 0) & (t < self.ramp_s)
        return (1 - np.cos(np.pi * x)) / 2, np.where(inside, np.pi / (2 * self.ramp_s) * np.sin(np.pi * x), 0.0)

    def _position(self, t):
        env, _ = self._env(t)
        return self.center_nm + self.amplitude_nm * env * np.sin(2 * np.pi * self.frequency_hz * t + self.phase_rad)

    def _rate(self, t):
        env, denv = self._env(t)
        w = 2 * np.pi * self.frequency_hz
        ph = w * t + self.phase_rad
        return self.amplitude_nm * (denv * np.sin(ph) + env * w * np.cos(ph))

    def fundamental(self):
        f = self.frequency_hz
        return "frequency_hz", f, f"the Lissajous frequency_hz {f:.6g} Hz"

    def segments(self):
        return [("ramp_s", self.ramp_s, "the ramp ramp_s")] if self.ramp_s > 0 else []

    def _range_field(self, upper: bool) -> str:
        return "amplitude_nm"

    def _rate_field(self) -> str:
        return "frequency_hz"


# -- the stage path ---------------------------------------------------------------------------

@dataclass(frozen=True)
class StagePath:
    """The references of the axes a path names (axis → 1-D Trajectory); the run lasts duration_s,
    the longest of them. ``spec()`` is the normalised spec (all defaults resolved); for raster,
    spiral, lissajous and per-axis parametric specs ``stage_from_spec(path.spec(), axes)`` rebuilds
    an equal path."""

    kind: str
    axes: dict[str, Trajectory]
    duration_s: float
    params: dict = field(default_factory=dict, compare=False, repr=False)

    def spec(self) -> dict:
        if self.params:
            return json.loads(json.dumps(self.params))  # a deep copy, JSON-able by construction
        return {"kind": "axes", "axes": {a: t.spec() for a, t in self.axes.items()}}


# -- spec parsing -----------------------------------------------------------------------------

def _real(name: str, v: Any) -> float:
    if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Real):
        raise TrajectoryError(name, f"a number is needed, got {_brief(v)} ({type(v).__name__})")
    try:
        x = float(v)
    except (OverflowError, ValueError, TypeError):
        raise TrajectoryError(name, "must be a finite number") from None
    if not math.isfinite(x):
        raise TrajectoryError(name, f"must be finite, got {x!r}")
    return x


def _positive(name: str, v: Any) -> float:
    x = _real(name, v)
    if x <= 0:
        raise TrajectoryError(name, f"must be > 0, got {x!r}")
    return x


def _nonneg(name: str, v: Any) -> float:
    x = _real(name, v)
    if x < 0:
        raise TrajectoryError(name, f"must be ≥ 0, got {x!r}")
    return x


def _integer(name: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Integral):
        raise TrajectoryError(name, f"an integer is needed, got {_brief(v)} ({type(v).__name__})")
    n = int(v)
    if not lo <= n <= hi:
        raise TrajectoryError(name, f"must be in [{lo}, {hi}], got {_brief(n)}")
    return n


def _boolean(name: str, v: Any) -> bool:
    if not isinstance(v, bool | np.bool_):
        raise TrajectoryError(name, f"true or false is needed, got {_brief(v)} ({type(v).__name__})")
    return bool(v)


def _choice(name: str, v: Any, choices: Sequence[str]) -> str:
    if not isinstance(v, str) or v not in choices:
        raise TrajectoryError(name, f"one of {', '.join(repr(c) for c in choices)}, got {_brief(v)}")
    return v


def _pair(name: str, v: Any, what: str = "[x, y]") -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        n = f"{len(v)} values" if isinstance(v, list | tuple) else _brief(v)
        raise TrajectoryError(name, f"a list of two numbers {what} is needed, got {n}")
    return _real(f"{name}[0]", v[0]), _real(f"{name}[1]", v[1])


def _range(name: str, v: Any) -> tuple[float, float]:
    lo, hi = _pair(name, v, "[lo, hi]")
    if not lo < hi:
        raise TrajectoryError(name, f"needs lo < hi, got [{lo:g}, {hi:g}]")
    return lo, hi


def _axis(name: str, v: Any, axes: Sequence[str]) -> str:
    if not isinstance(v, str) or v not in axes:
        raise TrajectoryError(name, f"unknown axis {_brief(v)}; the stage's axes: {', '.join(axes)}")
    return v


def _axis_list(name: str, v: Any, axes: Sequence[str], n: int | None) -> list[str]:
    if not isinstance(v, list | tuple) or not v or (n is not None and len(v) != n):
        want = f"{n} axis names" if n is not None else "a non-empty list of axis names"
        got = f"{len(v)} names" if isinstance(v, list | tuple) else _brief(v)
        raise TrajectoryError(name, f"{want} from the stage's ({', '.join(axes)}) is needed, got {got}")
    if len(v) > len(axes):
        raise TrajectoryError(name, f"{len(v)} names, but the stage has {len(axes)} axes ({', '.join(axes)})")
    out = [_axis(f"{name}[{i}]", a, axes) for i, a in enumerate(v)]
    for i, a in enumerate(out):
        if a in out[:i]:
            raise TrajectoryError(f"{name}[{i}]", f"axis {a!r} named twice")
    return out


def _default_pair_axes(kind: str, axes: Sequence[str]) -> list[str]:
    if len(axes) < 2:
        raise TrajectoryError("axes", f"a {kind} needs two axes; the stage has {len(axes)} ({', '.join(axes)})")
    return [axes[0], axes[1]]


def _check_fields(kind: str, spec: Mapping, allowed: Sequence[str]) -> None:
    for key in spec:
        if key != "kind" and key not in allowed:
            raise TrajectoryError(key if isinstance(key, str) else _brief(key),
                                  f"not a field of a {kind} path; fields: {', '.join(allowed)}")


def _agree(derived: float, given: float | None, how: str) -> float:
    """duration_s given next to the parameters it derives from must agree with them (1e-9 relative)."""
    if given is not None and not abs(given - derived) <= 1e-9 * derived:
        raise TrajectoryError("duration_s", f"{given:.9g} s disagrees with {how} = {derived:.9g} s; give one of them")
    return derived


def _finite_duration(d: float, how: str) -> float:
    if not (math.isfinite(d) and d > 0):
        raise TrajectoryError("duration_s", f"{how} gives {d!r} s: out of range")
    return d


_RASTER = ("fast_axis", "slow_axis", "fast_range_nm", "slow_range_nm", "lines", "line_rate_hz", "bidirectional",
           "turnaround", "duration_s")


def _raster(spec: Mapping, axes: Sequence[str]) -> StagePath:
    _check_fields("raster", spec, _RASTER)
    if "fast_axis" not in spec or "slow_axis" not in spec:
        _default_pair_axes("raster", axes)
    fast = _axis("fast_axis", spec["fast_axis"], axes) if "fast_axis" in spec else None
    slow = _axis("slow_axis", spec["slow_axis"], axes) if "slow_axis" in spec else None
    # a default is the stage's first axis the other one does not take
    fast = fast if fast is not None else next(a for a in axes if a != slow)
    slow = slow if slow is not None else next(a for a in axes if a != fast)
    if fast == slow:
        raise TrajectoryError("slow_axis", f"must differ from fast_axis, both {fast!r}")
    f_lo, f_hi = _range("fast_range_nm", spec.get("fast_range_nm", (-100.0, 100.0)))
    s_lo, s_hi = _range("slow_range_nm", spec.get("slow_range_nm", (-100.0, 100.0)))
    lines = _integer("lines", spec.get("lines", 10), 2, MAX_LINES)
    rate = _positive("line_rate_hz", spec.get("line_rate_hz", 100.0))
    bidir = _boolean("bidirectional", spec.get("bidirectional", True))
    tau = _positive("turnaround", spec.get("turnaround", 0.1))
    if tau > 0.5:
        raise TrajectoryError("turnaround", f"a fraction of the line period in (0, 0.5], got {tau!r}")
    given = _positive("duration_s", spec["duration_s"]) if "duration_s" in spec else None
    duration = _agree(_finite_duration(lines / rate, "lines/line_rate_hz"), given, "lines/line_rate_hz")
    common = {"duration_s": duration, "line_rate_hz": rate, "lines": lines, "bidirectional": bidir,
              "turnaround": tau}
    fast_t = RasterFast(low_nm=f_lo, high_nm=f_hi, **common)
    slow_t = RasterSlow(low_nm=s_lo, high_nm=s_hi, **common)
    for name, t in (("fast_range_nm", fast_t), ("slow_range_nm", slow_t)):
        if not math.isfinite(t.speed_nm_per_s) or (isinstance(t, RasterSlow) and not math.isfinite(t.pitch_nm)):
            raise TrajectoryError(name, "the range and line rate give a speed out of range")
    params = {"kind": "raster", "fast_axis": fast, "slow_axis": slow, "fast_range_nm": [f_lo, f_hi],
              "slow_range_nm": [s_lo, s_hi], "lines": lines, "line_rate_hz": rate, "bidirectional": bidir,
              "turnaround": tau, "duration_s": duration}
    by_axis = {fast: fast_t, slow: slow_t}
    return StagePath("raster", {a: by_axis[a] for a in axes if a in by_axis}, duration, params)


_SPIRAL = ("axes", "center_nm", "radius_nm", "turns", "mode", "frequency_hz", "speed_nm_per_s", "max_frequency_hz",
           "duration_s", "inward")


def _solve_clv_speed(duration: float, fmax: float | None, radius: float, b: float, theta_end: float) -> float:
    """CLV speed [nm/s] giving the duration. Default cap (fmax ∝ speed): D ∝ 1/speed. Given cap:
    D(speed) is non-increasing, between arc/speed and arc/speed + turns/fmax: bisect."""
    if fmax is None:
        d1 = _clv_duration(1.0, CLV_CAP_RATIO / (2 * math.pi * radius), b, theta_end)
        return d1 / duration
    turns = theta_end / (2 * math.pi)
    floor_s = turns / fmax
    if not duration > floor_s * (1 + 1e-9):
        raise TrajectoryError("duration_s", f"{duration:.6g} s is not above turns/max_frequency_hz = {floor_s:.6g} s, "
                                            "the time of the whole spiral at the capped frequency")
    arc = float(_arc(theta_end, b))
    lo, hi = math.log(arc / duration), math.log(arc / (duration - floor_s))
    for _ in range(200):
        mid = (lo + hi) / 2
        if _clv_duration(math.exp(mid), fmax, b, theta_end) > duration:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-15:
            break
    return math.exp(hi)


def _spiral(spec: Mapping, axes: Sequence[str]) -> StagePath:
    _check_fields("spiral", spec, _SPIRAL)
    names = _axis_list("axes", spec["axes"], axes, 2) if "axes" in spec else _default_pair_axes("spiral", axes)
    cx, cy = _pair("center_nm", spec.get("center_nm", (0.0, 0.0)))
    radius = _positive("radius_nm", spec.get("radius_nm", 100.0))
    turns = _positive("turns", spec.get("turns", 10.0))
    if turns > MAX_TURNS:
        raise TrajectoryError("turns", f"{turns:g} exceeds the limit of {MAX_TURNS:g}")
    mode = _choice("mode", spec.get("mode", "cav"), ("cav", "clv"))
    inward = _boolean("inward", spec.get("inward", False))
    given = _positive("duration_s", spec["duration_s"]) if "duration_s" in spec else None
    freq = _positive("frequency_hz", spec["frequency_hz"]) if "frequency_hz" in spec else None
    b, theta_end = radius / (2 * math.pi * turns), 2 * math.pi * turns
    if not (math.isfinite(b) and b > 0):
        raise TrajectoryError("turns", f"radius_nm/(2π·turns) = {b!r} nm per radian is out of range")
    extra: dict[str, Any]
    if mode == "cav":
        for key in ("speed_nm_per_s", "max_frequency_hz"):
            if key in spec:
                raise TrajectoryError(key, "a field of a clv spiral only (mode: clv)")
        timing = "frequency_hz" if freq is not None or given is None else "duration_s"
        if freq is None:
            freq = turns / given if given is not None else 50.0
        _positive("frequency_hz", freq)
        duration = _agree(_finite_duration(turns / freq, "turns/frequency_hz"), given if timing != "duration_s"
                          else None, "turns/frequency_hz")
        extra = {"frequency_hz": freq}
    else:
        speed = _positive("speed_nm_per_s", spec["speed_nm_per_s"]) if "speed_nm_per_s" in spec else None
        fmax = _positive("max_frequency_hz", spec["max_frequency_hz"]) if "max_frequency_hz" in spec else None
        if speed is not None and freq is not None:
            raise TrajectoryError("frequency_hz", "a clv spiral takes speed_nm_per_s or frequency_hz (the outer "
                                                  "turn's revolution frequency), not both")
        timing = "speed_nm_per_s" if speed is not None else "frequency_hz" if freq is not None else "duration_s"
        if speed is None and freq is not None:
            speed = 2 * math.pi * radius * freq
        if speed is None:
            speed = 2 * math.pi * radius * 50.0 if given is None else _solve_clv_speed(given, fmax, radius, b,
                                                                                        theta_end)
            timing = "speed_nm_per_s" if given is None else "duration_s"
        _positive(timing, speed)
        if fmax is None:
            fmax = CLV_CAP_RATIO * speed / (2 * math.pi * radius)
        _positive("max_frequency_hz", fmax)
        duration = _finite_duration(_clv_duration(speed, fmax, b, theta_end), "the clv spiral's arc length/speed")
        if timing != "duration_s":
            _agree(duration, given, "the clv spiral's time at speed_nm_per_s")
        elif given is not None and not abs(duration - given) <= 1e-6 * given:
            raise TrajectoryError("duration_s", f"{given:.9g} s cannot be reached (got {duration:.9g} s)")
        extra = {"speed_nm_per_s": speed, "max_frequency_hz": fmax}
    trajs = {}
    for comp, (name, c) in enumerate(zip(names, (cx, cy), strict=True)):
        trajs[name] = SpiralAxis(duration_s=duration, component=comp, center_nm=c, radius_nm=radius, turns=turns,
                                 mode=mode, inward=inward, timing_field=timing, **extra)
    params = {"kind": "spiral", "axes": names, "center_nm": [cx, cy], "radius_nm": radius, "turns": turns,
              "mode": mode, **extra, "inward": inward, "duration_s": duration}
    return StagePath("spiral", {a: trajs[a] for a in axes if a in trajs}, duration, params)


_LISSAJOUS = ("axes", "center_nm", "amplitude_nm", "frequency_hz", "phase_rad", "ramp_s", "duration_s")


def _figure_period_s(fx: float, fy: float) -> float | None:
    """The Lissajous figure's period p/fx = q/fy when fx/fy = p/q with p, q ≤ 100; else None."""
    ratio = fx / fy
    if not (math.isfinite(ratio) and ratio > 0):
        return None
    frac = Fraction(ratio).limit_denominator(LISSAJOUS_MAX_RATIO_TERM)
    p, q = frac.numerator, frac.denominator
    if p == 0 or p > LISSAJOUS_MAX_RATIO_TERM or abs(p / q - ratio) > 1e-9 * ratio:
        return None
    period = p / fx
    return period if math.isfinite(period) and period > 0 else None


def _lissajous(spec: Mapping, axes: Sequence[str]) -> StagePath:
    _check_fields("lissajous", spec, _LISSAJOUS)
    names = _axis_list("axes", spec["axes"], axes, 2) if "axes" in spec else _default_pair_axes("lissajous", axes)
    cx, cy = _pair("center_nm", spec.get("center_nm", (0.0, 0.0)))
    ax, ay = _pair("amplitude_nm", spec.get("amplitude_nm", (100.0, 100.0)))
    for i, a in enumerate((ax, ay)):
        if a < 0:
            raise TrajectoryError(f"amplitude_nm[{i}]", f"must be ≥ 0, got {a!r}")
    fx, fy = _pair("frequency_hz", spec.get("frequency_hz", (50.0, 40.0)), "[fx, fy]")
    for i, f in enumerate((fx, fy)):
        if f <= 0:
            raise TrajectoryError(f"frequency_hz[{i}]", f"must be > 0, got {f!r}")
    phase = _real("phase_rad", spec.get("phase_rad", math.pi / 2))
    ramp = _nonneg("ramp_s", spec.get("ramp_s", 0.0))
    if "duration_s" in spec:
        duration = _positive("duration_s", spec["duration_s"])
    else:
        period = _figure_period_s(fx, fy)
        duration = _finite_duration(ramp + (LISSAJOUS_DEFAULT_S if period is None else period),
                                    "ramp_s + the figure's period")
    trajs = {names[0]: LissajousAxis(duration_s=duration, center_nm=cx, amplitude_nm=ax, frequency_hz=fx,
                                     phase_rad=phase, ramp_s=ramp),
             names[1]: LissajousAxis(duration_s=duration, center_nm=cy, amplitude_nm=ay, frequency_hz=fy,
                                     phase_rad=0.0, ramp_s=ramp)}
    params = {"kind": "lissajous", "axes": names, "center_nm": [cx, cy], "amplitude_nm": [ax, ay],
              "frequency_hz": [fx, fy], "phase_rad": phase, "ramp_s": ramp, "duration_s": duration}
    return StagePath("lissajous", {a: trajs[a] for a in axes if a in trajs}, duration, params)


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
            raise TrajectoryError(field_name, f"{msg}{_message(exc)}") from None
    return out


def _table(spec: Mapping, axes: Sequence[str]) -> StagePath:
    _check_fields("table", spec, _TABLE)
    names = _axis_list("axes", spec["axes"], axes, None) if "axes" in spec else list(axes)
    interpolation = _choice("interpolation", spec.get("interpolation", "linear"), ("linear", "previous"))
    duration = _positive("duration_s", spec["duration_s"]) if "duration_s" in spec else None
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
            raise TrajectoryError(f"points[{i}]", f"a row {row_form} of {width} numbers, got {_brief(row)}")
        for j, v in enumerate(row):
            data[i, j] = _real(f"points[{i}].{cols[j]}", v)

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
    _check_fields("per-axis", spec, ("axes",))
    if "axes" not in spec:
        raise TrajectoryError("axes", "a per-axis path needs axes: {axis: <trajectory spec>, ...}")
    table = spec["axes"]
    if not isinstance(table, Mapping) or not table:
        raise TrajectoryError("axes", f"a mapping axis → trajectory spec is needed ({', '.join(axes)}), "
                                      f"got {_brief(table)}")
    trajs = {}
    for name, sub in table.items():
        if not isinstance(name, str) or name not in axes:
            shown = name if isinstance(name, str) and len(name) <= 40 else _brief(name)
            raise TrajectoryError(f"axes.{shown}", f"unknown axis {_brief(name)}; the stage's axes: {', '.join(axes)}")
        try:
            trajs[name] = from_spec(sub)
        except TrajectoryError as exc:
            raise TrajectoryError(f"axes.{name}.{exc.field}", f"axis {name}: {_message(exc)}") from None
    params = {"kind": "axes", "axes": {a: trajs[a].spec() for a in axes if a in trajs}}
    return StagePath("axes", {a: trajs[a] for a in axes if a in trajs}, max(t.duration_s for t in trajs.values()),
                     params)


def _one_axis(spec: Mapping, axes: Sequence[str]) -> StagePath:
    sub = dict(spec)
    if "axis" in sub:
        name = _axis("axis", sub.pop("axis"), axes)
    elif len(axes) == 1:
        name = axes[0]
    else:
        raise TrajectoryError("kind", f"a {spec['kind']} trajectory drives one axis: a stage of {len(axes)} axes "
                                      f"({', '.join(axes)}) needs a path per axis ({{'axes': {{...}}}}), a stage kind "
                                      f"({', '.join(STAGE_KINDS)}) or 'axis' naming the one to drive")
    traj = from_spec(sub)
    return StagePath(traj.kind, {name: traj}, traj.duration_s, {**traj.spec(), "axis": name})


_BUILDERS = {"raster": _raster, "spiral": _spiral, "lissajous": _lissajous}


def _check_stage_axes(axes: Sequence[str]) -> list[str]:
    if isinstance(axes, str) or not isinstance(axes, Sequence) or not axes:
        raise TrajectoryError("stage", f"the stage's axes must be a non-empty list of names, got {_brief(axes)}")
    out = list(axes)
    if not all(isinstance(a, str) and a for a in out) or len(set(out)) != len(out):
        raise TrajectoryError("stage", f"the stage's axes must be distinct non-empty names, got {_brief(out)}")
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
    raise TrajectoryError("kind", f"unknown kind {_brief(kind)}; known: {', '.join(known)}")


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
            raise TrajectoryError(exc.field, _message(exc), source) from None
        raise
    except RecursionError:
        raise TrajectoryError("spec", "nested too deeply", source) from None
    except (ArithmeticError, ValueError) as exc:  # a safety net: overflow in derived quantities
        raise TrajectoryError("spec", f"values out of range ({type(exc).__name__})", source) from None


# -- validation -------------------------------------------------------------------------------

def validate_stage(path: StagePath, limits: Mapping[str, TrajectoryLimits]) -> dict[str, np.ndarray]:
    """Validate each axis's trajectory against that axis's limits (``trajectory.validate``) and
    return {axis: reference [nm]}, all of one length: a shorter reference holds its last sample.

    Errors: TrajectoryError with field ``<axis>.<field>`` and a message starting ``axis <axis>: ``;
    an axis without limits, or limits of different loop periods, are refused too."""
    refs: dict[str, np.ndarray] = {}
    dts = {}
    for axis in path.axes:
        if axis not in limits:
            raise TrajectoryError(axis, f"axis {axis}: no limits for this axis (limits for: "
                                        f"{', '.join(limits) or 'none'})")
        dts[axis] = limits[axis].dt_s
    if len(set(dts.values())) > 1:
        raise TrajectoryError("dt_s", "the axes' limits have different loop periods "
                                      f"({', '.join(f'{a}: {d:g} s' for a, d in dts.items())}); one time base needed")
    for axis, traj in path.axes.items():
        try:
            refs[axis] = validate(traj, limits[axis])
        except TrajectoryError as exc:
            raise TrajectoryError(f"{axis}.{exc.field}", f"axis {axis}: {_message(exc)}") from None
    n = max((r.size for r in refs.values()), default=0)
    return {a: r if r.size == n else np.concatenate([r, np.full(n - r.size, r[-1])]) for a, r in refs.items()}


# -- named defaults and files -----------------------------------------------------------------

def named_stage(name: str, axes: Sequence[str]) -> StagePath:
    """piezoctl's defaults: ``raster`` (200 × 200 nm, 10 lines at 100 Hz, 0.1 s), ``spiral`` (CAV,
    100 nm, 10 turns at 50 Hz, 0.2 s), ``lissajous`` (±100 nm, 50 × 40 Hz, 0.1 s)."""
    if not isinstance(name, str) or name not in NAMED:
        raise TrajectoryError("name", f"unknown stage path {_brief(name)}; named: {', '.join(NAMED)}")
    return stage_from_spec({"kind": name}, axes)


def load_stage_path(path: str | Path, axes: Sequence[str]) -> StagePath:
    """A stage path from a spec file (.yaml/.yml/.json) or a CSV table: header ``t_s,<axis>_nm,...``
    (``t_s,position_nm`` on a one-axis stage), one row per point; errors name the file and line."""
    src, text, spec = tj.read_spec_file(path)
    if text is not None:
        try:
            return _load_csv(text, _check_stage_axes(axes), src)
        except TrajectoryError as exc:
            if exc.source is None:
                raise TrajectoryError(exc.field, _message(exc), src) from None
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
            raise TrajectoryError("header", f"column {_brief(col)} names no axis of the stage; columns are "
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
                raise TrajectoryError(f"line {line}", f"{cols[j]}: a number expected, got {_brief(c)}") from None
            if not math.isfinite(data[i, j]):
                raise TrajectoryError(f"line {line}", f"{cols[j]}: must be finite, got {c.strip()!r}")

    def where(i, col):
        if i is None or i >= len(body):
            return "rows", ""
        return f"line {body[i][0]}", f"{col}: "

    trajs = _tables(data[:, 0], {n: data[:, j + 1] for j, n in enumerate(names)}, "linear", None, where)
    return _table_path(trajs, names, "linear", axes)
