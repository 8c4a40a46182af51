"""make bench: the stage — one loop process ticking 1, 2 or 3 axes in the same tick (docs/daemon.md#stages).

1. Lockstep cost per tick. An in-process ``Engine`` (sim drivers, each axis its own plate and
   sensor seed; FL on lab-plate; 10 kHz; SteppedClock) holding a run of one sine per axis (50, 40,
   30 Hz, ±50 nm, from 0 nm where the plates rest: no approach needed), ``engine.tick_once()``
   timed for ``--ticks`` ticks after a warm-up, ``--rounds`` rounds interleaved across 1/2/3 axes,
   the garbage collector off as in the loop process. The baseline is one axis, measured in the same
   rounds; the goal is 3 axes ≤ 2× one axis per tick. The split: the same engines with the sim
   driver and a null controller, and with null drivers and null controllers (the engine's and the
   loop cores' own cost), in the same rounds; a straight-line fit cost = fixed + per_axis · N over
   N = 1, 2, 3 of each, whose per-axis slopes differ by what one sim plate and one FL law add.
2. The real-time loop at 10 kHz pinned to CPU 1 with memory locked, 1 axis against 3 axes, the same
   run on every axis (the sines above): real daemons (in-process ``Daemon`` with its serve thread,
   loop process, Zenoh telemetry and run logging on, runs in a temporary directory), one at a time
   (two loops pinned to one core would measure each other), in interleaved windows of
   ``--rt-seconds`` after 1 s in the run: missed deadlines, ticks, p50/p99/max lateness from the
   loop's sample ring, the loop process's CPU share. Medians over ``--rt-rounds`` windows per
   configuration, 3 axes / 1 axis (lateness quantiles are over the ticks executed: a skipped deadline
   counts in missed, not in them); also the loop's own tick time (the ring's ``compute_us``, to set
   against part 1) and the stalls (skips of ≥ 10 ticks, i.e. ≥ 1 ms without a tick). At normal
   priority and, where this host permits it, SCHED_FIFO 80 — sleeping until 60 µs before each
   deadline as tools/systemd/piezod@.service, and with ``spin_us: 20``: a loop whose tick plus spin
   takes more than 95 % of the core meets the kernel's RT throttling (sched_rt_runtime_us 950 000
   of 1 000 000 here: a stall of up to 50 ms once a second), which 3 axes with 60 µs of spin reach.
   The 1-axis daemon is a stage of one (``axes: {x: ...}``): the only difference is N.
   ``safety.max_gap_s`` is raised to 1 s so that a host stall shows as missed ticks, not a fault.
3. Raster tracking per axis, FL against PI, without and with cross-coupling (y: ``coupling: {x: 0.02}``,
   2 % of X's motion on Y): 10 lines at 100 Hz over 200 × 200 nm (fast x, slow y), lockstep
   in-process Engine of 2 axes. As in the daemon, the run starts with its approach
   (``piezod.daemon.Daemon._approach``'s half-cosine, copied, from where the axes are to the path's
   start, over ≥ 20 ms) and the figures are the daemon's run metrics: RMS and max of
   position − setpoint over the run's ticks from 20 ms on (``piezod.runlog.logger.SETTLE_S``; the
   approach of 100 nm lasts exactly 20 ms, so the figures are the scan's). Tracking-error trips are
   off (``safety.max_error_nm: null``) so that PI's larger errors are measured, not faulted.

``--quick``: a smoke run (a few seconds of everything).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import os
import statistics
import sys
import tempfile
import threading
import time

import numpy as np

from piezod.config import DaemonConfig, axis_configs
from piezod.control.metrics import SETTLE_S
from piezod.control.paths import stage_from_spec, validate_stage
from piezod.daemon import APPROACH_MIN_NM, APPROACH_MIN_S, APPROACH_NM_PER_S
from piezod.driver import create_driver
from piezod.model.profile import load_profile
from piezod.runtime.clock import SteppedClock
from piezod.runtime.engine import Engine, build_controller
from piezod.runtime.link import CommandRecord, Link
from piezod.runtime.lockstep import trajectory_limits
from piezod.runtime.ring import COLUMNS
from piezod.runtime.states import Command, Refusal, State
from piezod.testing import NullController, NullDriver, started

RATE = 10_000.0
DT = 1.0 / RATE
NAMES = ("x", "y", "z")
SINE_HZ = {"x": 50.0, "y": 40.0, "z": 30.0}
C = {name: COLUMNS.index(name) for name in ("tick", "t_s", "setpoint_nm", "position_nm", "lateness_us", "compute_us",
                                            "run")}
CLK_TCK = os.sysconf("SC_CLK_TCK")
VARIANTS = {"sim": "sim + FL (lab-plate)", "sim-py": "sim + FL, Python cores", "sim-null": "sim + null controller",
            "null": "null + null"}


# -- configurations ------------------------------------------------------------------------------

def stage_dict(n: int, controller: str = "fl", coupling: bool = False, **top) -> dict:
    axes = {}
    for i, a in enumerate(NAMES[:n]):
        dc = {"sensor": {"seed": i + 1}}
        if coupling and a == "y":
            dc["coupling"] = {"x": 0.02}
        axes[a] = {"driver_config": dc}
    return {"stage": top.pop("stage", f"bench{n}"), "driver": "sim", "profile": "lab-plate", "rate_hz": RATE,
            "controller": {"kind": controller}, "axes": axes, **top}


def sines(n: int, duration_s: float) -> dict:
    """One sine per axis, from 0 nm (where a sim plate rests at its safe 0 V)."""
    return {"axes": {a: {"kind": "sine", "offset_nm": 0.0, "amplitude_nm": 50.0, "frequency_hz": SINE_HZ[a],
                         "duration_s": duration_s} for a in NAMES[:n]}}


def axis_limits(cfg: DaemonConfig) -> dict:
    """Per axis, the limits the daemon validates a path against (Daemon.axis_limits)."""
    return {name: trajectory_limits(load_profile(acfg.profile), DT, acfg.safety.slew_v_per_s,
                                    acfg.safety.position_limits_nm) for name, acfg in axis_configs(cfg)}


# -- the lockstep engine -------------------------------------------------------------------------

class Lockstep:
    """An in-process Engine of the stage ``cfg`` (as loop_main builds it), or with null drivers and
    null controllers; ticked by the caller; runs posted through the link's daemon side."""

    def __init__(self, cfg: DaemonConfig, variant: str = "sim", ref_samples: int = 200_000) -> None:
        """variant: "sim" (the sim driver and the configured controller, as the daemon: the compiled
        tick), "sim-py" (the same on the Python loop cores, ``Engine(compiled=False)``: the baseline of
        piezod/runtime/compiled.py), "null" (null drivers, null controllers) or "sim-null" (the sim
        driver, null controllers; both on the Python cores, the null controller having no compiled law)."""
        self.cfg = cfg
        drivers, controllers, profiles = [], [], []
        for _, acfg in axis_configs(cfg):
            profile = load_profile(acfg.profile)
            if variant == "null":
                drivers.append(started(NullDriver()))
            else:
                drv = create_driver(acfg.driver)
                drv.open(acfg.driver_config)
                drv.start()
                drivers.append(drv)
            law = variant in ("sim", "sim-py")
            controllers.append(build_controller(acfg, profile, DT) if law else NullController())
            profiles.append(profile)
        self.n = len(drivers)
        self.link = Link(1 << 15, in_process=True, n_axes=self.n, ref_samples=ref_samples)
        self.engine = Engine(cfg, self.link.loop_side(), drivers, controllers, profiles, SteppedClock(DT),
                             compiled=False if variant == "sim-py" else None)
        self.runs = 0

    @property
    def state(self) -> State:
        return self.engine.sit.state

    def tick(self, n: int = 1) -> None:
        tick = self.engine.tick_once
        for _ in range(n):
            tick()

    def run(self, refs: list[np.ndarray]) -> int:
        """Post a run (one reference per axis, in axis order) as the daemon does; its number."""
        d = self.link.daemon
        self.runs += 1
        for a, r in enumerate(refs):
            half = d.write_reference(r, a)
        seq = d.post(CommandRecord(Command.RUN, self.runs, half, refs[0].size))
        for _ in range(3):
            self.engine.tick_once()
            if (res := d.answered(seq)) is not None:
                if res is not Refusal.OK:
                    raise RuntimeError(f"run refused: {res.name}")
                return self.runs
        raise RuntimeError("run not answered")

    def close(self) -> None:
        self.engine.close()
        self.link.close()


