"""make bench: piezoctl calibrate end to end, through a real piezod process on the sim.

The default config runs profile lab-plate on the sim, whose truth is sim-twin. Each of --n
calibrations (default excitation: about 9 700 samples at 1 kHz, each held for 10 loop ticks):

(a) wall time from the calibrate request to calibration_done, split into collect (request to the
    ``phase: identifying`` event) and identify (that event to calibration_done) — their arrival
    times at this client (monotonic) are used; also the worker's
    own ``wall_s``. Goal: < 30 s.
(b) telemetry during it: a client subscribed the whole time; the largest gap between the arrivals
    of consecutive batches [ms], and any sequence gap or duplicate (goal: none).
(c) the loop's missed deadlines (status loop.missed) over the identification window, against an
    idle (holding) window of the same length right after it, on the same daemon: both per second.
    The identification runs in a worker process: no misses beyond the machine's noise expected.

And the recovered normalized parameters against sim-twin's. Figures are medians over the
calibrations; nothing is asserted.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import queue
import statistics
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _running_daemon():
    """tests/integration/conftest.py's RunningDaemon, loaded by path (no package import)."""
    name = "piezod_integration_conftest"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "tests" / "integration" / "conftest.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name].RunningDaemon


END = ("calibration_done", "calibration_rejected", "calibration_failed", "calibration_cancelled")
PARAMS = ("rho", "sigma", "kappa_x", "kappa_w")


def children(pid: int) -> set[int]:
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out.update(int(c) for c in (task / "children").read_text().split())
        except OSError:
            pass
    return out


def renice_worker(d, loop_pid: int, nice: int) -> int | None:
    """The calibration worker (the daemon's child that is not the loop): every thread to ``nice``."""
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        for pid in children(d.proc.pid) - {loop_pid}:
            try:
                for tid in Path(f"/proc/{pid}/task").iterdir():
                    os.setpriority(os.PRIO_PROCESS, int(tid.name), nice)
                return pid
            except OSError:
                pass
        time.sleep(0.01)
    return None


