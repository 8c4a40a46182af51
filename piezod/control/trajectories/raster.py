"""The raster: a fast axis sweeping a range line by line while the slow axis steps between lines;
``raster(spec, axes)`` builds its ``StagePath``.

T_L = 1/line_rate_hz is the line period, τ = turnaround the turnaround fraction, T_t = τ·T_L.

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
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

import numpy as np

from piezod.control.trajectories.base import Chunked, StagePath, TrajectoryError, clip_t
from piezod.control.trajectories.checks import (
    agree,
    axis,
    boolean,
    check_fields,
    default_pair_axes,
    finite_duration,
    integer,
    positive,
    span,
)

MAX_LINES = 100_000


@dataclass(frozen=True)
class _Raster(Chunked):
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
        t, _ = clip_t(t, self.duration_s)
        return self._bidirectional(t, False) if self.bidirectional else self._unidirectional(t, False)

    def _rate(self, t):
        t, inside = clip_t(t, self.duration_s)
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
        t, _ = clip_t(t, self.duration_s)
        level, _ = self._step(t)
        return self.low_nm + self.pitch_nm * level

    def _rate(self, t):
        t, inside = clip_t(t, self.duration_s)
        _, w = self._step(t)
        tt = self.turnaround_s
        r = np.where(w >= 0, self.pitch_nm * np.pi / (2 * tt) * np.sin(np.pi * np.maximum(w, 0) / tt), 0.0)
        return np.where(inside, r, 0.0)


_RASTER = ("fast_axis", "slow_axis", "fast_range_nm", "slow_range_nm", "lines", "line_rate_hz", "bidirectional",
           "turnaround", "duration_s")


def raster(spec: Mapping, axes: Sequence[str]) -> StagePath:
    check_fields("raster", spec, _RASTER)
    if "fast_axis" not in spec or "slow_axis" not in spec:
        default_pair_axes("raster", axes)
    fast = axis("fast_axis", spec["fast_axis"], axes) if "fast_axis" in spec else None
    slow = axis("slow_axis", spec["slow_axis"], axes) if "slow_axis" in spec else None
    # a default is the stage's first axis the other one does not take
    fast = fast if fast is not None else next(a for a in axes if a != slow)
    slow = slow if slow is not None else next(a for a in axes if a != fast)
    if fast == slow:
        raise TrajectoryError("slow_axis", f"must differ from fast_axis, both {fast!r}")
    f_lo, f_hi = span("fast_range_nm", spec.get("fast_range_nm", (-100.0, 100.0)))
    s_lo, s_hi = span("slow_range_nm", spec.get("slow_range_nm", (-100.0, 100.0)))
    lines = integer("lines", spec.get("lines", 10), 2, MAX_LINES)
    rate = positive("line_rate_hz", spec.get("line_rate_hz", 100.0))
    bidir = boolean("bidirectional", spec.get("bidirectional", True))
    tau = positive("turnaround", spec.get("turnaround", 0.1))
    if tau > 0.5:
        raise TrajectoryError("turnaround", f"a fraction of the line period in (0, 0.5], got {tau!r}")
    given = positive("duration_s", spec["duration_s"]) if "duration_s" in spec else None
    duration = agree(finite_duration(lines / rate, "lines/line_rate_hz"), given, "lines/line_rate_hz")
    fast_t = RasterFast(low_nm=f_lo, high_nm=f_hi, duration_s=duration, line_rate_hz=rate, lines=lines,
                        bidirectional=bidir, turnaround=tau)
    slow_t = RasterSlow(low_nm=s_lo, high_nm=s_hi, duration_s=duration, line_rate_hz=rate, lines=lines,
                        bidirectional=bidir, turnaround=tau)
    for name, t in (("fast_range_nm", fast_t), ("slow_range_nm", slow_t)):
        if not math.isfinite(t.speed_nm_per_s) or (isinstance(t, RasterSlow) and not math.isfinite(t.pitch_nm)):
            raise TrajectoryError(name, "the range and line rate give a speed out of range")
    params = {"kind": "raster", "fast_axis": fast, "slow_axis": slow, "fast_range_nm": [f_lo, f_hi],
              "slow_range_nm": [s_lo, s_hi], "lines": lines, "line_rate_hz": rate, "bidirectional": bidir,
              "turnaround": tau, "duration_s": duration}
    by_axis = {fast: fast_t, slow: slow_t}
    return StagePath("raster", {a: by_axis[a] for a in axes if a in by_axis}, duration, params)
