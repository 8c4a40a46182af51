"""make bench: the Zenoh API under load — telemetry throughput and loss at 10 kHz, and the
end-to-end latency from a setpoint put by a client to the loop tick that applied it.

Baseline, measured in the same run: a plain Zenoh put → subscriber hop between two sessions on
loopback (what any setpoint pays before piezod sees it). Median and p99 (2 noisy cores).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from piezod.bus.session import open_session
from piezod.client import Client, concat
from piezod.config import DaemonConfig
from piezod.daemon import Daemon

SECONDS = 10.0


def zenoh_hop(port: int, n: int = 500) -> np.ndarray:
    a = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    b = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    lat = []
    got = threading.Event()

    def on(s):
        lat.append(time.time() - float(s.payload.to_bytes()))
        got.set()

    sub = b.declare_subscriber("bench/hop", on)
    pub = a.declare_publisher("bench/hop")
    time.sleep(0.5)
    for _ in range(n):
        got.clear()
        pub.put(repr(time.time()))
        got.wait(1.0)
        time.sleep(0.002)
    sub.undeclare()
    a.close()
    b.close()
    return np.array(lat) * 1e6


def main() -> None:
    port = 28400 + int(time.time()) % 500
    cfg = DaemonConfig.model_validate({"axis": "bench", "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]},
                                       "safety": {"max_error_nm": None, "stream_timeout_s": 1.0},
                                       "ring_seconds": 20})
    d = Daemon(cfg)
    d.start()
    th = threading.Thread(target=d.serve, daemon=True)
    th.start()
    try:
        with Client("bench", connect=[f"tcp/127.0.0.1:{port}"]) as c:
            batches = []
            arrive = []
            c.on_telemetry(lambda b: (batches.append(b), arrive.append(time.time())))
            time.sleep(0.5)
            c.stream()
            puts = []
            t_end = time.time() + SECONDS
            i = 0
            while time.time() < t_end:
                value = 10.0 + (i % 1000) * 0.01 + 1e-6 * i  # unique per put
                puts.append((value, time.time()))
                c.setpoint(value)
                i += 1
                time.sleep(0.01)
            time.sleep(0.3)
            c.hold()
        cols, seq = concat(batches)
    finally:
        d.stop_event.set()
        th.join(timeout=5)
    produced = int(seq[-1] - seq[0] + 1)
    lost = produced - seq.size
    dur = cols["t_s"][-1] - cols["t_s"][0]
    nbytes = sum(83 * b.n + 40 for b in batches)
    t0 = batches[0].t0_unix
    batch_lat = np.array([arr - (t0 + b["t_s"][-1]) for b, arr in zip(batches, arrive, strict=True)]) * 1e6
    sp = cols["setpoint_nm"]
    unix = t0 + cols["t_s"]
    lat = []
    for value, t_put in puts:
        hit = np.flatnonzero(sp == value)
        if hit.size:
            lat.append(unix[hit[0]] - t_put)
    lat = np.array(lat) * 1e6
    hop = zenoh_hop(port + 1)
    print(f"bench_bus: a 10 kHz daemon streaming for {SECONDS:g} s; telemetry batches of 20 ms")
    print(f"  telemetry: {seq.size} samples in {len(batches)} batches over {dur:.2f} s = "
          f"{seq.size / dur:,.0f} samples/s, {nbytes / dur / 1e6:.2f} MB/s; lost {lost} of {produced} (sequence gaps)")
    print(f"  telemetry age at arrival (last sample of a batch): p50 {np.percentile(batch_lat, 50) / 1e3:.1f} ms, "
          f"p99 {np.percentile(batch_lat, 99) / 1e3:.1f} ms")
    print(f"  setpoint put -> applying tick: {lat.size} of {len(puts)} setpoints seen; "
          f"p50 {np.percentile(lat, 50):.0f} us, p99 {np.percentile(lat, 99):.0f} us, max {lat.max():.0f} us")
    print(f"  baseline, plain Zenoh put -> subscriber on loopback: p50 {np.percentile(hop, 50):.0f} us, "
          f"p99 {np.percentile(hop, 99):.0f} us; setpoint path / baseline (p50): "
          f"{np.percentile(lat, 50) / np.percentile(hop, 50):.2f}x")
    print(f"  goal: zero lost samples at 10 kHz: {'met' if lost == 0 else 'NOT met'}")


if __name__ == "__main__":
    main()
