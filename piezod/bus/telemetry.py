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

The same batch as Arrow IPC (``encode_arrow``/``decode_arrow``, key ``piezod/<axis>/telemetry/arrow``,
docs/protocol.md "Telemetry as Arrow IPC"): each message is a whole IPC stream — the schema, one
record batch, the end-of-stream marker — so a subscriber that joins mid-stream decodes the first
message it gets. Columns: ``seq`` u64 (one per tick), then the 14 columns above with the same
names and types (a stage's: ``<axis>/<column>`` for each axis in order), each field's unit in its
metadata (``{"unit": "nm"}``). Schema metadata: ``piezod_telemetry`` ("1"), ``first_seq``, ``n``,
``lost`` ("0"/"1"), ``dt_s``, ``t0_unix`` (decimal text, exact), ``axes`` (the names, comma-separated).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import pyarrow as pa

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


# -- Arrow IPC -------------------------------------------------------------------------------------
ARROW_VERSION = "1"
UNITS = {
    "t_s": "s", "measured_at_s": "s", "setpoint_nm": "nm", "position_nm": "nm", "error_nm": "nm",
    "voltage_v": "V", "voltage_rate_v_per_s": "V/s", "u_v_per_s": "V/s", "z": "1", "lateness_us": "us",
    "compute_us": "us", "state": "enum", "read_status": "enum", "clamped": "bits",
}
_NP_TYPES = {name: np.dtype(dtype).newbyteorder("=") for name, dtype in COLUMNS}
_META_KEYS = (b"piezod_telemetry", b"first_seq", b"n", b"lost", b"dt_s", b"t0_unix", b"axes")
_ARROW_TYPES: dict = {}  # numpy dtype string -> pyarrow type, once pyarrow is loaded
_SCHEMAS: dict = {}  # axes -> schema


def _pyarrow():
    """pyarrow, imported on first use: a client of the binary layout never pays its ~70 ms import."""
    import pyarrow as pa

    if not _ARROW_TYPES:
        _ARROW_TYPES.update({"<f8": pa.float64(), "<f4": pa.float32(), "u1": pa.uint8()})
    return pa


def arrow_schema(axes: tuple[str, ...]) -> pa.Schema:
    """The batch's schema without its per-batch metadata: ``seq``, then one axis's columns under
    their own names, or a stage's as ``<axis>/<column>``."""
    schema = _SCHEMAS.get(axes)
    if schema is None:
        pa = _pyarrow()

        def fields(prefix: str) -> list:
            return [pa.field(prefix + name, _ARROW_TYPES[dtype], nullable=False, metadata={"unit": UNITS[name]})
                    for name, dtype in COLUMNS]

        seq = pa.field("seq", pa.uint64(), nullable=False, metadata={"unit": "tick"})
        columns = fields("") if len(axes) == 1 else [f for a in axes for f in fields(a + "/")]
        schema = _SCHEMAS.setdefault(axes, pa.schema([seq, *columns]))
    return schema


def _buffer_array(pa, values: np.ndarray, dtype: str) -> pa.Array:
    arr = np.ascontiguousarray(values, dtype=dtype)
    return pa.Array.from_buffers(_ARROW_TYPES[dtype], arr.size, [None, pa.py_buffer(arr)])


def encode_arrow(first_seq: int, dt_s: float, t0_unix: float, axes: dict[str, dict[str, np.ndarray]],
                 lost: bool = False) -> bytes:
    """One batch as a self-contained Arrow IPC stream (schema, one record batch, end of stream).
    axes maps each axis name, in the stage's order, to its columns (a single axis: one entry)."""
    pa = _pyarrow()
    names = tuple(axes)
    if not 1 <= len(names) <= MAX_AXES:
        raise TelemetryError(f"a batch has 1 to {MAX_AXES} axes, got {len(names)}")
    n = int(next(iter(axes.values()))["t_s"].size)
    arrays = [pa.Array.from_buffers(pa.uint64(), n, [None, pa.py_buffer(
        np.arange(first_seq, first_seq + n, dtype=np.uint64))])]
    for cols in axes.values():
        if cols["t_s"].size != n:
            raise TelemetryError("every axis of a stage batch has the same ticks")
        arrays += [_buffer_array(pa, cols[name], dtype) for name, dtype in COLUMNS]
    meta = {b"piezod_telemetry": ARROW_VERSION, b"first_seq": str(int(first_seq)), b"n": str(n),
            b"lost": "1" if lost else "0", b"dt_s": repr(float(dt_s)), b"t0_unix": repr(float(t0_unix)),
            b"axes": ",".join(names)}
    schema = arrow_schema(names).with_metadata(meta)
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, schema) as writer:
        writer.write_batch(pa.RecordBatch.from_arrays(arrays, schema=schema))
    return sink.getvalue().to_pybytes()


