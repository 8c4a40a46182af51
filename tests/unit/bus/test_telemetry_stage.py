"""Telemetry batches: schema 1 (one axis) unchanged, schema 2 (a stage: every axis of every tick)
round-trips, and whatever bytes a peer puts on the key decode to a batch or a TelemetryError —
never anything else (hypothesis)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piezod.bus import telemetry
from piezod.bus.telemetry import BYTES_PER_SAMPLE, HEADER, TelemetryError, decode, encode, encode_stage


def columns(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    cols = {}
    for name, dtype in telemetry.COLUMNS:
        kind = np.dtype(dtype).kind
        cols[name] = rng.integers(0, 5, n) if kind == "u" else rng.standard_normal(n)
    return cols


def test_a_single_axis_keeps_schema_1_byte_for_byte():
    cols = columns(7, 1)
    buf = encode(100, 1e-4, 1.7e9, cols)
    assert struct.unpack_from("<H", buf, 4)[0] == 1 and len(buf) == HEADER.size + 7 * BYTES_PER_SAMPLE
    b = decode(buf)
    assert b.axes == () and b.by_axis is None and b.first_seq == 100 and b.n == 7
    assert np.array_equal(b["position_nm"], cols["position_nm"])


def test_a_stage_batch_round_trips_every_axis():
    per = {"x": columns(5, 1), "y": columns(5, 2), "z": columns(5, 3)}
    buf = encode_stage(42, 1e-4, 1.7e9, per, lost=True)
    assert len(buf) == HEADER.size + 3 * 32 + 3 * 5 * BYTES_PER_SAMPLE
    b = decode(buf)
    assert b.axes == ("x", "y", "z") and b.lost and b.first_seq == 42 and b.n == 5
    for a, cols in per.items():
        for name, dtype in telemetry.COLUMNS:
            assert np.array_equal(b.axis(a)[name], np.asarray(cols[name]).astype(dtype)), (a, name)
    assert b.columns is b.by_axis["x"]
    with pytest.raises(TelemetryError, match="no axis 'w'"):
        b.axis("w")


def test_a_schema_1_reader_is_told_what_a_stage_batch_is():
    buf = encode_stage(0, 1e-4, 0.0, {"x": columns(2, 1), "y": columns(2, 2)})
    assert struct.unpack_from("<H", buf, 4)[0] == 2 and struct.unpack_from("<I", buf, 20)[0] == 2


@pytest.mark.parametrize(("mutate", "needle"), [
    (lambda b: b[:-1], "expected"),
    (lambda b: b[:20] + struct.pack("<I", 0) + b[24:], "1 to 8"),
    (lambda b: b[:20] + struct.pack("<I", 9) + b[24:], "1 to 8"),
    (lambda b: b[:20] + struct.pack("<I", 3) + b[24:], "expected"),
    (lambda b: b[:40] + b"\xff" * 32 + b[72:], "not ASCII"),
    (lambda b: b[:72] + b"x".ljust(32, b"\0") + b[104:], "repeated"),
    (lambda b: b[:40] + b"\0" * 32 + b[72:], "empty"),
    (lambda b: b[:4] + struct.pack("<H", 3) + b[6:], "schema 3"),
])
def test_a_malformed_stage_batch_is_refused_with_a_reason(mutate, needle):
    buf = encode_stage(0, 1e-4, 0.0, {"x": columns(3, 1), "y": columns(3, 2)})
    with pytest.raises(TelemetryError, match=needle):
        decode(mutate(buf))


@settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=600))
def test_arbitrary_bytes_decode_or_raise_telemetry_error(data):
    try:
        decode(data)
    except TelemetryError:
        pass


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.data())
def test_a_stage_batch_with_any_bytes_changed_decodes_or_is_refused(data):
    n_axes = data.draw(st.integers(1, 3))
    buf = bytearray(encode_stage(1, 1e-4, 0.0, {f"a{i}": columns(2, i) for i in range(n_axes)}))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(buf) - 1))
        buf[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(buf)))
    try:
        b = decode(bytes(buf[:cut]))
    except TelemetryError:
        return
    assert all(b.axis(a)["t_s"].size == b.n for a in b.axes)
