"""Telemetry as Arrow IPC: each message a whole IPC stream that plain pyarrow reads (columns, units
in the field metadata, sequence numbers in the schema metadata and a ``seq`` column); decode_arrow
gives the same TelemetryBatch as the binary layout, so gap detection (``concat``) works on either;
whatever bytes a peer puts decode to a batch or a TelemetryError — never anything else (hypothesis)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piezod.bus import telemetry
from piezod.bus.telemetry import COLUMNS, TelemetryError, decode, decode_arrow, encode, encode_arrow, encode_stage
from piezod.client import TelemetryGap, concat, concat_axes


def columns(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    cols = {}
    for name, dtype in COLUMNS:
        kind = np.dtype(dtype).kind
        cols[name] = rng.integers(0, 5, n) if kind == "u" else rng.standard_normal(n)
    cols["position_nm"][0] = np.nan  # no reading: NaN stays NaN, as in the binary layout
    return cols


def read_plain(buf: bytes) -> pa.RecordBatch:
    with pa.ipc.open_stream(buf) as reader:
        return reader.read_all().to_batches()[0]


def assert_same_batch(a: telemetry.TelemetryBatch, b: telemetry.TelemetryBatch) -> None:
    assert (a.first_seq, a.n, a.lost, a.dt_s, a.t0_unix, a.axes) == (b.first_seq, b.n, b.lost, b.dt_s, b.t0_unix,
                                                                       b.axes)
    for axis in a.axes or ("",):
        ca, cb = (a.axis(axis), b.axis(axis)) if axis else (a.columns, b.columns)
        for name, _ in COLUMNS:
            assert ca[name].dtype == cb[name].dtype, name
            np.testing.assert_array_equal(ca[name], cb[name], err_msg=f"{axis}/{name}")


def test_a_single_axis_round_trips_as_the_binary_layout_does():
    cols = columns(200, 1)
    arrow = decode_arrow(encode_arrow(123_456, 1e-4, 1_797_110_000.123456, {"x": cols}, lost=True))
    binary = decode(encode(123_456, 1e-4, 1_797_110_000.123456, cols, lost=True))
    assert_same_batch(arrow, binary)
    assert arrow.axes == () and arrow.by_axis is None  # as schema 1: clients see no difference
    assert arrow.t0_unix == 1_797_110_000.123456 and arrow.dt_s == 1e-4  # exact, not rounded by the text
    arrow["position_nm"][1] = 0.0  # writable columns, as decode's


def test_a_stage_round_trips_every_axis_as_schema_2_does():
    per = {"x": columns(50, 1), "y": columns(50, 2), "z": columns(50, 3)}
    arrow = decode_arrow(encode_arrow(7, 5e-5, 1.7e9, per))
    assert_same_batch(arrow, decode(encode_stage(7, 5e-5, 1.7e9, per)))
    assert arrow.axes == ("x", "y", "z") and arrow.columns is arrow.by_axis["x"] and not arrow.lost


def test_plain_pyarrow_reads_columns_units_and_sequence_numbers():
    cols = columns(10, 1)
    batch = read_plain(encode_arrow(1000, 1e-4, 1.7e9, {"x": cols}))
    assert batch.schema.names == ["seq"] + [name for name, _ in COLUMNS]
    assert batch.column("seq").to_pylist() == list(range(1000, 1010))
    units = {f.name: f.metadata[b"unit"].decode() for f in batch.schema}
    assert units["position_nm"] == "nm" and units["voltage_v"] == "V" and units["t_s"] == "s"
    assert units["voltage_rate_v_per_s"] == "V/s" and units["lateness_us"] == "us" and units["seq"] == "tick"
    assert set(units) == {"seq", *telemetry.UNITS}
    meta = batch.schema.metadata
    assert meta[b"first_seq"] == b"1000" and meta[b"n"] == b"10" and meta[b"lost"] == b"0"
    assert float(meta[b"dt_s"]) == 1e-4 and meta[b"axes"] == b"x" and meta[b"piezod_telemetry"] == b"1"
    assert batch.schema.field("state").type == pa.uint8() and batch.schema.field("compute_us").type == pa.float32()
    np.testing.assert_array_equal(batch.column("position_nm").to_numpy(), cols["position_nm"])


def test_a_stage_names_each_axis_s_columns_and_their_units():
    batch = read_plain(encode_arrow(0, 1e-4, 0.0, {"x": columns(4, 1), "y": columns(4, 2)}))
    assert batch.schema.names[:3] == ["seq", "x/t_s", "x/measured_at_s"] and "y/position_nm" in batch.schema.names
    assert batch.schema.field("y/position_nm").metadata == {b"unit": b"nm"}
    assert batch.schema.metadata[b"axes"] == b"x,y" and batch.num_rows == 4


def test_concat_joins_batches_of_either_kind_and_still_finds_a_gap():
    cols = [columns(5, i) for i in range(3)]
    b0 = decode(encode(10, 1e-4, 0.0, cols[0]))
    b1 = decode_arrow(encode_arrow(15, 1e-4, 0.0, {"x": cols[1]}))
    b2 = decode_arrow(encode_arrow(21, 1e-4, 0.0, {"x": cols[2]}))  # 20 is missing
    joined, seq = concat([b1, b0])
    assert seq.tolist() == list(range(10, 20))
    np.testing.assert_array_equal(joined["t_s"], np.concatenate([cols[0]["t_s"], cols[1]["t_s"]]))
    with pytest.raises(TelemetryGap):
        concat([b0, b1, b2])
    lost = decode_arrow(encode_arrow(20, 1e-4, 0.0, {"x": cols[2]}, lost=True))
    with pytest.raises(TelemetryGap):  # contiguous numbers, but the publisher says it lost samples before
        concat([b0, b1, lost])
    per = {"x": columns(3, 1), "y": columns(3, 2)}
    stage, seq = concat_axes([decode_arrow(encode_arrow(0, 1e-4, 0.0, per)), decode(encode_stage(3, 1e-4, 0.0, per))])
    assert seq.tolist() == list(range(6)) and set(stage) == {"x", "y"}


def test_the_two_layouts_refuse_each_other_clearly():
    cols = columns(3, 1)
    with pytest.raises(TelemetryError, match="magic"):
        decode(encode_arrow(0, 1e-4, 0.0, {"x": cols}))
    with pytest.raises(TelemetryError, match="not a piezod Arrow telemetry batch"):
        decode_arrow(encode(0, 1e-4, 0.0, cols))


def _stream(batch: pa.RecordBatch) -> bytes:
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, batch.schema) as w:
        w.write_batch(batch)
    return sink.getvalue().to_pybytes()


def _with_meta(buf: bytes, **changes: str) -> bytes:
    batch = read_plain(buf)
    meta = {**batch.schema.metadata, **{k.encode(): v.encode() for k, v in changes.items()}}
    return _stream(batch.replace_schema_metadata(meta))


@pytest.mark.parametrize(("change", "needle"), [
    ({"piezod_telemetry": "2"}, "version b'2' is not supported"),
    ({"n": "11"}, "the metadata says n = 11"),
    ({"first_seq": "5"}, "seq is not first_seq = 5"),
    ({"axes": "x,x"}, "distinct"),
    ({"axes": "x,y"}, "columns are not piezod's"),
    ({"dt_s": "fast"}, "ValueError"),
])
def test_a_message_whose_metadata_lies_is_refused_with_a_reason(change, needle):
    buf = encode_arrow(0, 1e-4, 0.0, {"x": columns(10, 1)})
    with pytest.raises(TelemetryError, match=needle):
        decode_arrow(_with_meta(buf, **change))


def test_an_arrow_stream_that_is_not_piezod_s_is_refused():
    other = pa.record_batch({"position_nm": pa.array([1.0, 2.0])}, metadata={"piezod_telemetry": "1"})
    with pytest.raises(TelemetryError, match="without first_seq"):
        decode_arrow(_stream(other))
    two = encode_arrow(0, 1e-4, 0.0, {"x": columns(2, 1)})
    batch = read_plain(two)
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, batch.schema) as w:
        w.write_batch(batch)
        w.write_batch(batch)
    with pytest.raises(TelemetryError, match="one record batch"):
        decode_arrow(sink.getvalue().to_pybytes())
    with pytest.raises(TelemetryError):
        decode_arrow(b"")


@settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2000))
def test_arbitrary_bytes_decode_or_raise_telemetry_error(data):
    try:
        decode_arrow(data)
    except TelemetryError:
        pass


@settings(max_examples=400, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_an_arrow_batch_with_any_bytes_changed_decodes_or_is_refused(data):
    n_axes = data.draw(st.integers(1, 3))
    buf = bytearray(encode_arrow(1, 1e-4, 0.0, {f"a{i}": columns(3, i) for i in range(n_axes)}))
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(buf) - 1))
        buf[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(buf)))
    try:
        b = decode_arrow(bytes(buf[:cut]))
    except TelemetryError:
        return
    assert isinstance(b, telemetry.TelemetryBatch)
    for a in b.axes or ("",):
        cols = b.axis(a) if a else b.columns
        assert all(cols[name].size == b.n for name, _ in COLUMNS)
