"""The telemetry batch: every tick's sample, exactly once, as a compact columnar message.

Byte layout (little-endian), documented in docs/protocol.md:

====== ===== ======= ===============================================================
offset size  type    field
====== ===== ======= ===============================================================
0      4     bytes   magic ``PZT1``
4      2     u16     schema (1)
6      2     u16     flags: bit 0 — samples were lost before this batch
8      8     u64     first_seq: sequence number of the first sample (one per tick)
16     4     u32     n: samples in this batch
20     4     u32     reserved (0)
24     8     f64     dt_s: the loop period
32     8     f64     t0_unix: unix time [s] of loop time t_s = 0
40     …             the columns below, each n values, one after the other
====== ===== ======= ===============================================================

Columns, in this order: t_s f64, measured_at_s f64, setpoint_nm f64, position_nm f64 (NaN: no
reading), error_nm f64 (position − setpoint), voltage_v f64, voltage_rate_v_per_s f64 (applied),
u_v_per_s f64 (requested by the controller), z f64 (the observer's ẑ, NaN if none), lateness_us f32,
compute_us f32, state u8, read_status u8, clamped u8. 75 + 8 bytes per sample.

A stage of several axes publishes schema 2: the same header with schema = 2 and the reserved
field holding A, the number of axes; then A axis names (32 bytes each, ASCII, NUL-padded), then
for each axis in that order the schema-1 column block above (n values of each column). Every
batch holds every axis of each of its ticks: sample first_seq + i of every axis is the same tick.
A single axis keeps schema 1, so clients written for it read a single-axis daemon unchanged; a
schema-1 reader meets a stage with the clear "schema 2 is not supported" error.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"PZT1"
SCHEMA = 1
SCHEMA_STAGE = 2
HEADER = struct.Struct("<4sHHQIIdd")
AXIS_NAME_BYTES = 32
MAX_AXES = 8
FLAG_LOST = 1
COLUMNS = (
    ("t_s", "<f8"), ("measured_at_s", "<f8"), ("setpoint_nm", "<f8"), ("position_nm", "<f8"), ("error_nm", "<f8"),
    ("voltage_v", "<f8"), ("voltage_rate_v_per_s", "<f8"), ("u_v_per_s", "<f8"), ("z", "<f8"),
    ("lateness_us", "<f4"), ("compute_us", "<f4"), ("state", "u1"), ("read_status", "u1"), ("clamped", "u1"),
)
BYTES_PER_SAMPLE = sum(np.dtype(t).itemsize for _, t in COLUMNS)


class TelemetryError(ValueError):
    pass


@dataclass(frozen=True)
class TelemetryBatch:
    """One batch: first_seq, n, lost (samples lost before it), dt_s, t0_unix, columns (n,) — the
    first axis's; on a stage (schema 2) ``axes`` names every axis and ``by_axis`` holds each one's."""

    first_seq: int
    lost: bool
    dt_s: float
    t0_unix: float
    columns: dict[str, np.ndarray]
    axes: tuple[str, ...] = ()
    by_axis: dict[str, dict[str, np.ndarray]] | None = None

    def axis(self, name: str) -> dict[str, np.ndarray]:
        """One axis's columns (a schema-1 batch has one axis, whatever its name)."""
        if self.by_axis is None:
            return self.columns
        try:
            return self.by_axis[name]
        except KeyError:
            raise TelemetryError(f"no axis {name!r} in this batch; it has {', '.join(self.axes)}") from None

    @property
    def n(self) -> int:
        return int(self.columns["t_s"].size)

    @property
    def seq(self) -> np.ndarray:
        return self.first_seq + np.arange(self.n, dtype=np.int64)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]


def encode(first_seq: int, dt_s: float, t0_unix: float, columns: dict[str, np.ndarray], lost: bool = False) -> bytes:
    n = int(columns["t_s"].size)
    parts = [HEADER.pack(MAGIC, SCHEMA, FLAG_LOST if lost else 0, first_seq, n, 0, dt_s, t0_unix)]
    for name, dtype in COLUMNS:
        parts.append(np.ascontiguousarray(columns[name], dtype=dtype).tobytes())
    return b"".join(parts)


