"""Plate modes from a frequency sweep (the seed's Fig. 4: the base mode maximizes displacement).

Peaks are local maxima of the magnitude with a prominence of at least 5 % of the largest one
(scipy.signal.find_peaks); each peak's frequency is refined by a parabola through the three
samples around it, and its quality factor estimated from the half-power (−3 dB) bandwidth,
interpolated linearly between samples: Q ≈ f0 / (f_hi − f_lo). The base mode is the peak with
the largest displacement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import find_peaks

MIN_PROMINENCE = 0.05


@dataclass(frozen=True)
class Mode:
    frequency_hz: float
    magnitude_nm: float
    q_estimate: float | None


@dataclass(frozen=True)
class SweepAnalysis:
    """modes: by descending magnitude; base is modes[0]."""

    modes: list[Mode]

    @property
    def base(self) -> Mode:
        return self.modes[0]


def _refine(f: np.ndarray, m: np.ndarray, i: int) -> tuple[float, float]:
    if i == 0 or i == f.size - 1:
        return float(f[i]), float(m[i])
    y0, y1, y2 = m[i - 1], m[i], m[i + 1]
    denom = y0 - 2 * y1 + y2
    if denom >= 0:
        return float(f[i]), float(y1)
    delta = 0.5 * (y0 - y2) / denom  # in samples, within (−½, ½) for a true local maximum
    step = 0.5 * (f[i + 1] - f[i - 1])
    return float(f[i] + delta * step), float(y1 - 0.25 * (y0 - y2) * delta)


def _half_power_q(f: np.ndarray, m: np.ndarray, i: int, f0: float, peak: float) -> float | None:
    level = peak / np.sqrt(2.0)
    lo = i
    while lo > 0 and m[lo] > level:
        lo -= 1
    hi = i
    while hi < f.size - 1 and m[hi] > level:
        hi += 1
    if m[lo] > level or m[hi] > level:
        return None
    f_lo = np.interp(level, [m[lo], m[lo + 1]], [f[lo], f[lo + 1]])
    f_hi = np.interp(level, [m[hi], m[hi - 1]], [f[hi], f[hi - 1]])
    width = f_hi - f_lo
    return float(f0 / width) if width > 0 else None


def find_modes(frequency_hz, magnitude_nm) -> SweepAnalysis:
    """Find the modes in a sweep. frequency_hz, magnitude_nm: shape (F,), frequency ascending."""
    f = np.asarray(frequency_hz, dtype=np.float64)
    m = np.asarray(magnitude_nm, dtype=np.float64)
    if f.ndim != 1 or f.shape != m.shape or f.size < 3:
        raise ValueError("a sweep needs at least 3 (frequency, magnitude) points of equal length")
    if np.any(np.diff(f) <= 0):
        raise ValueError("sweep frequencies must be strictly ascending")
    padded = np.concatenate([[0.0], m, [0.0]])  # a peak at either end still counts
    idx, _ = find_peaks(padded, prominence=MIN_PROMINENCE * float(np.max(m)))
    modes = []
    for i in idx - 1:
        f0, peak = _refine(f, m, int(i))
        q = _half_power_q(f, m, int(i), f0, peak)
        modes.append(Mode(frequency_hz=f0, magnitude_nm=peak, q_estimate=q))
    modes.sort(key=lambda md: md.magnitude_nm, reverse=True)
    return SweepAnalysis(modes=modes)
