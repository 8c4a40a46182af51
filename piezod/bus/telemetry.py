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
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"PZT1"
SCHEMA = 1
HEADER = struct.Struct("<4sHHQIIdd")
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
    """One batch: first_seq, n, lost (samples lost before it), dt_s, t0_unix, columns (n,)."""

    first_seq: int
    lost: bool
    dt_s: float
    t0_unix: float
    columns: dict[str, np.ndarray]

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


def decode(payload: bytes) -> TelemetryBatch:
    if len(payload) < HEADER.size:
        raise TelemetryError(f"{len(payload)} bytes: shorter than the {HEADER.size}-byte header")
    magic, schema, flags, first_seq, n, _, dt_s, t0_unix = HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise TelemetryError(f"magic {magic!r} is not {MAGIC!r}")
    if schema != SCHEMA:
        raise TelemetryError(f"telemetry schema {schema} is not supported (this client reads {SCHEMA})")
    if len(payload) != HEADER.size + n * BYTES_PER_SAMPLE:
        raise TelemetryError(f"{len(payload)} bytes for {n} samples: expected {HEADER.size + n * BYTES_PER_SAMPLE}")
    cols = {}
    off = HEADER.size
    for name, dtype in COLUMNS:
        dt = np.dtype(dtype)
        cols[name] = np.frombuffer(payload, dtype=dt, count=n, offset=off).astype(dt.newbyteorder("="))
        off += n * dt.itemsize
    return TelemetryBatch(first_seq=first_seq, lost=bool(flags & FLAG_LOST), dt_s=dt_s, t0_unix=t0_unix, columns=cols)