def time_ticks(ls: Lockstep, n: int) -> float:
    tick = ls.engine.tick_once
    t0 = time.perf_counter()
    for _ in range(n):
        tick()
    return time.perf_counter() - t0


def lockstep_cost(ticks: int, rounds: int, warm: int) -> dict:
    """{(n, variant): [µs/tick per round]} for n = 1, 2, 3 and every variant."""
    duration_s = (warm + rounds * ticks) * DT + 1.0
    rigs = {}
    for n in (1, 2, 3):
        cfg = DaemonConfig.model_validate(stage_dict(n, safety={"max_error_nm": None, "stale_ticks": 0}))
        refs = validate_stage(stage_from_spec(sines(n, duration_s), list(NAMES[:n])), axis_limits(cfg))
        for variant in VARIANTS:
            ls = Lockstep(cfg, variant, ref_samples=int(duration_s * RATE) + 10)
            ls.tick(10)
            ls.run([refs[a] for a in NAMES[:n]])
            ls.tick(warm)
            rigs[n, variant] = ls
    out = {k: [] for k in rigs}
    order = list(rigs)
    gc.collect()
    gc.disable()  # the loop process runs with the collector off
    try:
        for r in range(rounds):
            for k in (order if r % 2 == 0 else order[::-1]):
                out[k].append(1e6 * time_ticks(rigs[k], ticks) / ticks)
    finally:
        gc.enable()
    for ls in rigs.values():
        if ls.state is not State.RUNNING:
            raise RuntimeError(f"a lockstep engine left its run ({ls.state.name}): the timing is not of a run")
        ls.close()
    return out


