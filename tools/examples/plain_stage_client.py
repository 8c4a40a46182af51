"""A 2-axis scan driven from docs/protocol.md alone ("Stages"), with nothing but eclipse-zenoh,
numpy and the standard library.

    python plain_stage_client.py [ENDPOINT] [KIND]    # default tcp/127.0.0.1:7447, raster

Finds the daemon by its liveliness token, reads its status (the stage's axes), starts a scan of
KIND (raster | lissajous | spiral) and waits for its end event, decoding every telemetry batch
(schema 2: every axis of every tick). Prints one JSON line: the axes, the run, whether the
sequence numbers were contiguous, whether every batch held every axis, each axis's RMS error over
the run, and that no piezod module was imported.
"""

import json
import math
import queue
import struct
import sys

import numpy as np
import zenoh

ENDPOINT = sys.argv[1] if len(sys.argv) > 1 else "tcp/127.0.0.1:7447"
KIND = sys.argv[2] if len(sys.argv) > 2 else "raster"
COLS = [("t_s", "<f8"), ("measured_at_s", "<f8"), ("setpoint_nm", "<f8"), ("position_nm", "<f8"),
        ("error_nm", "<f8"), ("voltage_v", "<f8"), ("voltage_rate_v_per_s", "<f8"), ("u_v_per_s", "<f8"),
        ("z", "<f8"), ("lateness_us", "<f4"), ("compute_us", "<f4"), ("state", "u1"),
        ("read_status", "u1"), ("clamped", "u1")]


def decode(buf: bytes):
    """(first_seq, n, lost, {axis: {column: values}}) of a schema-1 or schema-2 batch."""
    magic, schema, flags, first_seq, n, a, dt_s, t0 = struct.unpack_from("<4sHHQIIdd", buf)
    assert magic == b"PZT1" and schema in (1, 2), (magic, schema)
    a = a if schema == 2 else 1
    off = 40
    if schema == 2:
        names = [buf[off + 32 * i: off + 32 * (i + 1)].rstrip(b"\0").decode() for i in range(a)]
        off += 32 * a
    else:
        names = [""]
    axes = {}
    for name in names:
        axes[name] = {}
        for col, typ in COLS:
            axes[name][col] = np.frombuffer(buf, typ, n, off)
            off += n * np.dtype(typ).itemsize
    assert off == len(buf), (off, len(buf))
    return first_seq, n, bool(flags & 1), axes


conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([ENDPOINT]))

with zenoh.open(conf) as session:
    names = [str(r.ok.key_expr).split("/")[1] for r in session.liveliness().get("piezod/*/alive", timeout=5.0)
             if r.ok is not None]
    stage = names[0]

    def query(leaf, doc=None):
        payload = None if doc is None else json.dumps({"schema": 1, **doc})
        for reply in session.get(f"piezod/{stage}/{leaf}", payload=payload, timeout=5.0):
            sample = reply.ok if reply.ok is not None else reply.err
            return json.loads(sample.payload.to_bytes())
        raise RuntimeError(f"no reply on {leaf}")

    status = query("status")
    axes = list(status["axes"])
    events = queue.Queue()
    batches = queue.Queue()
    ev_sub = session.declare_subscriber(f"piezod/{stage}/events",
                                        lambda s: events.put(json.loads(s.payload.to_bytes())))
    tm_sub = session.declare_subscriber(f"piezod/{stage}/telemetry", lambda s: batches.put(s.payload.to_bytes()))
    batches.get(timeout=10.0)  # telemetry flows: the subscription is live
    run = query("run", {"trajectory": {"kind": KIND}})
    assert run.get("ok"), run
    start = None
    while True:
        ev = events.get(timeout=30.0)
        if ev.get("run_id") != run["run_id"]:
            continue
        if ev["kind"] == "run_started":
            start = ev
        if ev["kind"] in ("run_finished", "run_ended"):
            end = ev
            break
    got = []
    while True:  # the batch with the run's last tick follows its end event within one batch period
        got.append(decode(batches.get(timeout=5.0)))
        if got[-1][1] and got[-1][3][axes[0]]["t_s"][-1] >= end["t_s"]:
            break
    while not batches.empty():
        got.append(decode(batches.get()))
    got.sort(key=lambda b: b[0])
    contiguous = all(b[0] == a[0] + a[1] and not b[2] for a, b in zip(got[:-1], got[1:], strict=True))
    every_axis = all(list(b[3]) == axes for b in got)
    rms = {}
    for name in axes:
        t = np.concatenate([b[3][name]["t_s"] for b in got])
        e = np.concatenate([b[3][name]["error_nm"] for b in got])
        keep = (t >= start["t_s"] - 1e-12) & (t <= end["t_s"] + 1e-12) & np.isfinite(e)
        rms[name] = float(math.sqrt(float(np.mean(e[keep] ** 2))))
    ticks = int(((np.concatenate([b[3][axes[0]]["t_s"] for b in got]) >= start["t_s"] - 1e-12)
                 & (np.concatenate([b[3][axes[0]]["t_s"] for b in got]) <= end["t_s"] + 1e-12)).sum())
    print(json.dumps({"stage": stage, "axes": axes, "run_id": run["run_id"], "end": end["kind"], "ticks": ticks,
                      "planned_ticks": run["ticks"] + 1, "contiguous": contiguous, "every_axis": every_axis,
                      "rms_error_nm": rms, "piezod_imported": any(m.startswith("piezod") for m in sys.modules)}))
