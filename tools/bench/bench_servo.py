"""make bench: the servo loop against the machine's floor, A/B in interleaved windows — at 10 kHz
and 20 kHz, on a dedicated core (the loop pinned to the last CPU at normal priority, spinning the
whole period; every thread of the daemon, the subscriber and this bench kept off it).

Per rate, ROUNDS rounds; in each round, one WINDOW_S window of each case, in an order that rotates
from round to round:

* ``clock alone``: the real-time clock with empty ticks in its own process on that core — the floor;
* ``loop, all on``: the daemon's loop (sim + FL running a trapezoid), run logging to Rerun on and a
  telemetry subscriber connected;
* ``logging off``: the same without run logging;
* ``no subscriber``: the same with logging on and nothing subscribed to telemetry.

Tracking (per rate, after the windows): TRACK_ROUNDS runs of the trapezoid for TRACK_S in the daemon
(all on, the same core), against the same trajectory in lockstep on the same sim (no deadline
can be missed there): the run's RMS error from the run index (``metrics.rms_error_nm``, from
20 ms on), the ratio to lockstep, the ticks missed in the run, and the error peaks of the
sample right after a missed tick — the worst after a single missed tick with no other gap in the
ISOLATED_TICKS before it (shown: its tick, the reference's motion there, the samples after it),
the worst after any gap, with the gap — next to the worst peak of any other sample.

Figures: missed deadlines per window and by class (overrun / late wake / host stall, docs/daemon.md
#missed-deadlines), p50/p99/max lateness of the ticks that ran; medians over the rounds, and the
ratio of each case's missed-deadline rate to the clock alone's in the same round (median of the
per-round ratios); beside them the time the host-stall deadlines span and the hypervisor's steal
time over the same window (/proc/stat: the time a VM's vCPU had work and the host ran something
else; zero on bare metal) on the loop's CPU and on the others — on a VM the two match when the
loop's vCPU was taken away (docs/daemon.md#missed-deadlines). ``--axes 3``: the daemon a stage of
three sim axes (x, y, z), the trapezoid on each. ``--json``: one object keyed by rate ("10000",
"20000", "50000"), each with ``ratio_to_floor`` and ``p99_us`` of ``loop, all on`` and the rest of
the figures.
2 noisy cores: medians, nothing asserted.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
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
TRACK_S = 4.0
TRACK_ROUNDS = 3
ISOLATED_TICKS = 20
POS, SP, TICK = COLUMNS.index("position_nm"), COLUMNS.index("setpoint_nm"), COLUMNS.index("tick")
RUN_COL = COLUMNS.index("run")
TRAPEZOID = {"kind": "trapezoid"}
AXIS_NAMES = ("x", "y", "z")
AXES = 1  # --axes: a stage of this many sim axes (x, y, z), the same trapezoid on each


def spec(one: dict) -> dict:
    """A run's spec: ``one`` for a single axis, or the same on every axis of the stage."""
    return one if AXES == 1 else {"axes": {a: dict(one) for a in AXIS_NAMES[:AXES]}}


def clock_alone(rate_hz: float, seconds: float) -> dict:
    """The floor: bench_rt's clock alone (empty ticks, its own process) on the dedicated core."""
    from bench_rt import clock_floor

    t0, st0 = time.monotonic(), steal_s()  # over the call: the clock's process start-up included
    r = clock_floor(rate_hz, seconds, REALTIME)
    return {"ticks": r["ticks"], "missed": r["missed"], "missed_pct": r["missed_pct"],
            "classes": dict(zip(CLASSES, map(int, r["classes"]), strict=True)),
            "p50_us": r["p50"], "p99_us": r["p99"], "max_us": r["max"], "seconds": seconds,
            **stolen(st0, time.monotonic() - t0)}


USER_HZ = os.sysconf("SC_CLK_TCK")


def steal_s() -> dict[int, float]:
    """Each CPU's steal time so far [s] (/proc/stat's 8th field: the time the hypervisor ran
    something else while this vCPU had work; 0 on bare metal, in USER_HZ ticks of 10 ms)."""
    out = {}
    with open("/proc/stat") as fh:
        for line in fh:
            name, *vals = line.split()
            if name.startswith("cpu") and name[3:].isdigit() and len(vals) >= 8:
                out[int(name[3:])] = int(vals[7]) / USER_HZ
    return out


