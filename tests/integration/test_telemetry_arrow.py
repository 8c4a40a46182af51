"""Telemetry as Arrow IPC on ``piezod/<axis>/telemetry/arrow``: a real daemon, and a client with
nothing but ``eclipse-zenoh`` and ``pyarrow`` decoding its batches the way docs/protocol.md shows
(the decoder below is the page's, inline: no piezod code reads the messages); the batches are
encoded only while something subscribes to them, and they are the same ticks as the binary key's."""

from __future__ import annotations

import json
import queue
import struct
import threading
import time
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import zenoh

# -- the decoder of docs/protocol.md, "Telemetry as Arrow IPC" (plain pyarrow) ---------------------


def decode(buf: bytes):
    with pa.ipc.open_stream(buf) as reader:  # each message is a whole IPC stream: schema + one batch
        batch = reader.read_next_batch()
    meta = {k.decode(): v.decode() for k, v in batch.schema.metadata.items()}
    return int(meta["first_seq"]), meta["lost"] == "1", meta, batch


def plain_session(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)


def collect(q: queue.Queue, n: int, timeout_s: float = 30.0) -> list:
    out, deadline = [], time.monotonic() + timeout_s
    while len(out) < n:
        out.append(q.get(timeout=max(0.01, deadline - time.monotonic())))
    return out


COLUMNS = ["t_s", "measured_at_s", "setpoint_nm", "position_nm", "error_nm", "voltage_v", "voltage_rate_v_per_s",
           "u_v_per_s", "z", "lateness_us", "compute_us", "state", "read_status", "clamped"]


def test_a_live_arrow_batch_decodes_with_plain_pyarrow_and_zenoh(daemon_factory):
    d = daemon_factory()
    session = plain_session(d.endpoint)
    try:
        arrow_q: queue.Queue = queue.Queue()
        binary_q: queue.Queue = queue.Queue()
        subs = [session.declare_subscriber(f"piezod/{d.axis}/telemetry/arrow", lambda s: arrow_q.put(
                    (str(s.encoding), s.payload.to_bytes()))),
                session.declare_subscriber(f"piezod/{d.axis}/telemetry", lambda s: binary_q.put(
                    s.payload.to_bytes()))]
        got = collect(arrow_q, 10)
        binary = collect(binary_q, 10)
        for s in subs:
            s.undeclare()
    finally:
        session.close()
    decoded = [decode(buf) for _, buf in got]
    assert {enc for enc, _ in got} == {"application/vnd.apache.arrow.stream"}
    first_seq, lost, meta, batch = decoded[0]
    assert batch.schema.names == ["seq", *COLUMNS] and not lost
    units = {f.name: f.metadata[b"unit"].decode() for f in batch.schema}
    assert units["position_nm"] == "nm" and units["voltage_v"] == "V" and units["t_s"] == "s"
    assert units["compute_us"] == "us" and units["voltage_rate_v_per_s"] == "V/s"
    assert meta["axes"] == d.axis and float(meta["dt_s"]) == 1e-4 and float(meta["t0_unix"]) > 1.6e9
    # contiguous sequence numbers across batches: each one starts where the last one ended
    for (s0, _, _, b0), (s1, lost1, _, _) in zip(decoded[:-1], decoded[1:], strict=True):
        assert s1 == s0 + b0.num_rows and not lost1
    seq = np.concatenate([b.column("seq").to_numpy() for *_, b in decoded])
    np.testing.assert_array_equal(seq, np.arange(first_seq, first_seq + seq.size))
    t = np.concatenate([b.column("t_s").to_numpy() for *_, b in decoded])
    assert np.all(np.diff(t) > 0) and batch.column("state").type == pa.uint8()
    # the binary key carries the same ticks: where the two overlap, a batch of one is a batch of the other
    heads = {struct.unpack_from("<Q", b, 8)[0]: struct.unpack_from("<I", b, 16)[0] for b in binary}
    both = [(s, b.num_rows) for s, _, _, b in decoded if s in heads]
    assert both and all(heads[s] == n for s, n in both)