# -- the real-time loop ---------------------------------------------------------------------------

def cpu_s(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def rt_window(n: int, realtime: dict, seconds: float, port: int, runs_dir: str, name: str) -> dict:
    """One real daemon of n axes, a run of one sine per axis, a measured window of ``seconds``."""
    from piezod.daemon import Daemon

    settle = 1.0
    cfg = DaemonConfig.model_validate(stage_dict(
        n, stage=name, ring_seconds=max(2.0, seconds + 5), runs_dir=runs_dir,
        zenoh={"listen": [f"tcp/127.0.0.1:{port}"]}, realtime=realtime,
        safety={"max_error_nm": None, "max_gap_s": 1.0}, supervision={"loop_dead_s": 10.0}))
    d = Daemon(cfg)
    d.start()
    th = threading.Thread(target=d.serve, daemon=True)
    th.start()
    try:
        d.submit_run(sines(n, seconds + settle + 10.0))
        time.sleep(settle)
        link = d.link.daemon
        pid = int(link.get("pid"))
        seq0, missed0, cpu0, t0 = link.sample_seq(), link.get("missed"), cpu_s(pid), time.monotonic()
        time.sleep(seconds)
        seq1, missed1, cpu1, t1 = link.sample_seq(), link.get("missed"), cpu_s(pid), time.monotonic()
        rows = link.rows(seq0, seq1)
        state = State(link.status().state)
    finally:
        d.stop_event.set()
        th.join(timeout=10)
    if state is not State.RUNNING:
        raise RuntimeError(f"the {n}-axis daemon left its run during the window ({state.name})")
    ticks, missed = seq1 - seq0, int(missed1 - missed0)
    late = rows[:, C["lateness_us"]]
    skips = np.diff(rows[:, C["tick"]]) - 1
    return {"ticks": ticks, "missed": missed, "missed_pct": 100 * missed / max(1, ticks + missed),
            "p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)), "max": float(late.max()),
            "compute": float(np.median(rows[:, C["compute_us"]])), "stalls": int(np.sum(skips >= 10)),
            "cpu_pct": 100 * (cpu1 - cpu0) / (t1 - t0)}


def fifo_permitted() -> bool:
    import sys

    from piezod.testing import tied_run

    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))"
    return tied_run([sys.executable, "-c", probe], capture_output=True).returncode == 0


# -- raster tracking --------------------------------------------------------------------------------

RASTER = {"kind": "raster", "fast_axis": "x", "slow_axis": "y", "fast_range_nm": [-100.0, 100.0],
          "slow_range_nm": [-100.0, 100.0], "lines": 10, "line_rate_hz": 100.0}


def approach(refs: list[np.ndarray], here: list[float]) -> tuple[list[np.ndarray], float]:
    """piezod.daemon.Daemon._approach, copied (without its limit checks, which validate passed):
    every axis moves from ``here`` to the path's start on y(s) = here + (start − here)(1 − cos πs)/2
    over max(APPROACH_MIN_S, distance / APPROACH_NM_PER_S)."""
    dist = max(abs(r[0] - h) for r, h in zip(refs, here, strict=True))
    if not dist > APPROACH_MIN_NM:
        return refs, 0.0
    n = int(math.ceil(max(APPROACH_MIN_S, dist / APPROACH_NM_PER_S) / DT))
    shape = 0.5 - 0.5 * np.cos(np.pi * np.arange(n) / n)
    return [np.concatenate([h + (r[0] - h) * shape, r]) for r, h in zip(refs, here, strict=True)], n * DT


