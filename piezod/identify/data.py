"""Identification data: the CSV ``piezocal collect`` writes and ``piezocal identify`` reads.

Format: ``#`` comment lines (``# key: value`` rig settings), then the header
``time,voltage,displacement`` (s, V, nm), then one row per sample. Checked on load, with errors
that say what is wrong: missing columns, non-finite values, time not strictly increasing, too few
samples, a flat input.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from piezod.errors import PiezodError

HEADER = ("time", "voltage", "displacement")
MIN_SAMPLES = 200


class DataError(PiezodError, ValueError):
    def __init__(self, path: str, message: str) -> None:
        self.path = path
        super().__init__(f"{path}: {message}")


@dataclass(frozen=True)
class Dataset:
    """t_s, voltage_v, displacement_nm: shape (N,); settings from the comment block; sha256 of the file."""

    t_s: np.ndarray
    voltage_v: np.ndarray
    displacement_nm: np.ndarray
    settings: dict
    sha256: str
    path: str


def write_csv(path: str | Path, t_s, voltage_v, displacement_nm, settings: dict) -> None:
    lines = [f"# {k}: {json.dumps(v) if not isinstance(v, str) else v}" for k, v in settings.items()]
    lines.append(",".join(HEADER))
    body = np.column_stack([t_s, voltage_v, displacement_nm])
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")
        np.savetxt(fh, body, delimiter=",", fmt=["%.9f", "%.9g", "%.6f"])


def read_csv(path: str | Path) -> Dataset:
    src = str(path)
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        raise DataError(src, "file not found") from None
    text = raw.decode("utf-8", errors="replace")
    settings: dict = {}
    lines = text.splitlines()
    i = 0
    while i < len(lines) and lines[i].startswith("#"):
        key, _, value = lines[i][1:].partition(":")
        try:
            settings[key.strip()] = json.loads(value.strip())
        except json.JSONDecodeError:
            settings[key.strip()] = value.strip()
        i += 1
    if i >= len(lines):
        raise DataError(src, "no header line 'time,voltage,displacement'")
    header = [c.strip() for c in lines[i].split(",")]
    missing = [c for c in HEADER if c not in header]
    if missing:
        raise DataError(src, f"line {i + 1}: missing column(s) {', '.join(missing)}; the header must be "
                        f"'{','.join(HEADER)}' (s, V, nm), got {lines[i]!r}")
    cols = [header.index(c) for c in HEADER]
    rows = [ln for ln in lines[i + 1:] if ln.strip()]
    data = np.empty((len(rows), 3))
    for r, ln in enumerate(rows):
        parts = ln.split(",")
        try:
            data[r] = [float(parts[c]) for c in cols]
        except (ValueError, IndexError):
            raise DataError(src, f"line {i + 2 + r}: {ln!r} is not {len(HEADER)} numbers") from None
    bad = np.flatnonzero(~np.isfinite(data).all(axis=1))
    if bad.size:
        raise DataError(src, f"line {i + 2 + bad[0]}: a non-finite value (NaN or inf) in {rows[bad[0]]!r}")
    if data.shape[0] < MIN_SAMPLES:
        raise DataError(src, f"{data.shape[0]} samples: too few to identify (at least {MIN_SAMPLES})")
    t, v, y = data.T
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        raise DataError(src, f"line {i + 3 + back[0]}: time does not increase ({t[back[0]]} then {t[back[0] + 1]})")
    if np.ptp(v) < 1e-6:
        raise DataError(src, f"the voltage is flat ({v[0]} V throughout): nothing to identify a hysteresis from")
    if np.ptp(y) <= 0:
        raise DataError(src, "the displacement is constant: the sensor recorded nothing")
    return Dataset(t_s=t, voltage_v=v, displacement_nm=y, settings=settings, sha256=hashlib.sha256(raw).hexdigest(),
                   path=src)


def excitation(v_min: float, v_max: float, cycles: int, points_per_sweep: int) -> np.ndarray:
    """The seed's full-range excitation (§2.4) with minor loops: ``cycles`` full cycles from the
    middle of the range, then loops of 3/4, 1/2 and 1/4 of the range around three offsets, so that
    the identification sees the family of loops and not only the major one. Voltages [V]."""
    mid = 0.5 * (v_min + v_max)
    span = v_max - v_min

    def ramp(a, b):
        n = max(2, int(points_per_sweep * abs(b - a) / span))
        return np.linspace(a, b, n)[1:]

    path = [np.array([mid])]
    pos = mid
    for _ in range(cycles):
        for target in (v_max, v_min):
            path.append(ramp(pos, target))
            pos = target
    for frac, centre in ((0.75, mid), (0.5, mid + 0.25 * span), (0.25, mid - 0.25 * span), (0.5, mid)):
        lo, hi = centre - 0.5 * frac * span, centre + 0.5 * frac * span
        for target in (hi, lo, hi):
            path.append(ramp(pos, target))
            pos = target
    path.append(ramp(pos, mid))
    return np.concatenate(path)


def chirp(centre_v: float, amplitude_v: float, f_start_hz: float, f_stop_hz: float, duration_s: float,
          rate_hz: float) -> np.ndarray:
    r"""A logarithmic sine sweep around centre_v [V], sampled at rate_hz [Hz]:

    .. math::

        x(t) = c + a\,\mathrm{tw}(t)\,
               \sin\Bigl(\frac{2\pi f_0 T}{\ln(f_1/f_0)}\bigl(e^{t \ln(f_1/f_0)/T} - 1\bigr)\Bigr),
        \qquad 0 \le t < T

    whose instantaneous frequency rises from f_0 to f_1 in T = duration_s, equal time per octave, so
    every frequency in between (a mechanical mode among them) is excited. tw is a cosine taper over
    the first and last 5 % so the sweep leaves and returns to c without a step."""
    n = max(2, int(round(duration_s * rate_hz)))
    t = np.arange(n) / rate_hz
    k = math.log(f_stop_hz / f_start_hz)
    phase = 2 * math.pi * f_start_hz * duration_s / k * np.expm1(t * k / duration_s)
    taper = np.ones(n)
    m = max(1, int(0.05 * n))
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(m) / m)
    taper[:m] = ramp
    taper[n - m:] = ramp[::-1]
    return centre_v + amplitude_v * taper * np.sin(phase)


def read_voltage_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A voltage file for ``piezocal predict``: optional ``#`` comment lines, the header
    ``time,voltage`` (s, V; other columns ignored), one row per sample. Returns (t_s, voltage_v),
    shape (N,); ``DataError`` naming the file and line: missing columns, a row that is not numbers,
    a non-finite value, time not strictly increasing, no samples."""
    src = str(path)
    try:
        text = Path(path).read_bytes().decode("utf-8", errors="replace")
    except (FileNotFoundError, IsADirectoryError):
        raise DataError(src, "file not found") from None
    lines = text.splitlines()
    i = 0
    while i < len(lines) and lines[i].startswith("#"):
        i += 1
    if i >= len(lines):
        raise DataError(src, "no header line 'time,voltage'")
    header = [c.strip() for c in lines[i].split(",")]
    missing = [c for c in ("time", "voltage") if c not in header]
    if missing:
        raise DataError(src, f"line {i + 1}: missing column(s) {', '.join(missing)}; the header must name "
                        f"'time,voltage' (s, V), got {lines[i]!r}")
    cols = [header.index("time"), header.index("voltage")]
    rows = [(n, ln) for n, ln in enumerate(lines[i + 1:], start=i + 2) if ln.strip()]
    if not rows:
        raise DataError(src, "no samples after the header")
    data = np.empty((len(rows), 2))
    for r, (n, ln) in enumerate(rows):
        parts = ln.split(",")
        try:
            data[r] = [float(parts[c]) for c in cols]
        except (ValueError, IndexError):
            raise DataError(src, f"line {n}: {ln!r} is not numbers in the time and voltage columns") from None
        if not np.isfinite(data[r]).all():
            raise DataError(src, f"line {n}: a non-finite value (NaN or inf) in {ln!r}")
    t, v = data.T
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        raise DataError(src, f"line {rows[back[0] + 1][0]}: time does not increase ({t[back[0]]} then "
                        f"{t[back[0] + 1]})")
    return t, v
