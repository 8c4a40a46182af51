"""make bench: is the loop's core the machine's own? The real-time clock alone (bench_rt's: empty
ticks, its own process, pinned to the last CPU, spinning the whole period as bench_servo's
dedicated core) beside a load pinned to another CPU, which wakes N times a second and spins W µs.

On a machine whose cores are its own the load costs the clock nothing. On a VM whose vCPUs share
host cores it can cost the clock the load's own time: the test VM of 2026-12-24 missed 9.8 % of a
20 kHz clock's deadlines beside 10 % of the other CPU in 1 ms bursts, with the hypervisor's steal
counter at zero (README, "Where the host stalls come from"). There, every millisecond the
daemon's threads run on CPU 0 is a millisecond the loop on CPU 1 does not, and bench_servo's
floor (the clock alone, the other CPU idle) is not what the loop can reach with a daemon beside it.

Cases, in interleaved 4 s windows that rotate from round to round: the other CPU idle; 10 % of
it in bursts of 10 µs, 40 µs (under the period: lateness, no misses), 100 µs, 1 ms, 10 ms. Per
case, medians over the rounds: missed %, missed by class (overrun / late wake / host stall,
docs/daemon.md#missed-deadlines), p99 lateness of the ticks that ran, and the steal time on the
clock's CPU [ms/s]. ``--json``: one object, per case those figures and ``ratio_to_idle``.
2 noisy cores: medians, nothing asserted.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_servo import CPU, clock_alone  # noqa: E402

CASES = {  # name: (wakes a second, spin per wake [µs]); 10 % of the other CPU but the first
    "other CPU idle": (0, 0),
    "10 % in 10 us bursts": (10_000, 10),
    "10 % in 40 us bursts": (2_500, 40),
    "10 % in 100 us bursts": (1_000, 100),
    "10 % in 1 ms bursts": (100, 1_000),
    "10 % in 10 ms bursts": (10, 10_000),
}


def _load(cpu: int, wakes_per_s: int, spin_us: int, stop, parent: int) -> None:
    from piezod.runtime import rt

    rt.set_parent_death_signal(signal.SIGKILL, parent)  # ends with the bench, however the bench ends
    os.sched_setaffinity(0, {cpu})
    period = 1.0 / wakes_per_s
    due = time.perf_counter()
    while not stop.is_set():
        due += period
        end = time.perf_counter() + spin_us * 1e-6
        while time.perf_counter() < end:
            pass
        rest = due - time.perf_counter()
        if rest > 0:
            time.sleep(rest)


def window(rate_hz: float, seconds: float, other: int, wakes_per_s: int, spin_us: int) -> dict:
    """One window of bench_servo's clock alone (its figures and steal), the load running beside it."""
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    load = None
    if wakes_per_s:
        load = ctx.Process(target=_load, args=(other, wakes_per_s, spin_us, stop, os.getpid()), daemon=True)
        load.start()
    try:
        return clock_alone(rate_hz, seconds)
    finally:
        stop.set()
        if load is not None:
            load.join(timeout=5)
            if load.is_alive():
                load.kill()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=20_000.0, help="the clock's rate [Hz]")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--window", type=float, default=4.0, help="seconds per window")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    others = sorted(set(os.sched_getaffinity(0)) - {CPU})
    if not others:
        sys.exit(f"bench_host: needs a CPU besides the clock's CPU {CPU}")
    other = others[0]
    os.sched_setaffinity(0, set(others))  # this process stays off the clock's CPU
    names = list(CASES)
    rounds: list[dict[str, dict]] = []
    for r in range(args.rounds):
        got = {}
        for name in names[r % len(names):] + names[:r % len(names)]:
            got[name] = window(args.rate, args.window, other, *CASES[name])
        rounds.append(got)
    out: dict[str, dict] = {}
    for name in names:
        rows = [g[name] for g in rounds]
        idle = [g["other CPU idle"]["missed_pct"] for g in rounds]
        ratios = [x["missed_pct"] / i for x, i in zip(rows, idle, strict=True) if i > 0]
        out[name] = {"missed_pct": statistics.median(x["missed_pct"] for x in rows),
                     "missed_pct_rounds": [x["missed_pct"] for x in rows],
                     "classes": {c: statistics.median(x["classes"][c] for x in rows) for c in rows[0]["classes"]},
                     "p99_us": statistics.median(x["p99_us"] for x in rows),
                     "steal_ms_per_s": statistics.median(x["steal_ms_per_s"] for x in rows),
                     "ratio_to_idle": statistics.median(ratios) if ratios else None}
    if args.json:
        print(json.dumps({"rate_hz": args.rate, "cpu": CPU, "other_cpu": other, "rounds": args.rounds,
                          "window_s": args.window, "cases": out}, indent=1))
        return
    print(f"bench_host: the clock alone at {args.rate:g} Hz on CPU {CPU} (spinning), a load on CPU {other}; "
          f"{args.rounds} rounds x {args.window:g} s windows, interleaved; medians")
    print(f"  {'load on the other CPU':<24}{'missed %':>10}{'vs idle':>9}{'p99 us':>8}{'steal':>7}"
          "  missed by class (overrun / late wake / host stall)")
    for name, s in out.items():
        vs = f"{s['ratio_to_idle']:.1f}x" if s["ratio_to_idle"] is not None else "n/a"
        print(f"  {name:<24}{s['missed_pct']:>10.4f}{vs:>9}{s['p99_us']:>8.1f}{s['steal_ms_per_s']:>7.1f}  "
              + " / ".join(f"{v:g}" for v in s["classes"].values()))
    print("  steal: the hypervisor's steal time on the clock's CPU [ms/s] (/proc/stat, 10 ms resolution). "
          "Misses that grow with the bursts' length (they cover the period or not) at a fixed 10 %: "
          "the two CPUs share a core's time.")


if __name__ == "__main__":
    main()
