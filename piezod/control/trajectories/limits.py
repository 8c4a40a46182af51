"""The one validator of references, for a single axis and for every axis of a stage: what a
trajectory must respect (``TrajectoryLimits``), where the loop samples it (``loop_times_s``,
``reference_nm``), and the checks — ``validate`` for one axis, ``validate_stage`` for each axis of a
stage path against that axis's limits.

``validate`` checks a trajectory against the device and loop before it reaches the loop — bounded
duration and size; fundamental below the loop's Nyquist frequency and within the plate's band
1/(2π·lag_s), every piece at least one tick long (``check_content``); then, on the very samples
the loop takes (``reference_nm``: each tick's reference instant, the sensor latency's offset
included), finite, inside the reachable range and position limits, no faster than the slew limit
allows — and returns those samples. Errors name the field and the limit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from piezod.control.trajectories.base import MAX_DURATION_S, MAX_SAMPLES, StagePath, Trajectory, TrajectoryError
from piezod.control.trajectories.checks import message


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


def validate_stage(path: StagePath, limits: Mapping[str, TrajectoryLimits]) -> dict[str, np.ndarray]:
    """Validate each axis's trajectory against that axis's limits (``validate``) and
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
            raise TrajectoryError(f"{axis}.{exc.field}", f"axis {axis}: {message(exc)}") from None
    n = max((r.size for r in refs.values()), default=0)
    return {a: r if r.size == n else np.concatenate([r, np.full(n - r.size, r[-1])]) for a, r in refs.items()}
