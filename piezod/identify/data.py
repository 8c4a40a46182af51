"""Identification data: the CSV ``piezocal collect`` writes and ``piezocal identify`` reads.

Format: ``#`` comment lines (``# key: value`` rig settings), then the header
``time,voltage,displacement`` (s, V, nm), then one row per sample. Bounded before it is read
(``piezod.inputs.DATA_CSV``: a regular file of at most 64 MiB, 1 000 000 samples, lines of at
most 8 KiB; docs/safety.md#bounded-inputs) and read as a stream. Checked on load, with errors
that say what is wrong: missing columns, non-finite values or values beyond their physical bound
(|V| <= 10 kV, |y| <= 1e9 nm, |t| <= 1e9 s), time not strictly increasing or closer than 0.1 ns,
too few samples, a flat input.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from piezod import inputs
from piezod.errors import PiezodError

HEADER = ("time", "voltage", "displacement")
MIN_SAMPLES = 200
MIN_DISPLACEMENT_SPAN_NM = 1e-6  # 1 fm: a smaller span is no reading, and it would scale the fit by 1e6 and more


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


_CHUNK_BYTES = 4 * 1024 * 1024  # parsed at a time: the memory a file needs is its numbers, not its text
_UNITS = {"time": "s", "voltage": "V", "displacement": "nm"}
_BOUNDS = {"time": inputs.MAX_TIME_S, "voltage": inputs.MAX_VOLTAGE_V, "displacement": inputs.MAX_DISPLACEMENT_NM}


def _setting(value: str):
    """A ``# key: value`` comment's value: JSON if it is (a finite number), else the text."""
    try:
        v = json.loads(value)
    except (ValueError, RecursionError):  # not JSON; nested thousands deep; an integer of 5000 digits
        return value
    return value if isinstance(v, float) and not math.isfinite(v) else v


def _parse_rows(lines: list[str], line_no: np.ndarray, cols: list[int], src: str, what: str) -> np.ndarray:
    """The numbers of the columns ``cols`` of each line (numbered ``line_no``), shape
    (len(lines), len(cols)): numpy's parser first, the rows one by one for the message when it
    refuses."""
    try:
        out = np.loadtxt(lines, delimiter=",", usecols=cols, dtype=np.float64, ndmin=2, comments=None)
        if out.shape == (len(lines), len(cols)):
            return out
    except ValueError:
        pass
    out = np.empty((len(lines), len(cols)))
    for r, (n, ln) in enumerate(zip(line_no, lines, strict=True)):
        parts = ln.split(",")
        try:
            out[r] = [float(parts[c]) for c in cols]
        except (ValueError, IndexError):
            raise DataError(src, f"line {n}: {ln[:80]!r} is not {what}") from None
    return out


