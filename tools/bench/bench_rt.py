"""make bench: the real-time loop — the daemon's loop process under its real-time clock, sim
driver, FL controller, a trajectory running — at 1 kHz and 10 kHz.

Figures from the loop's own sample ring (every tick's lateness against its absolute deadline)
and counters: p50 / p99 / max lateness, missed deadlines (ticks skipped because one ran more than a
period late), and the loop process's CPU share. The baseline, measured in the same run, is the same
loop at normal priority (sleep-then-spin, unpinned). Then two real-time configurations, each for the
full window: SCHED_FIFO priority 80 pinned to CPU 1 with memory locked, sleeping until 60 µs before
each deadline (what tools/systemd/piezod@.service grants; the best measured on bare metal,
docs/science.md#timing-on-the-development-vm), and a dedicated core: pinned to CPU 1 at normal
priority, spinning the whole period (SCHED_FIFO cannot spin: RT throttling stalls it 50 ms a
second). Last, the real-time clock alone with empty ticks under each real-time configuration: the
floor this machine allows. Telemetry and run logging run in the daemon's process once they exist.
"""

from __future__ import annotations

import argparse
import os
import threading
import time

import numpy as np

from piezod.config import DaemonConfig
from piezod.daemon import Daemon
from piezod.runtime.ring import COLUMNS

LATE = COLUMNS.index("lateness_us")
CLASSES = ("overrun", "late_wake", "host_stall")  # piezod.runtime.clock: why each missed deadline was missed
TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


CONFIGS = {
    "normal priority (baseline)": {},
    "SCHED_FIFO 80, CPU 1, mlock": {"priority": 80, "cpu": 1, "lock_memory": True},
    "dedicated CPU 1, spin": {"cpu": 1, "lock_memory": True, "spin_us": 10_000},
}


def measure(rate_hz: float, seconds: float, realtime: dict, port: int) -> dict:
    cfg = DaemonConfig.model_validate({
        "axis": f"bench{port}", "rate_hz": rate_hz, "ring_seconds": seconds + 5,
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]},
        "realtime": realtime,
        "safety": {"max_error_nm": None},
    })
    d = Daemon(cfg)
    d.start()
    th = threading.Thread(target=d.serve, daemon=True)
    th.start()
    try:
        d.submit_run({"kind": "trapezoid", "duration_s": seconds + 10})
        time.sleep(1.0)  # let the run settle in, then measure a window of `seconds`
        link = d.link.daemon
        pid = int(link.get("pid"))
        seq0, missed0, cpu0, t0 = link.sample_seq(), link.get("missed"), cpu_s(pid), time.monotonic()
        cls0 = [link.get(f"missed_{c}") for c in CLASSES]
        time.sleep(seconds)
        seq1, missed1, cpu1, t1 = link.sample_seq(), link.get("missed"), cpu_s(pid), time.monotonic()
        cls1 = [link.get(f"missed_{c}") for c in CLASSES]
        late = link.rows(seq0, seq1)[:, LATE]
    finally:
        d.stop_event.set()
        th.join(timeout=5)
    ticks = seq1 - seq0
    missed = missed1 - missed0
    return {"ticks": ticks, "missed": int(missed), "missed_pct": 100 * missed / max(1, ticks + missed),
            "p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)), "max": float(late.max()),
            "cpu_pct": 100 * (cpu1 - cpu0) / (t1 - t0),
            "classes": [int(b - a) for a, b in zip(cls0, cls1, strict=True)]}


def _clock_only(rate_hz: float, seconds: float, realtime: dict, out, parent: int) -> None:
    import signal

    from piezod.runtime import rt
    from piezod.runtime.clock import RealTimeClock

    rt.set_parent_death_signal(signal.SIGKILL, parent)  # ends with the bench, however the bench ends
    rt.apply(realtime.get("priority", 0), realtime.get("cpu"), realtime.get("lock_memory", False))
    clock = RealTimeClock(1.0 / rate_hz, realtime.get("spin_us", 60.0))
    n = int(seconds * rate_hz)
    late = np.empty(n)
    for i in range(n):
        clock.wait()
        late[i] = clock.lateness_s * 1e6
    out.put((late, clock.missed, [clock.missed_overrun, clock.missed_late_wake, clock.missed_host_stall]))


def clock_floor(rate_hz: float, seconds: float, realtime: dict) -> dict:
    """The real-time clock alone, empty ticks, in its own process: what this machine allows."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_clock_only, args=(rate_hz, seconds, realtime, q, os.getpid()))
    p.start()
    late, missed, classes = q.get()
    p.join()
    return {"ticks": late.size, "missed": int(missed), "missed_pct": 100 * missed / (late.size + missed),
            "p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)), "max": float(late.max()),
            "cpu_pct": float("nan"), "classes": classes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=30.0, help="measured window per goal run")
    ap.add_argument("--baseline-seconds", type=float, default=10.0)
    ap.add_argument("--json", action="store_true",
                    help="the servo figures (bench_servo.py: 10 and 20 kHz, dedicated core, interleaved A/B) as JSON")
    args = ap.parse_args()
    if args.json:  # one object keyed by rate, each with ratio_to_floor and p99_us (bench_servo.py's docstring)
        import bench_servo

        bench_servo.main(["--json"])
        return
    print(f"bench_rt: the daemon's loop process, sim + FL running a trapezoid; {args.seconds:g} s windows "
          f"(baseline {args.baseline_seconds:g} s)")
    print(f"{'rate':>7} {'configuration':<34}{'ticks':>9}{'missed':>8}{'missed %':>10}{'p50 us':>8}{'p99 us':>8}"
          f"{'max us':>9}{'CPU %':>7}  missed by class: overrun / late wake / host stall")
    port = 27400 + os.getpid() % 1000
    for rate in (1_000.0, 10_000.0):
        results = {}
        for name, rt in CONFIGS.items():
            secs = args.baseline_seconds if not rt else args.seconds
            results[name] = r = measure(rate, secs, rt, port)
            port += 1
            print(f"{rate:>7g} {name:<34}{r['ticks']:>9}{r['missed']:>8}{r['missed_pct']:>10.4f}{r['p50']:>8.2f}"
                  f"{r['p99']:>8.1f}{r['max']:>9.1f}{r['cpu_pct']:>7.1f}  {' / '.join(map(str, r['classes']))}",
                  flush=True)
        for name in list(CONFIGS)[1:]:
            r = clock_floor(rate, args.baseline_seconds, CONFIGS[name])
            print(f"{rate:>7g} {'  clock alone, ' + name.split(',')[0]:<34}{r['ticks']:>9}{r['missed']:>8}"
                  f"{r['missed_pct']:>10.4f}{r['p50']:>8.2f}{r['p99']:>8.1f}{r['max']:>9.1f}{'':>7}  "
                  f"{' / '.join(map(str, r['classes']))}", flush=True)
        base = results["normal priority (baseline)"]
        for name in list(CONFIGS)[1:]:
            r = results[name]
            if rate == 10_000.0:
                ok = r["missed_pct"] <= 0.01 and r["p99"] <= 50
                verdict = f"missed <= 0.01 % and p99 <= 50 us: {'met' if ok else 'NOT met'}"
            else:
                verdict = f"none missed: {'met' if r['missed'] == 0 else 'NOT met'}"
            print(f"        {name}: goal {verdict}; p99 {r['p99'] / max(base['p99'], 1e-9):.2f}x the baseline's")


if __name__ == "__main__":
    main()
