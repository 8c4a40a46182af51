"""make bench: the servo loop against the machine's floor, A/B in interleaved windows — at 10 kHz
and 20 kHz, on a dedicated core (the loop pinned to the last CPU at normal priority, spinning the
whole period; every thread of the daemon kept off it).

Per rate, ROUNDS rounds; in each round, one WINDOW_S window of each case, in an order that rotates
from round to round:

* ``clock alone``: the real-time clock with empty ticks in its own process on that core — the floor;
* ``loop, all on``: the daemon's loop (sim + FL running a trapezoid), run logging to Rerun on and a
  telemetry subscriber connected;
* ``logging off``: the same without run logging;
* ``no subscriber``: the same with logging on and nothing subscribed to telemetry.

Figures: missed deadlines per window and by class (overrun / late wake / host stall, docs/daemon.md
#missed-deadlines), p50/p99/max lateness of the ticks that ran; medians over the rounds, and the
ratio of each case's missed-deadline rate to the clock alone's in the same round (median of the
per-round ratios). ``--json``: one object keyed by rate ("10000", "20000"), each with
``ratio_to_floor`` and ``p99_us`` of ``loop, all on`` and the rest of the figures.
2 noisy cores: medians, nothing asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import threading
import time

import numpy as np

from piezod.client import Client
from piezod.config import DaemonConfig
from piezod.daemon import Daemon
from piezod.runtime.ring import COLUMNS

LATE = COLUMNS.index("lateness_us")
CLASSES = ("overrun", "late_wake", "host_stall")
CASES = ("clock alone", "loop, all on", "logging off", "no subscriber")
CPU = max(os.sched_getaffinity(0))
REALTIME = {"cpu": CPU, "lock_memory": True, "spin_us": 10_000}  # a dedicated core: spin the whole period
SETTLE_S = 1.0


def clock_alone(rate_hz: float, seconds: float) -> dict:
    """The floor: bench_rt's clock alone (empty ticks, its own process) on the dedicated core."""
    from bench_rt import clock_floor

    r = clock_floor(rate_hz, seconds, REALTIME)
    return {"ticks": r["ticks"], "missed": r["missed"], "missed_pct": r["missed_pct"],
            "classes": dict(zip(CLASSES, map(int, r["classes"]), strict=True)),
            "p50_us": r["p50"], "p99_us": r["p99"], "max_us": r["max"], "seconds": seconds}


def figures(late: np.ndarray, ticks: int, missed: int, classes: list[int], seconds: float) -> dict:
    return {"ticks": int(ticks), "missed": int(missed), "missed_pct": 100.0 * missed / max(1, ticks + missed),
            "classes": dict(zip(CLASSES, map(int, classes), strict=True)),
            "p50_us": float(np.percentile(late, 50)), "p99_us": float(np.percentile(late, 99)),
            "max_us": float(late.max()), "seconds": seconds}


def loop_window(rate_hz: float, seconds: float, logging: bool, subscriber: bool, port: int, runs_dir: str) -> dict:
    cfg = DaemonConfig.model_validate({
        "axis": f"servo{port}", "rate_hz": rate_hz, "ring_seconds": seconds + 10,
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]}, "runs_dir": runs_dir,
        "realtime": REALTIME, "rerun": {"enabled": logging},
        "safety": {"max_error_nm": None, "max_gap_s": 5.0}, "supervision": {"loop_dead_s": 10.0},
    })
    d = Daemon(cfg)
    d.start()
    th = threading.Thread(target=d.serve, daemon=True)
    th.start()
    client = None
    try:
        if subscriber:
            client = Client(cfg.axis, connect=[f"tcp/127.0.0.1:{port}"])
            client.on_telemetry(lambda b: None)
        d.submit_run({"kind": "trapezoid", "duration_s": seconds + SETTLE_S + 5})
        time.sleep(SETTLE_S)
        link = d.link.daemon
        seq0, missed0 = link.sample_seq(), link.get("missed")
        cls0 = [link.get(f"missed_{c}") for c in CLASSES]
        time.sleep(seconds)
        seq1, missed1 = link.sample_seq(), link.get("missed")
        cls1 = [link.get(f"missed_{c}") for c in CLASSES]
        late = link.rows(seq0, seq1)[:, LATE]
    finally:
        if client is not None:
            client.close()
        d.stop_event.set()
        th.join(timeout=10)
    return figures(late, seq1 - seq0, missed1 - missed0, [b - a for a, b in zip(cls0, cls1, strict=True)], seconds)


