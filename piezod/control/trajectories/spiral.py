"""The Archimedean spiral, at constant angular (CAV) or linear (CLV) velocity; ``spiral(spec, axes)``
builds its ``StagePath``.

* spiral (Archimedean, r = b·θ, b = radius_nm/(2π·turns), θ ∈ [0, 2π·turns]): x = cx + r cos θ,
  y = cy + r sin θ. CAV: θ = 2π·frequency_hz·t. CLV: the arc length
  s(θ) = (b/2)(θ√(1 + θ²) + asinh θ) grows as speed·t, so ω = speed/(b√(1 + θ²)); near the
  centre ω is capped at 2π·max_frequency_hz (θ = 2π·max_frequency_hz·t until ω falls below it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, ClassVar

import numpy as np

from piezod.control.trajectories.base import Chunked, StagePath, TrajectoryError, clip_t
from piezod.control.trajectories.checks import (
    agree,
    axis_list,
    boolean,
    check_fields,
    choice,
    default_pair_axes,
    finite_duration,
    pair,
    positive,
)

MAX_TURNS = 1e6
CLV_CAP_RATIO = 10.0  # CLV default max_frequency_hz: 10 × the outer turn's revolution frequency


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
class SpiralAxis(Chunked):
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
        t, inside = clip_t(t, self.duration_s)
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


def spiral(spec: Mapping, axes: Sequence[str]) -> StagePath:
    check_fields("spiral", spec, _SPIRAL)
    names = axis_list("axes", spec["axes"], axes, 2) if "axes" in spec else default_pair_axes("spiral", axes)
    cx, cy = pair("center_nm", spec.get("center_nm", (0.0, 0.0)))
    radius = positive("radius_nm", spec.get("radius_nm", 100.0))
    turns = positive("turns", spec.get("turns", 10.0))
    if turns > MAX_TURNS:
        raise TrajectoryError("turns", f"{turns:g} exceeds the limit of {MAX_TURNS:g}")
    mode = choice("mode", spec.get("mode", "cav"), ("cav", "clv"))
    inward = boolean("inward", spec.get("inward", False))
    given = positive("duration_s", spec["duration_s"]) if "duration_s" in spec else None
    freq = positive("frequency_hz", spec["frequency_hz"]) if "frequency_hz" in spec else None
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
        positive("frequency_hz", freq)
        duration = agree(finite_duration(turns / freq, "turns/frequency_hz"), given if timing != "duration_s"
                          else None, "turns/frequency_hz")
        extra = {"frequency_hz": freq}
    else:
        speed = positive("speed_nm_per_s", spec["speed_nm_per_s"]) if "speed_nm_per_s" in spec else None
        fmax = positive("max_frequency_hz", spec["max_frequency_hz"]) if "max_frequency_hz" in spec else None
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
        positive(timing, speed)
        if fmax is None:
            fmax = CLV_CAP_RATIO * speed / (2 * math.pi * radius)
        positive("max_frequency_hz", fmax)
        duration = finite_duration(_clv_duration(speed, fmax, b, theta_end), "the clv spiral's arc length/speed")
        if timing != "duration_s":
            agree(duration, given, "the clv spiral's time at speed_nm_per_s")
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