def stolen(before: dict[int, float], seconds: float) -> dict:
    """The steal on the loop's CPU and on the others since ``before``, as ms per second."""
    now = steal_s()
    loop = now.get(CPU, 0.0) - before.get(CPU, 0.0)
    rest = sum(v - before.get(c, 0.0) for c, v in now.items() if c != CPU)
    return {"steal_ms_per_s": 1e3 * loop / seconds, "steal_others_ms_per_s": 1e3 * rest / seconds}


def figures(late: np.ndarray, ticks: int, missed: int, classes: list[int], seconds: float) -> dict:
    return {"ticks": int(ticks), "missed": int(missed), "missed_pct": 100.0 * missed / max(1, ticks + missed),
            "classes": dict(zip(CLASSES, map(int, classes), strict=True)),
            "p50_us": float(np.percentile(late, 50)), "p99_us": float(np.percentile(late, 99)),
            "max_us": float(late.max()), "seconds": seconds}


@contextlib.contextmanager
def serving(name: str, rate_hz: float, seconds: float, port: int, runs_dir: str, logging: bool = True,
            subscriber: bool = True):
    """A daemon on the dedicated core serving in this process (and a telemetry subscriber): the daemon."""
    who = {"axis": f"{name}{port}"} if AXES == 1 else {
        "stage": f"{name}{port}", "driver": "sim", "axes": {a: {"driver_config": {"sensor": {"seed": i + 1}}}
                                                         for i, a in enumerate(AXIS_NAMES[:AXES])}}
    cfg = DaemonConfig.model_validate({
        **who, "rate_hz": rate_hz, "ring_seconds": seconds + 10,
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
        yield d
    finally:
        if client is not None:
            client.close()
        d.stop_event.set()
        th.join(timeout=10)


def loop_window(rate_hz: float, seconds: float, logging: bool, subscriber: bool, port: int, runs_dir: str) -> dict:
    with serving("servo", rate_hz, seconds, port, runs_dir, logging, subscriber) as d:
        d.submit_run(spec({"kind": "trapezoid", "duration_s": seconds + SETTLE_S + 5}))
        time.sleep(SETTLE_S)
        link = d.link.daemon
        seq0, missed0 = link.sample_seq(), link.get("missed")
        cls0 = [link.get(f"missed_{c}") for c in CLASSES]
        st0 = steal_s()
        time.sleep(seconds)
        steal = stolen(st0, seconds)
        seq1, missed1 = link.sample_seq(), link.get("missed")
        cls1 = [link.get(f"missed_{c}") for c in CLASSES]
        late = link.rows(seq0, seq1)[:, LATE]
    return {**figures(late, seq1 - seq0, missed1 - missed0, [b - a for a, b in zip(cls0, cls1, strict=True)],
                      seconds), **steal}


def lockstep_rms(rate_hz: float, seconds: float) -> float:
    """The same trapezoid in lockstep on the daemon's sim (its default config): RMS from 20 ms on."""
    from piezod.control import make_controller
    from piezod.control.trajectory import from_spec
    from piezod.model.profile import load_profile
    from piezod.runtime.lockstep import run_lockstep
    from piezod.testing import started
    from piezod_sim import SimDriver

    profile = load_profile("lab-plate")
    c = run_lockstep(started(SimDriver(), {}), make_controller("fl", profile, 1 / rate_hz),
                     from_spec({**TRAPEZOID, "duration_s": seconds}), profile, rate_hz).columns
    m = c["t_s"] >= 0.02
    return float(np.sqrt(np.mean((c["position_nm"][m] - c["setpoint_nm"][m]) ** 2)))


def tracking_run(rate_hz: float, seconds: float, port: int, runs_dir: str) -> dict:
    """One trapezoid run in the daemon (logging on, a subscriber): its index metrics and what the
    missed ticks did to the samples right after them."""
    from piezod.runs import runs

    with serving("track", rate_hz, seconds, port, runs_dir) as d:
        link = d.link.daemon
        seq0 = link.sample_seq()
        run_id = d.submit_run({**TRAPEZOID, "duration_s": seconds})["run_id"]
        deadline = time.monotonic() + seconds + 30
        entry = None
        while time.monotonic() < deadline:  # a bench may poll: the run, then its figures in the index
            got = [r for r in runs(d.cfg.axis, runs_dir) if r.get("run_id") == run_id and r.get("metrics")]
            if got:
                entry = got[0]
                break
            time.sleep(0.2)
        rows = link.rows(seq0, link.sample_seq())
    if entry is None:
        raise RuntimeError(f"bench_servo: run {run_id} has no figures in the index after {seconds + 30:g} s")
    run_num = rows[:, RUN_COL].max()
    rows = rows[rows[:, RUN_COL] == run_num]
    ticks = rows[:, TICK]
    err = np.abs(rows[:, POS] - rows[:, SP])
    t = (ticks - ticks[0]) / rate_hz
    gaps = np.diff(ticks)  # 1: no tick missed before the next sample
    after = np.nonzero(gaps > 1)[0] + 1  # samples right after missed ticks
    settled = t >= 0.02
    # a single missed tick on its own: no other gap in the ISOLATED_TICKS before it (the error then
    # is that one tick's alone), and the run settled
    prev_end = np.concatenate([[-np.inf], ticks[after]])[:after.size]  # the previous gap's first sample
    isolated = [i for i, pe in zip(after, prev_end, strict=True)
                if gaps[i - 1] == 2 and settled[i] and ticks[i] - pe >= ISOLATED_TICKS]
    every = [i for i in after if settled[i]]
    rest = np.ones(err.size, bool)
    rest[after] = False
    rest &= settled
    worst_single = max(isolated, key=lambda i: err[i], default=None)
    worst_any = max(every, key=lambda i: err[i], default=None)
    shown = None
    if worst_single is not None:
        i = worst_single
        shown = {"tick": int(ticks[i]), "t_s": float(t[i]), "error_nm": float(rows[i, POS] - rows[i, SP]),
                 "reference_step_nm": float(abs(rows[i, SP] - rows[i - 1, SP]) / 2),  # one tick's motion
                 "next_errors_nm": [float(x) for x in (rows[i + 1:i + 4, POS] - rows[i + 1:i + 4, SP])]}
    return {"rms_nm": entry["metrics"]["rms_error_nm"], "ticks": int(ticks.size),
            "missed": int((gaps - 1).sum()), "gaps": int(after.size), "isolated_single_misses": len(isolated),
            "worst_after_single_miss_nm": None if worst_single is None else float(err[worst_single]),
            "worst_single_miss": shown,
            "worst_after_any_miss_nm": None if worst_any is None else float(err[worst_any]),
            "worst_gap_ticks": None if worst_any is None else int(gaps[worst_any - 1] - 1),
            "worst_other_nm": float(err[rest].max()) if rest.any() else None}


def irqs_off(cpu: int) -> dict[str, str]:
    """Steer every interrupt that can be moved off ``cpu`` (what a lab does for a dedicated core:
    the kernel's ``irqaffinity=`` or /proc/irq/*/smp_affinity_list); returns what to restore. On
    this VM the disk's completions all land on the last CPU otherwise: run logging's writes then
    interrupt the loop. Needs root; without it nothing changes."""
    others = ",".join(str(c) for c in sorted(set(os.sched_getaffinity(0)) | {cpu}) if c != cpu)
    saved = {}
    for path in sorted(glob.glob("/proc/irq/*/smp_affinity_list")):
        try:
            with open(path) as f:
                old = f.read().strip()
            if old == others:
                continue
            with open(path, "w") as f:
                f.write(others)
            saved[path] = old
        except OSError:
            pass  # a per-CPU or managed interrupt, or no root: it stays
    return saved


def restore_irqs(saved: dict[str, str]) -> None:
    for path, old in saved.items():
        try:
            with open(path, "w") as f:
                f.write(old)
        except OSError:
            pass


def med(xs) -> float:
    xs = list(xs)
    return statistics.median(xs) if xs else float("nan")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--window", type=float, default=4.0, help="seconds per window")
    ap.add_argument("--rates", default="10000,20000")
    ap.add_argument("--json", action="store_true", help="one JSON object keyed by rate")
    ap.add_argument("--track-rounds", type=int, default=TRACK_ROUNDS, help="trapezoid runs per rate (0: none)")
    ap.add_argument("--track-s", type=float, default=TRACK_S, help="seconds per trapezoid run")
    ap.add_argument("--axes", type=int, default=1, choices=(1, 2, 3),
                    help="a stage of this many sim axes, the same trapezoid on each (tracking: one axis only)")
    ap.add_argument("--spin-us", type=int, default=REALTIME["spin_us"],
                    help="realtime.spin_us of the loop and of the clock alone (default: the whole period)")
    ap.add_argument("--irqs-off", action=argparse.BooleanOptionalAction, default=True,
                    help="steer interrupts off the dedicated core for the measurement (restored after)")
    args = ap.parse_args(argv)
    global AXES
    AXES = args.axes
    REALTIME["spin_us"] = args.spin_us
    if AXES > 1:
        args.track_rounds = 0  # the tracking comparison is of one axis against its lockstep run
    # a dedicated core has nothing else on it: this process (the daemon's threads, the subscriber, the
    # bench itself) and everything it starts stays off it; the loop and the clock alone pin themselves there
    others = set(os.sched_getaffinity(0)) - {CPU}
    if others:
        os.sched_setaffinity(0, others)
    saved_irqs = irqs_off(CPU) if args.irqs_off else {}
    try:
        _run(args, out := {})
    finally:
        restore_irqs(saved_irqs)
    if args.json:
        print(json.dumps(out, indent=1))


def _run(args, out: dict) -> None:
    rates = [float(r) for r in args.rates.split(",")]
    port = 29400 + os.getpid() % 500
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
                "steal_ms_per_s": med(x["steal_ms_per_s"] for x in rows),
                # the time the host-stall deadlines span, to set beside the steal: the same on a VM
                # whose hypervisor took the loop's vCPU away
                "host_stall_ms_per_s": med(1e3 * x["classes"]["host_stall"] / rate / x["seconds"] for x in rows),
                "steal_others_ms_per_s": med(x["steal_others_ms_per_s"] for x in rows),
                "ratio_to_floor": med(ratios) if ratios else (0.0 if all(x["missed"] == 0 for x in rows) else None),
            }
        on = summary["loop, all on"]
        logging_ratio = [a["missed_pct"] / b["missed_pct"] for a, b in
                         zip((g["loop, all on"] for g in rounds), (g["logging off"] for g in rounds), strict=True)
                         if b["missed_pct"] > 0]
        tracking = None
        if args.track_rounds > 0:
            base = lockstep_rms(rate, args.track_s)
            tr = []
            for _ in range(args.track_rounds):
                tr.append(tracking_run(rate, args.track_s, port, runs_dir))
                port += 1

            def worst(key, tr=tr):
                vals = [x[key] for x in tr if x[key] is not None]
                return max(vals) if vals else None

            tracking = {"lockstep_rms_nm": base, "rms_nm": [x["rms_nm"] for x in tr],
                        "rms_ratio_to_lockstep": med(x["rms_nm"] / base for x in tr),
                        "missed": [x["missed"] for x in tr], "gaps": [x["gaps"] for x in tr],
                        "worst_after_single_miss_nm": worst("worst_after_single_miss_nm"),
                        "isolated_single_misses": [x["isolated_single_misses"] for x in tr],
                        "worst_single_miss": max((x["worst_single_miss"] for x in tr if x["worst_single_miss"]),
                                                 key=lambda w: abs(w["error_nm"]), default=None),
                        "worst_after_any_miss_nm": worst("worst_after_any_miss_nm"),
                        "worst_gap_ticks": worst("worst_gap_ticks"), "worst_other_nm": worst("worst_other_nm"),
                        "runs": tr}
        off = summary["logging off"]["missed_pct"]
        out[str(int(rate))] = {"ratio_to_floor": on["ratio_to_floor"], "p99_us": on["p99_us"],
                               "logging_on_vs_off": med(logging_ratio) if logging_ratio else None,
                               "logging_on_vs_off_of_medians": on["missed_pct"] / off if off > 0 else None,
                               "cpu": CPU, "axes": AXES, "rounds": args.rounds, "window_s": args.window,
                               "cases": summary,
                               "tracking": tracking}
        if not args.json:
            print(f"bench_servo: {rate:g} Hz, {AXES} axis(es), dedicated CPU {CPU} (spinning "
                  f"{REALTIME['spin_us']} us before each deadline), {args.rounds} rounds x "
                  f"{args.window:g} s windows per case, interleaved; medians over rounds")
            print(f"  {'case':<15}{'missed %':>10}{'vs floor':>10}{'p50 us':>8}{'p99 us':>8}{'max us':>8}"
                  f"{'stall':>7}{'steal':>7}{'others':>7}  missed by class (overrun / late wake / host stall), "
                  "missed per round")
            for case, s in summary.items():
                ratio = s["ratio_to_floor"]
                vs = f"{ratio:.2f}x" if ratio is not None else "n/a"
                by_class = " / ".join(f"{s['classes'][c]:g}" for c in CLASSES)
                print(f"  {case:<15}{s['missed_pct']:>10.4f}{vs:>10}{s['p50_us']:>8.2f}{s['p99_us']:>8.1f}"
                      f"{s['max_us']:>8.1f}{s['host_stall_ms_per_s']:>7.1f}{s['steal_ms_per_s']:>7.1f}"
                      f"{s['steal_others_ms_per_s']:>7.1f}  {by_class}   {s['missed']}")
            print("  stall: the host-stall deadlines' time, ms/s; steal: the hypervisor's steal time on the "
                  f"loop's CPU {CPU}, ms/s (/proc/stat, 10 ms resolution); others: on the other CPUs")
            lr = out[str(int(rate))]["logging_on_vs_off"]
            lm = out[str(int(rate))]["logging_on_vs_off_of_medians"]
            print(f"  logging on vs off: {lr:.2f}x (median of the per-round ratios), "
                  f"{lm:.2f}x (ratio of the medians)" if lr is not None and lm is not None else
                  "  logging on vs off: no misses either way", flush=True)
            if tracking is not None:
                def nm(v):
                    return "none" if v is None else f"{v:.2f} nm"
                print(f"  tracking, trapezoid {args.track_s:g} s x {args.track_rounds} runs (all on): RMS "
                      f"{', '.join(f'{x:.3f}' for x in tracking['rms_nm'])} nm (index metrics) vs lockstep "
                      f"{tracking['lockstep_rms_nm']:.3f} nm: {tracking['rms_ratio_to_lockstep']:.2f}x (median); "
                      f"missed ticks per run {tracking['missed']} in {tracking['gaps']} gaps")
                w = tracking["worst_single_miss"]
                if w is not None:
                    print(f"  worst single missed tick (none other in the {ISOLATED_TICKS} ticks before; "
                          f"{sum(tracking['isolated_single_misses'])} such): tick {w['tick']} ({w['t_s'] * 1e3:.2f} ms "
                          f"into the run), error {w['error_nm']:+.2f} nm with the reference moving "
                          f"{w['reference_step_nm']:.2f} nm a tick there; the next samples "
                          f"{', '.join(f'{x:+.2f}' for x in w['next_errors_nm'])} nm")
                print(f"  error right after a missed tick: worst after a single miss "
                      f"{nm(tracking['worst_after_single_miss_nm'])}, after any gap "
                      f"{nm(tracking['worst_after_any_miss_nm'])} (a gap of {tracking['worst_gap_ticks']} ticks); "
                      f"worst of every other sample {nm(tracking['worst_other_nm'])}", flush=True)
    shutil.rmtree(runs_dir, ignore_errors=True)


if __name__ == "__main__":
    main()