def raster_figures(controller: str, coupling: bool) -> dict:
    """{axis: (rms nm, max nm)} of one raster, lockstep, with its approach; and the approach [s]."""
    cfg = DaemonConfig.model_validate(stage_dict(2, controller, coupling, safety={"max_error_nm": None}))
    refs = validate_stage(stage_from_spec(RASTER, ["x", "y"]), axis_limits(cfg))
    ls = Lockstep(cfg)
    try:
        ls.tick(100)  # at rest at the safe voltage: the readings settle where the plates are
        here = [c.last_reading_nm if c.last_reading_nm == c.last_reading_nm else 0.0 for c in ls.engine.cores]
        ordered, approach_s = approach([refs["x"], refs["y"]], here)
        seq0 = ls.link.daemon.sample_seq()
        run = ls.run(ordered)
        n = ordered[0].size
        ls.tick(n + 10)
        if ls.state is not State.HOLDING:
            raise RuntimeError(f"the raster did not finish ({ls.state.name})")
        rows = ls.link.daemon.ticks(seq0, ls.link.daemon.sample_seq())
    finally:
        ls.close()
    mine = rows[:, 0, C["run"]] == run
    rows = rows[mine]
    t = rows[:, 0, C["t_s"]]
    keep = t - t[0] >= SETTLE_S
    out = {}
    for a, name in enumerate(("x", "y")):
        e = rows[keep, a, C["position_nm"]] - rows[keep, a, C["setpoint_nm"]]
        e = e[np.isfinite(e)]
        out[name] = (float(np.sqrt(np.mean(e * e))), float(np.max(np.abs(e))))
    out["approach_s"] = approach_s
    out["ticks"] = int(mine.sum())
    return out


# -- main ---------------------------------------------------------------------------------------

def fit(us: dict[int, float]) -> tuple[float, float]:
    """(fixed µs, per-axis µs) of cost = fixed + per_axis · N, least squares over N."""
    per, fixed = np.polyfit(list(us), list(us.values()), 1)
    return float(fixed), float(per)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a smoke run: everything shortened")
    ap.add_argument("--ticks", type=int, default=20_000, help="lockstep ticks timed per round")
    ap.add_argument("--rounds", type=int, default=5, help="lockstep rounds")
    ap.add_argument("--rt-seconds", type=float, default=5.0, help="real-time window per daemon")
    ap.add_argument("--rt-rounds", type=int, default=3, help="real-time windows per configuration")
    ap.add_argument("--parts", default="1,2,3", help="which parts to run (1 lockstep, 2 real time, 3 raster)")
    ap.add_argument("--json", action="store_true", help="the tables on stderr, one JSON object on stdout")
    args = ap.parse_args()
    if args.json:
        out: dict = {}
        with contextlib.redirect_stdout(sys.stderr):
            run(args, out)
        print(json.dumps(out, indent=1))
    else:
        run(args, {})


def run(args: argparse.Namespace, out: dict) -> None:
    """The bench; its figures also go into ``out`` (``--json``)."""
    parts = {int(p) for p in args.parts.split(",") if p.strip()}
    if args.quick:
        args.ticks, args.rounds, args.rt_seconds, args.rt_rounds = 3_000, 3, 1.0, 1
    t_start = time.monotonic()
    summary: list[str] = []

    # 1. lockstep cost
    if 1 in parts:
        lockstep_part(args, summary, out)
    if 2 in parts:
        rt_part(args, summary, out)
    if 3 in parts:
        raster_part(summary, out)
    print()
    print("summary:")
    for line in summary:
        print(f"  {line}")
    print(f"  (bench time {time.monotonic() - t_start:.0f} s)")


