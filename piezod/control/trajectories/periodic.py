"""The periodic 1-D kinds: the seed's Trajectory 1 (``square``, 0–10 nm, Fig. 10) and Trajectory 2
(``trapezoid``, ±100 nm, Fig. 11), ``sine`` and ``triangle``. The seed gives no periods: piezod's
defaults are a 20 ms period for both paper trajectories (50 Hz), 5 ms per trapezoid segment.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from piezod.control.trajectories.base import Trajectory, phase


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
        return np.where(phase(t, self.period_s_) < self.duty * self.period_s_, self.high_nm, self.low_nm)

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
        return np.interp(phase(t, self.period_s), tk, yk)

    def rate_nm_per_s(self, t):
        ph = phase(t, self.period_s)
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
        return np.interp(phase(t, self.period_s_), [0.0, half, self.period_s_],
                         [self.low_nm, self.high_nm, self.low_nm])

    def rate_nm_per_s(self, t):
        slope = 2 * (self.high_nm - self.low_nm) / self.period_s_
        return np.where(phase(t, self.period_s_) < self.period_s_ / 2, slope, -slope)

    def spec(self) -> dict:
        return {"kind": self.kind, "low_nm": self.low_nm, "high_nm": self.high_nm, "period_s": self.period_s_,
                "duration_s": self.duration_s}

    def fundamental(self):  # its half periods last a tick or more when this is below Nyquist
        return "period_s", 1.0 / self.period_s_, f"period_s = {self.period_s_:.6g} s ({1.0 / self.period_s_:.6g} Hz)"