def _read_table(path: str | Path, columns: tuple[str, ...], what: str) -> tuple[np.ndarray, np.ndarray, dict, str]:
    """(numbers of ``columns``: shape (N, len(columns)), their line numbers, the settings of the
    ``#`` comment lines, the file's SHA-256) of a CSV file, bounded before it is read
    (``piezod.inputs.DATA_CSV``: a regular file of at most 64 MiB, 1 001 000 lines of at most
    8 KiB, UTF-8, at most 1 000 000 lines after the header) and read as a stream: its text is
    never held whole. Every value finite and within its physical bound (|t| <= 1e9 s,
    |V| <= 10 kV, |y| <= 1e9 nm)."""
    src = str(path)
    kind = inputs.DATA_CSV
    with inputs.open_regular(src, kind, DataError) as fh:
        sha256, total = inputs.scan(fh, src, kind, DataError)
        head = inputs.bounded_lines(fh, kind.max_line_bytes, src, DataError)  # (number, line), up to the header
        settings: dict = {}
        header = None
        for n, ln in head:
            if not ln.startswith("#"):
                header = (n, ln)
                break
            key, _, value = ln[1:].partition(":")
            settings[key.strip()] = _setting(value.strip())
        if header is None:
            raise DataError(src, f"no header line '{','.join(columns)}'")
        n, ln = header
        if total - n > inputs.DATA_CSV_MAX_ROWS:  # refused before a number is parsed
            raise DataError(src, f"{total - n} lines after the header: a data file holds at most "
                            f"{inputs.DATA_CSV_MAX_ROWS} samples")
        names = [c.strip() for c in ln.split(",")]
        missing = [c for c in columns if c not in names]
        if missing:
            raise DataError(src, f"line {n}: missing column(s) {', '.join(missing)}; the header must name "
                            f"'{','.join(columns)}' ({', '.join(_UNITS[c] for c in columns)}), got {ln[:200]!r}")
        cols = [names.index(c) for c in columns]
        chunks, numbers = [], []
        first = n + 1  # the number of the next line
        count = 0
        rest = b""
        while True:  # the body in blocks of whole lines, each parsed by numpy's loadtxt
            block = fh.read(_CHUNK_BYTES)
            if not block and not rest:
                break
            raw = rest + block
            cut = raw.rfind(b"\n") + 1 if block else len(raw)
            if block and cut == 0:  # the file changed since it was scanned: no newline here
                if len(raw) > kind.max_line_bytes:
                    raise DataError(src, f"line {first}: more than {kind.max_line_bytes} bytes: a line of "
                                    f"{kind.what} is at most {kind.max_line_bytes} bytes")
                rest = raw
                continue
            raw, rest = raw[:cut], raw[cut:]
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError:
                raise DataError(src, f"line {first}: not UTF-8 (the file changed while it was read)") from None
            lines = text.split("\n")
            if text.endswith("\n"):
                lines.pop()
            if "\r" in text:  # CRLF line ends
                lines = [ln.rstrip("\r") for ln in lines]
            line_no = np.arange(first, first + len(lines), dtype=np.int64)
            first += len(lines)
            if "" in lines or any(map(str.isspace, lines)):  # blank lines: skipped, the lines then taken one by one
                keep = [i for i, ln in enumerate(lines) if ln.strip()]
                lines, line_no = [lines[i] for i in keep], line_no[keep]
            count += len(lines)
            if count > inputs.DATA_CSV_MAX_ROWS:  # the file grew since it was scanned
                raise DataError(src, f"more than {inputs.DATA_CSV_MAX_ROWS} samples: a data file holds at most "
                                f"{inputs.DATA_CSV_MAX_ROWS}")
            if lines:
                chunks.append(_parse_rows(lines, line_no, cols, src, what))
                numbers.append(line_no)
    data = np.concatenate(chunks) if chunks else np.empty((0, len(columns)))
    line_no = np.concatenate(numbers) if numbers else np.empty(0, np.int64)
    bad = np.flatnonzero(~np.isfinite(data).all(axis=1))
    if bad.size:
        j = int(np.flatnonzero(~np.isfinite(data[bad[0]]))[0])
        raise DataError(src, f"line {line_no[bad[0]]}: a non-finite value (NaN or inf): {columns[j]} = "
                        f"{float(data[bad[0], j])!r}; every value must be finite")
    for j, c in enumerate(columns):
        out = np.flatnonzero(np.abs(data[:, j]) > _BOUNDS[c])
        if out.size:
            raise DataError(src, f"line {line_no[out[0]]}: {c}: {data[out[0], j]:g} {_UNITS[c]}: |{c}| is at most "
                            f"{_BOUNDS[c]:g} {_UNITS[c]}")
    return data, line_no, settings, sha256


def _check_time(t: np.ndarray, line_no: np.ndarray, src: str) -> None:
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        raise DataError(src, f"line {line_no[back[0] + 1]}: time does not increase ({t[back[0]]} then "
                        f"{t[back[0] + 1]})")
    close = np.flatnonzero(np.diff(t) < inputs.MIN_TIME_STEP_S)
    if close.size:
        dt = t[close[0] + 1] - t[close[0]]
        raise DataError(src, f"line {line_no[close[0] + 1]}: time: a step of {dt:g} s: samples are at least "
                        f"{inputs.MIN_TIME_STEP_S:g} s apart")


def read_csv(path: str | Path) -> Dataset:
    """The identification data of a CSV file (the module docstring's format), bounded and checked
    (``_read_table``); ``DataError`` naming the file, the line, the column and the limit."""
    src = str(path)
    data, line_no, settings, sha256 = _read_table(path, HEADER, f"{len(HEADER)} numbers")
    if data.shape[0] < MIN_SAMPLES:
        raise DataError(src, f"{data.shape[0]} samples: too few to identify (at least {MIN_SAMPLES})")
    t, v, y = data.T
    _check_time(t, line_no, src)
    if np.ptp(v) < 1e-6:
        raise DataError(src, f"the voltage is flat ({v[0]} V throughout): nothing to identify a hysteresis from")
    if np.ptp(y) < MIN_DISPLACEMENT_SPAN_NM:
        raise DataError(src, f"the displacement spans {np.ptp(y):g} nm (at least {MIN_DISPLACEMENT_SPAN_NM:g} nm "
                        "needed): the sensor recorded nothing" if np.ptp(y) > 0 else
                        "the displacement is constant: the sensor recorded nothing")
    return Dataset(t_s=np.ascontiguousarray(t), voltage_v=np.ascontiguousarray(v),
                   displacement_nm=np.ascontiguousarray(y), settings=settings, sha256=sha256, path=src)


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
    a non-finite value or one beyond its bound, time not strictly increasing, no samples. Bounded
    as ``read_csv``."""
    src = str(path)
    data, line_no, _, _ = _read_table(path, ("time", "voltage"), "numbers in the time and voltage columns")
    if not data.shape[0]:
        raise DataError(src, "no samples after the header")
    t, v = np.ascontiguousarray(data[:, 0]), np.ascontiguousarray(data[:, 1])
    _check_time(t, line_no, src)
    return t, v
