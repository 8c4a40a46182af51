"""Tracking figures of a run, as the seed's Figures 10–11 would be read.

The error of tick k is e_k = y_k − y_m(τ_k): the reading against the reference at the time the
reading was taken (τ_k = t_k − sensor latency), so a sensor's latency is not counted as error.

* rms / max error: over the steady window, which starts after the first period of a periodic
  trajectory (after the first 10 % of the run otherwise); the initial transient is reported
  apart (``transient_max_error_nm``). Edges of a step reference count: they are part of tracking.
* steady-state error: RMS over the last period (last 10 % otherwise), leaving out the first
  millisecond after each jump of the reference.
* settling time: for the start and for every jump of the reference, the time until the moving
  RMS of e (1 ms window, restarted at the jump) stays within ``band_nm`` (1 nm, the MSN-400's
  accuracy) up to the next jump; the largest of these. None if one never settles — and, for a
  periodic reference without jumps, if it settles only in the last period (it has not shown it
  can track a whole period).
* overshoot: on every plateau of y_m after a step, the largest excursion of the reading (a
  centered 1 ms moving average, so that 1/3 nm of sensor noise does not read as overshoot) past
  the new level in the direction of the step, in % of the step.
* peak voltage: the largest |voltage| written.

``tracking_metrics`` judges a recorded run (piezocal). The run figures of the run index and of
``piezoctl run --follow`` are simpler and come from ``RunFigures``: RMS and max |error| from
``SETTLE_S`` after the first tick on, the peak |voltage| over every tick; a stage's top-level RMS
is over every axis's samples together (``combined``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from piezod.control.record import RunRecord

BAND_NM = 1.0
WINDOW_S = 1e-3
SETTLE_S = 0.02  # run figures leave out the first 20 ms (the initial transient)


class RunFigures:
    """One axis's run figures, added to batch by batch: the errors from SETTLE_S after t0 (the
    run's first tick [s]) on, finite ones only, and the voltage over every tick."""

    def __init__(self, t0: float) -> None:
        self.t0 = t0
        self.sq = 0.0
        self.n_err = 0
        self.max_err = 0.0
        self.peak_v: float | None = None

    def add(self, t_s: np.ndarray, error_nm: np.ndarray, voltage_v: np.ndarray) -> None:
        e = error_nm[(t_s - self.t0 >= SETTLE_S) & np.isfinite(error_nm)]
        if e.size:
            self.sq += float(np.sum(e * e))
            self.n_err += e.size
            self.max_err = max(self.max_err, float(np.max(np.abs(e))))
        if voltage_v.size:
            peak = float(np.max(np.abs(voltage_v)))
            self.peak_v = peak if self.peak_v is None else max(self.peak_v, peak)

    def doc(self) -> dict[str, Any]:
        return {"rms_error_nm": math.sqrt(self.sq / self.n_err) if self.n_err else None,
                "max_error_nm": self.max_err if self.n_err else None, "peak_voltage_v": self.peak_v}


def combined(figures: Iterable[RunFigures]) -> dict[str, Any]:
    """A run's figures over its axes (one for a single axis): rms_error_nm over every axis's samples
    together (√(Σ e² / N) across axes), max_error_nm and peak_voltage_v the largest of any axis."""
    figs = list(figures)
    sq, n = sum(f.sq for f in figs), sum(f.n_err for f in figs)
    peaks = [f.peak_v for f in figs if f.peak_v is not None]
    return {"rms_error_nm": math.sqrt(sq / n) if n else None,
            "max_error_nm": max(f.max_err for f in figs) if n else None,
            "peak_voltage_v": max(peaks) if peaks else None, "metrics_from_s": SETTLE_S}


def _trailing_rms(e: np.ndarray, n: int) -> np.ndarray:
    sq = np.where(np.isfinite(e), e, 0.0) ** 2
    c = np.concatenate([[0.0], np.cumsum(sq)])
    i = np.arange(e.size)
    start = np.maximum(i - n + 1, 0)
    return np.sqrt((c[i + 1] - c[start]) / (i + 1 - start))


