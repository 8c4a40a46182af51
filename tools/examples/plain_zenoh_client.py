"""A piezod client written from docs/protocol.md alone, with nothing but eclipse-zenoh.

    python plain_zenoh_client.py [ENDPOINT]    # default tcp/127.0.0.1:7447

Finds the daemons by their liveliness tokens, reads each one's status, starts a square run on the
first one and waits for its run_finished event, checking the telemetry's sequence numbers.
Prints one JSON line with what it saw. It uses no piezod code: the protocol is the contract.
"""

import json
import queue
import struct
import sys

import zenoh

ENDPOINT = sys.argv[1] if len(sys.argv) > 1 else "tcp/127.0.0.1:7447"

conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([ENDPOINT]))

with zenoh.open(conf) as session:
    axes = [str(r.ok.key_expr).split("/")[1] for r in session.liveliness().get("piezod/*/alive", timeout=5.0)
            if r.ok is not None]
    axis = axes[0]

    def query(leaf, doc=None):
        payload = None if doc is None else json.dumps({"schema": 1, **doc})
        for reply in session.get(f"piezod/{axis}/{leaf}", payload=payload, timeout=5.0):
            sample = reply.ok if reply.ok is not None else reply.err
            return json.loads(sample.payload.to_bytes())

    status = query("status")
    events = queue.Queue()
    batches = queue.Queue()
    ev_sub = session.declare_subscriber(f"piezod/{axis}/events", lambda s: events.put(json.loads(s.payload.to_bytes())))
    tm_sub = session.declare_subscriber(f"piezod/{axis}/telemetry", lambda s: batches.put(s.payload.to_bytes()))
    batches.get(timeout=10.0)  # telemetry flows: the subscription is live
    run = query("run", {"trajectory": {"kind": "square", "duration_s": 0.05}})
    while True:
        ev = events.get(timeout=30.0)
        if ev.get("run_id") == run["run_id"] and ev["kind"] in ("run_finished", "run_ended"):
            break
    header = struct.Struct("<4sHHQIIdd")
    seqs = []
    while not batches.empty():
        magic, schema, flags, first_seq, n, _, dt_s, t0 = header.unpack_from(batches.get())
        assert magic == b"PZT1" and schema == 1
        seqs.append((first_seq, n))
    contiguous = all(b[0] == a[0] + a[1] for a, b in zip(seqs[:-1], seqs[1:], strict=True))
    print(json.dumps({"axes": axes, "state": status["state"], "run_id": run["run_id"], "end": ev["kind"],
                      "batches": len(seqs), "contiguous": contiguous, "piezod_imported": "piezod" in sys.modules}))