def decode_arrow(payload) -> TelemetryBatch:
    """A batch published as Arrow IPC (encode_arrow), as the same TelemetryBatch ``decode`` gives
    (a single axis: ``axes`` empty; a stage: ``axes`` and ``by_axis``). Raises TelemetryError only."""
    pa = _pyarrow()
    try:
        return _decode_arrow(pa, payload)
    except TelemetryError:
        raise
    except (pa.ArrowException, OSError, EOFError, MemoryError, ValueError, TypeError, KeyError, IndexError,
            OverflowError, StopIteration) as exc:  # pyarrow raises ArrowInvalid, OSError ("Invalid IPC stream")…
        raise TelemetryError(f"not a piezod Arrow telemetry batch: {type(exc).__name__}: {exc}") from None


def _decode_arrow(pa, payload) -> TelemetryBatch:
    buf = pa.py_buffer(payload if isinstance(payload, bytes | bytearray | memoryview) else bytes(payload))
    with pa.ipc.open_stream(buf) as reader:
        meta = reader.schema.metadata or {}
        if meta.get(b"piezod_telemetry") != ARROW_VERSION.encode():
            raise TelemetryError(f"Arrow telemetry version {meta.get(b'piezod_telemetry')!r} is not supported "
                                 f"(this client reads {ARROW_VERSION!r})")
        missing = [k.decode() for k in _META_KEYS if k not in meta]
        if missing:
            raise TelemetryError(f"Arrow telemetry without {', '.join(missing)} in its schema metadata")
        batch = reader.read_next_batch()
        try:
            reader.read_next_batch()
        except StopIteration:
            pass
        else:
            raise TelemetryError("an Arrow telemetry message holds one record batch, this one more")
    first_seq, n = int(meta[b"first_seq"]), int(meta[b"n"])
    lost = meta[b"lost"] == b"1"
    dt_s, t0_unix = float(meta[b"dt_s"]), float(meta[b"t0_unix"])
    names = tuple(meta[b"axes"].decode("ascii").split(","))
    if not 1 <= len(names) <= MAX_AXES or len(set(names)) != len(names) or (len(names) > 1 and not all(names)):
        raise TelemetryError(f"axes {meta[b'axes']!r}: 1 to {MAX_AXES} distinct names")
    expect = arrow_schema(names)
    if not batch.schema.remove_metadata().equals(expect):
        raise TelemetryError(f"Arrow telemetry columns are not piezod's for axes {', '.join(names)}: "
                             f"{batch.schema.names[:6]}...")
    if batch.num_rows != n or not 0 <= first_seq < 1 << 64:
        raise TelemetryError(f"{batch.num_rows} rows, the metadata says n = {n}")
    seq = batch.column(0).to_numpy(zero_copy_only=True)
    if n and (int(seq[0]) != first_seq or np.any(np.diff(seq) != 1)):
        raise TelemetryError(f"seq is not first_seq = {first_seq} onwards, one by one")
    by_axis = {}
    i = 1
    for a in names:
        cols = {}
        for name, _ in COLUMNS:
            cols[name] = batch.column(i).to_numpy(zero_copy_only=True).astype(_NP_TYPES[name])  # writable, as decode's
            i += 1
        by_axis[a] = cols
    if len(names) == 1:  # as schema 1: a single axis's batch
        return TelemetryBatch(first_seq=first_seq, lost=lost, dt_s=dt_s, t0_unix=t0_unix, columns=by_axis[names[0]])
    return TelemetryBatch(first_seq=first_seq, lost=lost, dt_s=dt_s, t0_unix=t0_unix, columns=by_axis[names[0]],
                          axes=names, by_axis=by_axis)