def _settling(t, e, segment_starts, n, band) -> float | None:
    worst = 0.0
    bounds = list(segment_starts) + [t.size]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if b <= a:
            continue
        mr = _trailing_rms(e[a:b], n)
        out = np.flatnonzero(mr > band)
        if out.size == 0:
            continue
        if out[-1] == b - a - 1:
            return None
        worst = max(worst, float(t[a + out[-1] + 1] - t[a]))
    return worst


def _overshoot(y: np.ndarray, ym: np.ndarray, y0: float, n: int) -> tuple[float, float]:
    kernel = np.ones(n) / n
    filled = np.where(np.isfinite(y), y, np.interp(np.arange(y.size), np.flatnonzero(np.isfinite(y)),
                                                     y[np.isfinite(y)]) if np.any(np.isfinite(y)) else 0.0)
    smooth = np.convolve(filled, kernel, mode="same")
    change = np.flatnonzero(np.diff(ym) != 0) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [ym.size]])
    worst_pct, worst_nm = 0.0, 0.0
    prev_level = y0
    for a, b in zip(starts, ends, strict=True):
        if b - a < 2 * n:  # a ramp sample, or a plateau too short to judge
            continue
        level = ym[a]
        step = level - prev_level
        prev_level = level
        if abs(step) < 1e-9:
            continue
        inner = smooth[a + n // 2:b - n // 2]
        past = float(np.max(np.sign(step) * (inner - level)))
        if past > worst_nm:
            worst_nm, worst_pct = past, float(100.0 * past / abs(step))
    return worst_pct, worst_nm


def tracking_metrics(run: RunRecord, band_nm: float = BAND_NM) -> dict:
    traj = run.trajectory
    t = run["t_s"]
    y = run["position_nm"]
    e = y - traj.position_nm(run["measured_at_s"])
    period = traj.period_s
    duration = t[-1] + run.dt_s
    if period is not None and period < duration:  # periodic: judged from its second period, steady in its last
        periodic, t_eval, last_from = True, period, duration - period
    else:
        periodic, t_eval, last_from = False, 0.1 * duration, 0.9 * duration
    window = t >= t_eval
    last = t >= last_from
    jumps = traj.jumps_s()
    jumps = jumps[(jumps > 0) & (jumps < duration)]
    near_jump = np.zeros(t.size, dtype=bool)
    for tj in jumps:
        near_jump |= (t >= tj) & (t < tj + WINDOW_S)
    finite = np.isfinite(e)
    n = max(5, int(round(WINDOW_S / run.dt_s)))
    seg = np.unique(np.concatenate([[0], np.searchsorted(t, jumps)]))
    settling = _settling(t, e, seg, n, band_nm)
    if settling is not None and periodic and jumps.size == 0 and settling > last_from:
        settling = None
    pct, nm = _overshoot(y, run["setpoint_nm"], float(y[0]) if math.isfinite(y[0]) else 0.0, n)
    w = window & finite
    ss = last & finite & ~near_jump
    ref_amp = float(np.max(np.abs(run["setpoint_nm"])))
    max_err = float(np.max(np.abs(e[w])))
    return {
        "rms_error_nm": float(np.sqrt(np.mean(e[w] ** 2))),
        "max_error_nm": max_err,
        "max_error_pct_of_amplitude": 100.0 * max_err / ref_amp if ref_amp > 0 else None,
        "steady_state_error_nm": float(np.sqrt(np.mean(e[ss] ** 2))) if np.any(ss) else None,
        "transient_max_error_nm": float(np.nanmax(np.abs(e))),
        "settling_time_s": settling,
        "overshoot_pct": pct,
        "overshoot_nm": nm,
        "peak_voltage_v": float(np.max(np.abs(run["voltage_v"]))),
        "eval_from_s": float(t_eval),
        "ticks": int(t.size),
        "missing_readings": int(np.sum(~finite)),
    }
