"""The Lissajous figure; ``lissajous(spec, axes)`` builds its ``StagePath``.

* lissajous: x = cx + ax·sin(2π fx t + phase_rad), y = cy + ay·sin(2π fy t), each times the
  envelope (1 − cos(π t/ramp_s))/2 for t < ramp_s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import ClassVar

import numpy as np

from piezod.control.trajectories.base import Chunked, StagePath, TrajectoryError
from piezod.control.trajectories.checks import (
    axis_list,
    check_fields,
    default_pair_axes,
    finite_duration,
    nonneg,
    number,
    pair,
    positive,
)

LISSAJOUS_MAX_RATIO_TERM = 100  # fx/fy = p/q with p, q ≤ 100: one full figure; else the default
LISSAJOUS_DEFAULT_S = 0.1


@dataclass(frozen=True)
class LissajousAxis(Chunked):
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


def lissajous(spec: Mapping, axes: Sequence[str]) -> StagePath:
    check_fields("lissajous", spec, _LISSAJOUS)
    names = axis_list("axes", spec["axes"], axes, 2) if "axes" in spec else default_pair_axes("lissajous", axes)
    cx, cy = pair("center_nm", spec.get("center_nm", (0.0, 0.0)))
    ax, ay = pair("amplitude_nm", spec.get("amplitude_nm", (100.0, 100.0)))
    for i, a in enumerate((ax, ay)):
        if a < 0:
            raise TrajectoryError(f"amplitude_nm[{i}]", f"must be ≥ 0, got {a!r}")
    fx, fy = pair("frequency_hz", spec.get("frequency_hz", (50.0, 40.0)), "[fx, fy]")
    for i, f in enumerate((fx, fy)):
        if f <= 0:
            raise TrajectoryError(f"frequency_hz[{i}]", f"must be > 0, got {f!r}")
    phase = number("phase_rad", spec.get("phase_rad", math.pi / 2))
    ramp = nonneg("ramp_s", spec.get("ramp_s", 0.0))
    if "duration_s" in spec:
        duration = positive("duration_s", spec["duration_s"])
    else:
        period = _figure_period_s(fx, fy)
        duration = finite_duration(ramp + (LISSAJOUS_DEFAULT_S if period is None else period),
                                    "ramp_s + the figure's period")
    trajs = {names[0]: LissajousAxis(duration_s=duration, center_nm=cx, amplitude_nm=ax, frequency_hz=fx,
                                     phase_rad=phase, ramp_s=ramp),
             names[1]: LissajousAxis(duration_s=duration, center_nm=cy, amplitude_nm=ay, frequency_hz=fy,
                                     phase_rad=0.0, ramp_s=ramp)}
    params = {"kind": "lissajous", "axes": names, "center_nm": [cx, cy], "amplitude_nm": [ax, ay],
              "frequency_hz": [fx, fy], "phase_rad": phase, "ramp_s": ramp, "duration_s": duration}
    return StagePath("lissajous", {a: trajs[a] for a in axes if a in trajs}, duration, params)