def lockstep_part(args: argparse.Namespace, summary: list[str], out: dict) -> None:
    print(f"bench_stage: 1. lockstep cost per tick, in-process Engine at {RATE:g} Hz, a sine per axis; "
          f"{args.ticks} ticks x {args.rounds} rounds interleaved, median")
    cost = lockstep_cost(args.ticks, args.rounds, warm=min(5_000, args.ticks))
    med = {k: statistics.median(v) for k, v in cost.items()}
    print(f"{'axes':>5} {'drivers + controllers':<24}{'ticks/s':>10}{'us/tick':>9}{'min..max us':>14}{'vs 1 axis':>11}")
    for variant, label in VARIANTS.items():
        for n in (1, 2, 3):
            us = med[n, variant]
            lo, hi = min(cost[n, variant]), max(cost[n, variant])
            print(f"{n:>5} {label:<24}{1e6 / us:>10,.0f}{us:>9.2f}{f'{lo:.1f}..{hi:.1f}':>14}"
                  f"{us / med[1, variant]:>10.2f}x")
    fits = {v: fit({n: med[n, v] for n in (1, 2, 3)}) for v in VARIANTS}
    (fs, ps), (fpy, ppy) = fits["sim"], fits["sim-py"]
    pd, pn = fits["sim-null"][1], fits["null"][1]
    print("split, fit us/tick = fixed + per_axis * N: " + "; ".join(f"{VARIANTS[v]} {f:.2f} + {p:.2f} N"
                                                                    for v, (f, p) in fits.items()))
    print(f"  compiled tick: per axis {ps:.2f} us (sim, FL, checks, clamp, ring row: one call), fixed {fs:.2f} us "
          f"(the call, clock, supervisor, commands, status); Python cores: per axis {ppy:.2f} us = loop core {pn:.2f} "
          f"+ "
          f"sim driver {pd - pn:.2f} + FL law {ppy - pd:.2f}, fixed {fpy:.2f} us")
    ratio3 = med[3, "sim"] / med[1, "sim"]
    ratio3_py = med[3, "sim-py"] / med[1, "sim-py"]
    one = med[1, "sim"]
    print(f"goal: one axis <= 4 us a tick all in: {'met' if one <= 4.0 else 'NOT met'} ({one:.2f} us; the Python "
          f"cores {med[1, 'sim-py']:.2f} us, {med[1, 'sim-py'] / one:.2f}x); 3 axes <= 1.5x one axis: "
          f"{'met' if ratio3 <= 1.5 else 'NOT met'} (ratio {ratio3:.2f}; the Python cores {ratio3_py:.2f})")
    summary.append("lockstep us/tick (sim + FL, compiled tick): " + ", ".join(f"{n} axis {med[n, 'sim']:.2f}"
                                                                              for n in (1, 2, 3))
                   + f"; 3/1 = {ratio3:.2f}x; Python cores " + ", ".join(f"{med[n, 'sim-py']:.2f}" for n in (1, 2, 3))
                   + f", 3/1 = {ratio3_py:.2f}x")
    out["lockstep_us"] = {v: {str(n): med[n, v] for n in (1, 2, 3)} for v in VARIANTS}
    out["ratio_3_to_1"] = ratio3
    out["ratio_3_to_1_python_cores"] = ratio3_py
    out["one_axis_us"] = one
    print(flush=True)