def encode_stage(first_seq: int, dt_s: float, t0_unix: float, axes: dict[str, dict[str, np.ndarray]],
                 lost: bool = False) -> bytes:
    """A stage's batch (schema 2): axes maps each axis name, in the stage's order, to its columns."""
    if not 1 <= len(axes) <= MAX_AXES:
        raise TelemetryError(f"a stage batch has 1 to {MAX_AXES} axes, got {len(axes)}")
    n = int(next(iter(axes.values()))["t_s"].size)
    parts = [HEADER.pack(MAGIC, SCHEMA_STAGE, FLAG_LOST if lost else 0, first_seq, n, len(axes), dt_s, t0_unix)]
    for name in axes:
        raw = name.encode("ascii")
        if len(raw) > AXIS_NAME_BYTES:
            raise TelemetryError(f"axis name {name!r} longer than {AXIS_NAME_BYTES} bytes")
        parts.append(raw.ljust(AXIS_NAME_BYTES, b"\0"))
    for columns in axes.values():
        if columns["t_s"].size != n:
            raise TelemetryError("every axis of a stage batch has the same ticks")
        for name, dtype in COLUMNS:
            parts.append(np.ascontiguousarray(columns[name], dtype=dtype).tobytes())
    return b"".join(parts)


def _columns(payload: bytes, n: int, off: int) -> tuple[dict[str, np.ndarray], int]:
    cols = {}
    for name, dtype in COLUMNS:
        dt = np.dtype(dtype)
        cols[name] = np.frombuffer(payload, dtype=dt, count=n, offset=off).astype(dt.newbyteorder("="))
        off += n * dt.itemsize
    return cols, off


def decode(payload: bytes) -> TelemetryBatch:
    """A batch of either schema (1: one axis; 2: a stage). Raises TelemetryError."""
    payload = bytes(payload)
    if len(payload) < HEADER.size:
        raise TelemetryError(f"{len(payload)} bytes: shorter than the {HEADER.size}-byte header")
    magic, schema, flags, first_seq, n, n_axes, dt_s, t0_unix = HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise TelemetryError(f"magic {magic!r} is not {MAGIC!r}")
    if schema not in (SCHEMA, SCHEMA_STAGE):
        raise TelemetryError(f"telemetry schema {schema} is not supported (this client reads {SCHEMA} and "
                             f"{SCHEMA_STAGE})")
    lost = bool(flags & FLAG_LOST)
    if schema == SCHEMA:
        if len(payload) != HEADER.size + n * BYTES_PER_SAMPLE:
            raise TelemetryError(f"{len(payload)} bytes for {n} samples: expected {HEADER.size + n * BYTES_PER_SAMPLE}")
        cols, _ = _columns(payload, n, HEADER.size)
        return TelemetryBatch(first_seq=first_seq, lost=lost, dt_s=dt_s, t0_unix=t0_unix, columns=cols)
    if not 1 <= n_axes <= MAX_AXES:
        raise TelemetryError(f"a stage batch of {n_axes} axes: 1 to {MAX_AXES} are possible")
    expect = HEADER.size + n_axes * AXIS_NAME_BYTES + n_axes * n * BYTES_PER_SAMPLE
    if len(payload) != expect:
        raise TelemetryError(f"{len(payload)} bytes for {n} samples of {n_axes} axes: expected {expect}")
    off = HEADER.size
    names = []
    for _ in range(n_axes):
        raw = payload[off:off + AXIS_NAME_BYTES].rstrip(b"\0")
        try:
            name = raw.decode("ascii")
        except UnicodeDecodeError:
            raise TelemetryError(f"axis name {raw!r} is not ASCII") from None
        if not name or name in names:
            raise TelemetryError(f"axis name {name!r} is empty or repeated")
        names.append(name)
        off += AXIS_NAME_BYTES
    by_axis = {}
    for name in names:
        by_axis[name], off = _columns(payload, n, off)
    return TelemetryBatch(first_seq=first_seq, lost=lost, dt_s=dt_s, t0_unix=t0_unix, columns=by_axis[names[0]],
                          axes=tuple(names), by_axis=by_axis)