class _Ring:
    """A sample source that makes 100 ticks each time the publisher looks (no clock involved)."""

    dt, capacity, t0_unix, generation = 1e-4, 100_000, 1.7e9, 0

    def __init__(self, axes=("x",)) -> None:
        self.axes = axes
        self.n = 0
        self.lock = threading.Lock()

    def seq(self) -> int:
        with self.lock:
            self.n += 100
            return self.n

    def ticks(self, start: int, end: int) -> np.ndarray:
        from piezod.runtime.ring import COLUMNS as RING

        out = np.zeros((end - start, len(self.axes), len(RING)))
        out[:, :, RING.index("t_s")] = (np.arange(start, end) * self.dt)[:, None]
        return out


def test_arrow_batches_are_encoded_only_while_someone_subscribes(free_tcp_port):
    from piezod.bus.server import BusServer
    from piezod.bus.telemetry import decode_arrow
    from piezod.client import concat_axes

    endpoint = f"tcp/127.0.0.1:{free_tcp_port}"
    cfg = SimpleNamespace(axis="arr", zenoh=SimpleNamespace(listen=[endpoint], connect=[], config_file=None))
    server = BusServer(cfg, control=None, samples=_Ring(("x", "y")))
    server.start()
    session = plain_session(endpoint)
    try:
        def wait(pred, what: str, timeout_s: float = 30.0) -> None:
            deadline = time.monotonic() + timeout_s
            while not pred():
                assert time.monotonic() < deadline, what
                time.sleep(0.005)

        def quiet_for(batches: int) -> bool:
            """The publisher put ``batches`` binary batches in a row and not one Arrow batch."""
            sent, arrow = server.telemetry_sent, server.arrow_batches
            wait(lambda: server.telemetry_sent >= sent + 100 * batches, "the publisher goes on")
            return server.arrow_batches == arrow

        wait(lambda: server.telemetry_sent >= 1000, "binary batches flow")
        assert server.arrow_batches == 0  # nobody subscribes to telemetry/arrow: nothing encoded
        got: queue.Queue = queue.Queue()
        sub = session.declare_subscriber("piezod/arr/telemetry/arrow", lambda s: got.put(s.payload.to_bytes()))
        batches = [decode_arrow(b) for b in collect(got, 5)]
        wait(lambda: server.arrow_batches >= 5, "counted once put")  # the count follows the put it counts
        by_axis, seq = concat_axes(batches)  # a stage's: every axis, contiguous (TelemetryGap otherwise)
        assert set(by_axis) == {"x", "y"} and seq.size == sum(b.n for b in batches)
        sub.undeclare()
        deadline = time.monotonic() + 30
        while not quiet_for(5):  # the undeclaration reaches the daemon: it stops encoding
            assert time.monotonic() < deadline, "Arrow batches still encoded after the subscriber left"
    finally:
        session.close()
        server.close()


def test_the_client_takes_either_kind_and_gets_the_same_batches(daemon_factory):
    from piezod.client import Client, concat

    d = daemon_factory()
    arrow_q: queue.Queue = queue.Queue()
    binary_q: queue.Queue = queue.Queue()
    with Client(d.axis, connect=[d.endpoint]) as c:
        c.on_telemetry(arrow_q.put, arrow=True)
        c.on_telemetry(binary_q.put)
        arrow = collect(arrow_q, 8)
        binary = {b.first_seq: b for b in collect(binary_q, 12)}
    concat(arrow)  # contiguous: TelemetryGap otherwise
    both = [b for b in arrow if b.first_seq in binary]
    assert both
    for a in both:
        b = binary[a.first_seq]
        assert (a.n, a.lost, a.dt_s, a.t0_unix, a.axes) == (b.n, b.lost, b.dt_s, b.t0_unix, b.axes)
        for name in COLUMNS:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
