"""make bench: the cost of recording runs to Rerun, and whether it disturbs the loop.

1. The run logger's cost per sample: RunRecorder.write (send_columns of the 8 entities) over 10 s
   of 10 kHz samples in the logger's 0.5 s batches, against encoding the same samples as
   telemetry batches (the other consumer of the ring), timed in the same run. Median of 5.
2. The daemon at 10 kHz running a 10 s trapezoid with run logging on and off: missed deadlines
   and p99 lateness (normal priority; the loop runs in its own process, the logger in the daemon's).
"""

from __future__ import annotations

import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from piezod.bus import telemetry
from piezod.config import DaemonConfig
from piezod.daemon import Daemon
from piezod.runlog.recorder import RunRecorder
from piezod.runtime.ring import COLUMNS

N = 100_000
BATCH = 5_000  # what the run logger sends at 10 kHz (a pass every 0.5 s)


def columns(rng) -> dict:
    t = np.arange(N) * 1e-4
    c = {name: rng.standard_normal(N) for name in COLUMNS}
    c["t_s"] = t
    c["measured_at_s"] = t - 2e-5
    c["error_nm"] = rng.standard_normal(N)
    c["voltage_rate_v_per_s"] = rng.standard_normal(N)
    c["position_nm"][::997] = np.nan
    return c


def time_recorder(cols, path) -> float:
    rec = RunRecorder(path, "bench", "x", {"profile": "lab-plate"}, 0.0)
    t0 = time.perf_counter()
    for a in range(0, N, BATCH):
        rec.write({k: v[a:a + BATCH] for k, v in cols.items()})
    rec.flush()
    dt = time.perf_counter() - t0
    rec.close()
    return dt / N * 1e6


def time_telemetry(cols) -> float:
    t0 = time.perf_counter()
    for a in range(0, N, BATCH):
        telemetry.encode(a, 1e-4, 0.0, {k: v[a:a + BATCH] for k, v in cols.items()})
    return (time.perf_counter() - t0) / N * 1e6


def loop_with_logging(enabled: bool, port: int, runs_dir: str) -> dict:
    cfg = DaemonConfig.model_validate({"axis": "benchlog", "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]},
                                       "runs_dir": runs_dir, "rerun": {"enabled": enabled},
                                       "safety": {"max_error_nm": None}, "ring_seconds": 15})
    d = Daemon(cfg)
    d.start()
    th = threading.Thread(target=d.serve, daemon=True)
    th.start()
    try:
        link = d.link.daemon
        d.submit_run({"kind": "trapezoid", "duration_s": 10.5})
        time.sleep(0.3)
        s0, m0 = link.sample_seq(), link.get("missed")
        time.sleep(10.0)
        s1, m1 = link.sample_seq(), link.get("missed")
        late = link.rows(s0, s1)[:, COLUMNS.index("lateness_us")]
        cost = d.logger.cost_us_per_sample() if d.logger else None
    finally:
        d.stop_event.set()
        th.join(timeout=10)
    return {"ticks": s1 - s0, "missed": int(m1 - m0), "p99": float(np.percentile(late, 99)), "cost": cost}


def main() -> None:
    rng = np.random.default_rng(7)
    cols = columns(rng)
    with tempfile.TemporaryDirectory() as tmp:
        rec = [time_recorder(cols, Path(tmp) / f"r{i}.rrd") for i in range(5)]
        tel = [time_telemetry(cols) for _ in range(5)]
        size = (Path(tmp) / "r0.rrd").stat().st_size
        r, b = statistics.median(rec), statistics.median(tel)
        print(f"bench_runlog: {N} samples in {BATCH}-sample batches, median of 5")
        print(f"  RunRecorder.write: {r:.2f} us/sample ({size / N:.0f} bytes/sample on disk); "
              f"telemetry encode (baseline): {b:.2f} us/sample; ratio {r / b:.1f}x; "
              f"goal <= 2 us: {'met' if r <= 2 else 'NOT met'}")
        port = 29400 + int(time.time()) % 500
        on = loop_with_logging(True, port, tmp)
        off = loop_with_logging(False, port + 1, tmp)
    print("  10 kHz daemon, 10 s of a trapezoid:")
    for name, x in (("logging on ", on), ("logging off", off)):
        extra = f", logger {x['cost']:.2f} us/sample in the daemon" if x["cost"] else ""
        print(f"    {name}: {x['ticks']} ticks, {x['missed']} missed, p99 lateness {x['p99']:.1f} us{extra}")
    print(f"  missed with / without logging: {on['missed']} / {off['missed']} "
          f"({'no' if on['missed'] <= max(off['missed'] * 1.5, off['missed'] + 20) else 'a'} difference beyond "
          "this VM's run-to-run noise)")


if __name__ == "__main__":
    main()