def med(xs) -> float:
    xs = list(xs)
    return statistics.median(xs) if xs else float("nan")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--window", type=float, default=4.0, help="seconds per window")
    ap.add_argument("--rates", default="10000,20000")
    ap.add_argument("--json", action="store_true", help="one JSON object keyed by rate")
    args = ap.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",")]
    port = 29400 + os.getpid() % 500
    out: dict[str, dict] = {}
    runs_dir = tempfile.mkdtemp(prefix="bench-servo-")
    for rate in rates:
        rounds: list[dict[str, dict]] = []
        for r in range(args.rounds):
            order = CASES[r % len(CASES):] + CASES[:r % len(CASES)]
            got = {}
            for case in order:
                if case == "clock alone":
                    got[case] = clock_alone(rate, args.window)
                else:
                    got[case] = loop_window(rate, args.window, logging=case != "logging off",
                                            subscriber=case != "no subscriber", port=port, runs_dir=runs_dir)
                    port += 1
            rounds.append(got)
        summary = {}
        for case in CASES:
            rows = [g[case] for g in rounds]
            floor = [g["clock alone"]["missed_pct"] for g in rounds]
            ratios = [row["missed_pct"] / f for row, f in zip(rows, floor, strict=True) if f > 0]
            summary[case] = {
                "missed_pct": med(x["missed_pct"] for x in rows), "missed": [x["missed"] for x in rows],
                "classes": {c: med(x["classes"][c] for x in rows) for c in CLASSES},
                "p50_us": med(x["p50_us"] for x in rows), "p99_us": med(x["p99_us"] for x in rows),
                "max_us": med(x["max_us"] for x in rows),
                "ratio_to_floor": med(ratios) if ratios else (0.0 if all(x["missed"] == 0 for x in rows) else None),
            }
        on = summary["loop, all on"]
        logging_ratio = [a["missed_pct"] / b["missed_pct"] for a, b in
                         zip((g["loop, all on"] for g in rounds), (g["logging off"] for g in rounds), strict=True)
                         if b["missed_pct"] > 0]
        out[str(int(rate))] = {"ratio_to_floor": on["ratio_to_floor"], "p99_us": on["p99_us"],
                               "logging_on_vs_off": med(logging_ratio) if logging_ratio else None,
                               "cpu": CPU, "rounds": args.rounds, "window_s": args.window, "cases": summary}
        if not args.json:
            print(f"bench_servo: {rate:g} Hz, dedicated CPU {CPU} (spinning), {args.rounds} rounds x "
                  f"{args.window:g} s windows per case, interleaved; medians over rounds")
            print(f"  {'case':<15}{'missed %':>10}{'vs floor':>10}{'p50 us':>8}{'p99 us':>8}{'max us':>8}"
                  "  missed by class (overrun / late wake / host stall), missed per round")
            for case, s in summary.items():
                ratio = s["ratio_to_floor"]
                vs = f"{ratio:.2f}x" if ratio is not None else "n/a"
                by_class = " / ".join(f"{s['classes'][c]:g}" for c in CLASSES)
                print(f"  {case:<15}{s['missed_pct']:>10.4f}{vs:>10}{s['p50_us']:>8.2f}{s['p99_us']:>8.1f}"
                      f"{s['max_us']:>8.1f}  {by_class}   {s['missed']}")
            lr = out[str(int(rate))]["logging_on_vs_off"]
            print(f"  logging on vs off (per round, median): {lr:.2f}x" if lr is not None else
                  "  logging on vs off: no misses either way", flush=True)
    shutil.rmtree(runs_dir, ignore_errors=True)
    if args.json:
        print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
