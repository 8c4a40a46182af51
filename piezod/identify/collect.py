"""Collecting identification data on a rig: the policy behind ``piezocal collect``.

On an opened driver that can ``acquire``:

1. Arm it (``start``).
2. If it can sweep and has an excitation frequency f_e [Hz] (``driver.excitation_hz``; None for
   a driver with no resonant drive, which then skips this step), sweep 121 frequencies over
   0.7 f_e … 1.3 f_e at half the largest |voltage| of the range, and take the base mode's
   frequency f0 [Hz] and quality factor Q (``piezod.identify.modes``): the plate's envelope lag is
   τ = Q/(π f0) [s] (59 µs for the seed's 215 kHz plate at Q 40). It goes into the settings, and
   from there into the identified profile's ``dynamics.lag_s`` (what FL compensates).
3. Acquire the seed's full-range excitation with minor loops (``piezod.identify.data.excitation``)
   at ``rate_hz``, each sample held for 1/rate_hz (at 1 kHz: 1 ms, so the plate's 59 µs
   envelope has settled when it is read).
4. With ``chirp_to_hz`` (``piezocal collect --chirp-to``): then a logarithmic chirp
   (``piezod.identify.data.chirp``) from chirp_to/100 to chirp_to over ``chirp_s`` around the
   middle of the range, ``chirp_amplitude_v`` (default 2.5 % of the span: enough for a mode's
   resonance to stand far above a sensor's noise, small enough to keep the hysteresis path short).
   It shows a stage's mechanical mode to ``piezocal identify --model dynamic``; choose chirp_to
   ≥ 2 f_n and a rate ≥ 10 f_n. It needs chirp_to ≤ 0.45·rate (below Nyquist).

The sensor's latency comes from the driver's capabilities (``sensor_delay_s``). Every setting goes
to the CSV's comment block, so the profile identified from the file can record its provenance.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from piezod.driver import Driver, UnsupportedError
from piezod.errors import PiezodError
from piezod.identify.data import chirp, excitation, write_csv
from piezod.identify.modes import find_modes

SWEEP_SPAN = (0.7, 1.3)  # the lag sweep, as fractions of the excitation frequency
SWEEP_POINTS = 121
MIN_POINTS = 50


class CollectError(PiezodError, ValueError):
    """A collect setting out of its domain; names the setting and the constraint."""


@dataclass(frozen=True)
class Collection:
    """The collected block: t_s [s] from 0, voltage_v [V], displacement_nm [nm], shape (N,); the
    rig settings (range, cycles, rate, date, sensor delay, and from the sweep base_mode_hz, q, lag_s)."""

    t_s: np.ndarray
    voltage_v: np.ndarray
    displacement_nm: np.ndarray
    settings: dict

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def write_csv(self, path: str | Path) -> None:
        """The CSV ``piezocal identify`` reads (``piezod.identify.data``)."""
        write_csv(path, self.t_s, self.voltage_v, self.displacement_nm, self.settings)


def check_settings(driver: Driver, range_v: tuple[float, float] | None, cycles: int,
                   points: int) -> tuple[float, float]:
    """The voltage range to collect over [V] (default: the driver's), after checking the settings
    against the driver's capabilities; raises ``CollectError`` naming what is wrong."""
    caps = driver.capabilities
    lo, hi = range_v if range_v is not None else caps.voltage_range_v
    if lo < caps.voltage_range_v[0] or hi > caps.voltage_range_v[1]:
        raise CollectError(f"range {lo:g}:{hi:g} V is outside the driver's {caps.voltage_range_v} V")
    if cycles < 1:
        raise CollectError(f"cycles = {cycles}: needs cycles >= 1")
    if points < MIN_POINTS:
        raise CollectError(f"points = {points}: needs points >= {MIN_POINTS} per full-range sweep")
    return float(lo), float(hi)


def measure_lag(driver: Driver, amplitude_v: float) -> dict:
    """Sweep around the driver's excitation frequency; {base_mode_hz, q, lag_s} where a base mode
    with a Q was found, else {} (also for a driver without an excitation frequency)."""
    f0 = driver.excitation_hz
    if f0 is None or not math.isfinite(f0) or f0 <= 0:
        return {}
    sw = driver.sweep(np.linspace(SWEEP_SPAN[0] * f0, SWEEP_SPAN[1] * f0, SWEEP_POINTS), amplitude_v)
    modes = find_modes(sw.frequency_hz, sw.magnitude_nm)
    if not modes.modes:
        return {}
    b = modes.base
    if not b.q_estimate:
        return {}
    return {"base_mode_hz": b.frequency_hz, "q": b.q_estimate, "lag_s": b.q_estimate / (math.pi * b.frequency_hz)}


CHIRP_AMPLITUDE_OF_SPAN = 0.025
CHIRP_START_OF_STOP = 0.01
CHIRP_MAX_OF_RATE = 0.45


def check_chirp(lo: float, hi: float, rate_hz: float, chirp_to_hz: float | None, chirp_s: float,
                chirp_amplitude_v: float | None) -> dict | None:
    """The chirp's settings (module docstring, step 4), or None without ``chirp_to_hz``;
    ``CollectError`` naming the setting and constraint."""
    if chirp_to_hz is None:
        return None
    if not (math.isfinite(chirp_to_hz) and 0 < chirp_to_hz <= CHIRP_MAX_OF_RATE * rate_hz):
        raise CollectError(f"chirp_to = {chirp_to_hz:g} Hz: needs 0 < chirp_to <= {CHIRP_MAX_OF_RATE:g} x rate "
                           f"= {CHIRP_MAX_OF_RATE * rate_hz:g} Hz (below Nyquist at --rate {rate_hz:g})")
    if not (math.isfinite(chirp_s) and 0 < chirp_s <= 600):
        raise CollectError(f"chirp_s = {chirp_s:g}: needs 0 < chirp_s <= 600 s")
    amp = CHIRP_AMPLITUDE_OF_SPAN * (hi - lo) if chirp_amplitude_v is None else chirp_amplitude_v
    if not (math.isfinite(amp) and 0 < amp <= 0.5 * (hi - lo)):
        raise CollectError(f"chirp_amplitude = {amp:g} V: needs 0 < amplitude <= half the range "
                           f"({0.5 * (hi - lo):g} V)")
    return {"chirp_from_hz": CHIRP_START_OF_STOP * chirp_to_hz, "chirp_to_hz": chirp_to_hz, "chirp_s": chirp_s,
            "chirp_amplitude_v": amp}


def collect(driver: Driver, *, range_v: tuple[float, float] | None = None, cycles: int = 2, points: int = 1000,
            rate_hz: float = 1000.0, sweep: bool = True, provenance: dict | None = None,
            chirp_to_hz: float | None = None, chirp_s: float = 1.0,
            chirp_amplitude_v: float | None = None) -> Collection:
    """Collect identification data on an opened driver (see the module docstring); the caller
    closes the driver. ``provenance`` (e.g. the driver's name and config) leads the settings."""
    if not driver.capabilities.acquire:
        raise UnsupportedError(f"driver {driver.name!r} cannot acquire a block")
    lo, hi = check_settings(driver, range_v, cycles, points)
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise CollectError(f"rate = {rate_hz:g}: needs rate > 0 Hz")
    chirp_cfg = check_chirp(lo, hi, rate_hz, chirp_to_hz, chirp_s, chirp_amplitude_v)
    caps = driver.capabilities
    driver.start()
    settings = {**(provenance or {}), "range_v": [lo, hi], "cycles": cycles, "rate_hz": rate_hz,
                "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "delay_s": caps.sensor_delay_s}
    if caps.sweep and sweep:
        settings.update(measure_lag(driver, 0.5 * max(abs(lo), abs(hi))))
    # the excitation starts at mid-range: its first sample takes the drive there from the sweep's end
    wave = excitation(lo, hi, cycles, points)
    if chirp_cfg is not None:
        settings.update(chirp_cfg)
        wave = np.concatenate([wave, chirp(0.5 * (lo + hi), chirp_cfg["chirp_amplitude_v"], chirp_cfg["chirp_from_hz"],
                                           chirp_cfg["chirp_to_hz"], chirp_s, rate_hz)])
    block = driver.acquire(wave, rate_hz)
    settings["samples"] = int(block.t_s.size)
    return Collection(t_s=block.t_s - block.t_s[0], voltage_v=block.voltage_v, displacement_nm=block.position_nm,
                      settings=settings)