def one_calibration(d, seed: int, nice: int | None) -> dict:
    from piezod.client import Client

    batches: list[tuple[float, int, int]] = []
    events: queue.Queue = queue.Queue()
    lock = threading.Lock()

    def on_batch(b):
        with lock:
            batches.append((time.monotonic(), b.first_seq, b.n))

    with Client(d.axis, connect=[d.endpoint]) as watcher, Client(d.axis, connect=[d.endpoint]) as c:
        watcher.on_telemetry(on_batch)
        c.on_events(lambda ev: events.put((time.monotonic(), ev)))
        time.sleep(0.5)  # the subscriptions settle; batches already flowing
        missed_req = c.status()["loop"]["missed"]
        t_req = time.monotonic()
        acc = c.calibrate(seed=seed)
        run_id = acc["run_id"]
        t_ident = missed_ident0 = None
        while True:
            t, ev = events.get(timeout=300)
            if ev.get("run_id") != run_id:
                continue
            if ev["kind"] == "calibration" and ev.get("phase") == "identifying" and t_ident is None:
                t_ident = t
                st = c.status()
                missed_ident0 = st["loop"]["missed"]
                if nice is not None:
                    renice_worker(d, st["loop"]["pid"], nice)
            if ev["kind"] in END:
                t_end, done = t, ev
                break
        missed_ident1 = c.status()["loop"]["missed"]
        t_m1 = time.monotonic()
        if t_ident is None:
            raise RuntimeError(f"{done['kind']}: {done.get('text')}; status fault {c.status()['fault']}")
        ident_s = t_end - t_ident
        # the baseline: the axis holding, as during the identification, for as long
        time.sleep(ident_s)
        missed_idle1 = c.status()["loop"]["missed"]
        idle_s = time.monotonic() - t_m1
        time.sleep(0.3)
    with lock:
        during = [b for b in batches if t_req <= b[0] <= t_end]
    gaps_ms = [1e3 * (b[0] - a[0]) for a, b in zip(during, during[1:], strict=False)]
    ident_gaps = [1e3 * (b[0] - a[0]) for a, b in zip(during, during[1:], strict=False) if b[0] >= t_ident]
    seq_bad = sum(1 for a, b in zip(during, during[1:], strict=False) if b[1] != a[1] + a[2])
    return {"kind": done["kind"], "done": done, "total_s": t_end - t_req, "collect_s": t_ident - t_req,
            "ident_s": ident_s, "worker_s": done.get("wall_s"), "duration_s": acc["duration_s"],
            "batches": len(during), "max_gap_ms": max(gaps_ms) if gaps_ms else float("nan"),
            "median_gap_ms": statistics.median(gaps_ms) if gaps_ms else float("nan"), "seq_bad": seq_bad,
            "max_gap_ident_ms": max(ident_gaps) if ident_gaps else float("nan"),
            "missed_collect_per_s": (missed_ident0 - missed_req) / (t_ident - t_req),
            "missed_ident_per_s": (missed_ident1 - missed_ident0) / ident_s,
            "missed_ident": missed_ident1 - missed_ident0,
            "missed_idle_per_s": (missed_idle1 - missed_ident1) / idle_s, "missed_idle": missed_idle1 - missed_ident1}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=3, help="calibrations (median)")
    ap.add_argument("--nice-worker", type=int, metavar="N",
                    help="renice the calibration worker to N once it starts (a diagnostic: does it help the loop?)")
    ap.add_argument("--numba-threads", type=int, metavar="N",
                    help="NUMBA_NUM_THREADS=N for the daemon (its worker inherits it; a diagnostic)")
    ap.add_argument("--realtime", action="store_true",
                    help="the loop as on a lab PC: SCHED_FIFO 80 on CPU 1, memory locked (root)")
    args = ap.parse_args()
    from piezod.model.profile import load_profile

    RunningDaemon = _running_daemon()
    cfg = {"realtime": {"priority": 80, "cpu": 1, "lock_memory": True}} if args.realtime else None
    d = RunningDaemon(cfg, env=None if args.numba_threads is None else {"NUMBA_NUM_THREADS": str(args.numba_threads)})
    try:
        st = d.status()
        nice = "" if args.nice_worker is None else f"; the worker reniced to {args.nice_worker}"
        if args.numba_threads is not None:
            nice += f"; NUMBA_NUM_THREADS={args.numba_threads}"
        if args.realtime:
            nice += "; the loop SCHED_FIFO 80 on CPU 1"
        print(f"bench_calibrate: piezod on {d.endpoint}, driver {st['driver']}, profile {st['profile']}, "
              f"loop {st['rate_hz']:g} Hz; {args.n} calibration(s), default excitation, seeds 0..{args.n - 1}{nice}")
        res = []
        for i in range(args.n):
            try:
                r = one_calibration(d, seed=i, nice=args.nice_worker)
            except RuntimeError as exc:
                print(f"  #{i}: ended without an identification: {exc}")
                if d.status()["state"] == "fault":
                    from piezod.client import Client

                    with Client(d.axis, connect=[d.endpoint]) as c:
                        c.reset()
                continue
            res.append(r)
            print(f"  #{i}: {r['kind']} in {r['total_s']:.2f} s (collect {r['collect_s']:.2f}, identify "
                  f"{r['ident_s']:.2f}); {r['batches']} batches, max gap {r['max_gap_ms']:.1f} ms, seq gaps/dups "
                  f"{r['seq_bad']}; missed {r['missed_ident']} during identify vs {r['missed_idle']} idle",
                  flush=True)
            st = d.status()
            r["state"] = st["state"]
            if st["state"] == "fault":  # say why, then go on from a reset
                faults = [ln for ln in d.log_text().splitlines() if "fault" in ln.lower() or "stall" in ln.lower()]
                print(f"  #{i}: the daemon is in fault after it: {st['fault']}\n    " + "\n    ".join(faults[-4:]))
                d.cmd("reset")
                time.sleep(1.0)
        ok = [r for r in res if r["kind"] == "calibration_done"]
        med = lambda k, rs=res: statistics.median(r[k] for r in rs)  # noqa: E731
        print()
        print(f"{'figure':44s} {'median':>10s} {'worst':>10s}  goal")
        rows = [("calibrate wall time, request to done [s]", "total_s", max, "< 30"),
                ("  collect (excitation played) [s]", "collect_s", max, ""),
                ("  identify (worker process) [s]", "ident_s", max, ""),
                ("  the worker's own wall_s [s]", "worker_s", max, ""),
                ("telemetry: max gap between batches [ms]", "max_gap_ms", max, ""),
                ("  of which during identify [ms]", "max_gap_ident_ms", max, ""),
                ("telemetry: median gap between batches [ms]", "median_gap_ms", max, ""),
                ("telemetry: sequence gaps/duplicates", "seq_bad", max, "0"),
                ("missed deadlines/s, collect (the run)", "missed_collect_per_s", max, ""),
                ("missed deadlines/s, identification window", "missed_ident_per_s", max, ""),
                ("missed deadlines/s, idle window (baseline)", "missed_idle_per_s", max, "")]
        for label, k, worst, goal in rows:
            vals = [r[k] for r in ok if r[k] is not None]
            if vals:
                print(f"{label:44s} {statistics.median(vals):10.4g} {worst(vals):10.4g}  {goal}")
        print(f"{'excitation played [s] (duration_s)':44s} {med('duration_s'):10.4g}")
        if ok:
            truth = load_profile("sim-twin").params.normalized().as_dict()
            print()
            print(f"{'parameter':10s} {'sim-twin':>12s} {'recovered (median)':>20s} {'rel. error':>11s}")
            for p in PARAMS:
                got = statistics.median(r["done"]["normalized"][p] for r in ok)
                print(f"{p:10s} {truth[p]:12.6g} {got:20.6g} {(got - truth[p]) / truth[p]:11.2%}")
            fits = [r["done"]["fit"]["rmse_nm"] for r in ok]
            print(f"fit rmse [nm]: median {statistics.median(fits):.4g}; stored: "
                  + ", ".join(r["done"]["name"] for r in ok))
        if len(ok) < len(res):
            print("not done: " + "; ".join(r["done"].get("text", r["kind"]) for r in res if r not in ok))
        faulted = sum(r["state"] == "fault" for r in res)
        code = d.terminate(timeout_s=10.0)
        print(f"bench_calibrate: {len(ok)}/{len(res)} done, {faulted} left the axis in fault; daemon exit {code}")
    finally:
        d.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