def rt_part(args: argparse.Namespace, summary: list[str], out: dict) -> None:
    # 2. the real-time loop
    configs = {"normal priority, CPU 1, mlock": {"cpu": 1, "lock_memory": True}}
    fifo = fifo_permitted()
    if fifo:
        configs["SCHED_FIFO 80, CPU 1, mlock"] = {"priority": 80, "cpu": 1, "lock_memory": True}
        configs["SCHED_FIFO 80, CPU 1, spin 20 us"] = {"priority": 80, "cpu": 1, "lock_memory": True, "spin_us": 20.0}
    print(f"bench_stage: 2. the real-time loop at {RATE:g} Hz (daemon + loop process, telemetry and run logging on), "
          f"1 vs 3 axes, {args.rt_rounds} x {args.rt_seconds:g} s windows interleaved"
          + ("" if fifo else "; SCHED_FIFO not permitted here: normal priority only"))
    print(f"{'configuration':<34}{'axes':>5}{'round':>6}{'ticks':>8}{'missed':>8}{'missed %':>10}{'p50 us':>8}"
          f"{'p99 us':>8}{'max us':>9}{'stalls':>7}{'tick us':>8}{'CPU %':>7}")
    port = 27900 + os.getpid() % 500
    rt = {}
    with tempfile.TemporaryDirectory(prefix="bench-stage-") as runs_dir:
        # the process's first daemon settles slowly (first imports, first recording): one window, not counted
        rt_window(1, configs["normal priority, CPU 1, mlock"], 1.0, port, runs_dir, "rt-warm")
        i = 1
        for cname, realtime in configs.items():
            for r in range(args.rt_rounds):
                for n in ((1, 3) if r % 2 == 0 else (3, 1)):
                    res = rt_window(n, realtime, args.rt_seconds, port + i, runs_dir, f"rt{i}-{n}")
                    i += 1
                    rt.setdefault((cname, n), []).append(res)
                    print(f"{cname:<34}{n:>5}{r + 1:>6}{res['ticks']:>8}{res['missed']:>8}{res['missed_pct']:>10.4f}"
                          f"{res['p50']:>8.2f}{res['p99']:>8.1f}{res['max']:>9.1f}{res['stalls']:>7}"
                          f"{res['compute']:>8.1f}{res['cpu_pct']:>7.1f}", flush=True)
    print("medians per configuration:")
    rtmed = {}
    for cname in configs:
        for n in (1, 3):
            m = {k: statistics.median(w[k] for w in rt[cname, n]) for k in ("missed", "missed_pct", "p50", "p99",
                                                                              "max", "stalls", "compute", "cpu_pct")}
            m["missed_total"] = sum(w["missed"] for w in rt[cname, n])
            rtmed[cname, n] = m
            print(f"{cname:<34}{n:>5}{'med':>6}{'':>8}{m['missed']:>8g}{m['missed_pct']:>10.4f}{m['p50']:>8.2f}"
                  f"{m['p99']:>8.1f}{m['max']:>9.1f}{m['stalls']:>7g}{m['compute']:>8.1f}{m['cpu_pct']:>7.1f}")
        a, b = rtmed[cname, 1], rtmed[cname, 3]
        print(f"  {cname}: 3 axes / 1 axis: p50 {b['p50'] / max(a['p50'], 1e-9):.2f}x, p99 "
              f"{b['p99'] / max(a['p99'], 1e-9):.2f}x, tick {b['compute'] / max(a['compute'], 1e-9):.2f}x, CPU "
              f"{b['cpu_pct'] / max(a['cpu_pct'], 1e-9):.2f}x; missed (all windows) {a['missed_total']} vs "
              f"{b['missed_total']}")
        summary.append(f"RT {cname}: 1 vs 3 axes, median per window: missed {a['missed']:g} ({a['missed_pct']:.2f} %) "
                       f"vs {b['missed']:g} ({b['missed_pct']:.2f} %), p99 {a['p99']:.1f} vs {b['p99']:.1f} us "
                       f"({b['p99'] / max(a['p99'], 1e-9):.2f}x), tick {a['compute']:.1f} vs {b['compute']:.1f} us")
    out["rt"] = {f"{cname}, {n} axes": m for (cname, n), m in rtmed.items()}
    print(flush=True)


def raster_part(summary: list[str], out: dict) -> None:
    # 3. raster tracking
    print(f"bench_stage: 3. raster tracking, lockstep, 2 axes: {RASTER['lines']} lines at "
          f"{RASTER['line_rate_hz']:g} Hz over 200 x 200 nm (fast x, slow y), with the daemon's approach; "
          f"figures from {1e3 * SETTLE_S:g} ms on")
    print(f"{'controller':<11}{'coupling':<16}{'x rms nm':>9}{'x max nm':>9}{'y rms nm':>9}{'y max nm':>9}"
          f"{'approach ms':>12}")
    rr = {}
    for ctrl in ("fl", "pi"):
        for coupled in (False, True):
            f = raster_figures(ctrl, coupled)
            rr[ctrl, coupled] = f
            label = "y: {x: 0.02}" if coupled else "none"
            print(f"{ctrl:<11}{label:<16}{f['x'][0]:>9.3f}{f['x'][1]:>9.2f}{f['y'][0]:>9.3f}{f['y'][1]:>9.2f}"
                  f"{1e3 * f['approach_s']:>12.1f}")
    for coupled in (False, True):
        fl, pi = rr["fl", coupled], rr["pi", coupled]
        label = "with coupling" if coupled else "no coupling"
        print(f"  {label}: PI / FL rms: x {pi['x'][0] / fl['x'][0]:.1f}x, y {pi['y'][0] / fl['y'][0]:.1f}x")
        summary.append(f"raster rms nm ({label}): FL x {fl['x'][0]:.3f} y {fl['y'][0]:.3f}; "
                       f"PI x {pi['x'][0]:.3f} y {pi['y'][0]:.3f}")
        out[f"raster_rms_nm_{'coupled' if coupled else 'uncoupled'}"] = {c: rr[c, coupled] for c in ("fl", "pi")}


if __name__ == "__main__":
    main()
