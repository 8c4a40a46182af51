"""make bench: telemetry as Arrow IPC against piezod's own layout (schema 1/2), and the live viewer
down or killed against no viewer.

1. Encode and decode [µs per sample] of ``piezod.bus.telemetry``: ``encode``/``encode_stage`` and
   ``decode`` (the current layout) against ``encode_arrow``/``decode_arrow`` (a self-contained IPC
   stream per message: schema, one record batch, end of stream). The inputs are what the daemon's
   publisher hands the encoder: strided views of the ring's ticks plus the two derived columns.
   Batch sizes 200 (20 ms at 10 kHz), 400 (20 kHz) and 2000; one axis and a 3-axis stage. Each
   round times every case once, interleaved; the figure is the median of ROUNDS rounds, and the
   ratio Arrow/current is taken in the same run. The bound of issue 17: ≤ 1 µs per sample.
2. ``Publisher.matching_status`` (what the daemon asks every 20 ms before it encodes an Arrow
   batch, published only while someone subscribes to it) [µs per call].
3. ``--live`` (also in ``make bench``): a real daemon (in this process, the sim at 10 kHz) runs the
   same trajectory, interleaved, without a live viewer, with a ``rerun --save`` gRPC server killed
   (SIGKILL) mid-run, and with ``rerun.live_url`` on a port nothing listens on; per run the missed
   deadlines (the loop's counter), whether the .rrd has every tick, and the recording's cost.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from piezod.bus import telemetry
from piezod.runtime.ring import COLUMNS as RING_COLUMNS

ROUNDS = 7
SIZES = (200, 400, 2000)
STAGES = (("x",), ("x", "y", "z"))
BOUND_US = 1.0
TARGET_S = 0.05  # each case is repeated for about this long in a round


def per_axis_columns(n: int, axes: tuple[str, ...], seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """What BusServer._telemetry builds from the ring: views of (n, axes, columns) plus error and rate."""
    rng = np.random.default_rng(seed)
    ticks = rng.standard_normal((n, len(axes), len(RING_COLUMNS)))
    for name in ("state", "read_status", "clamped"):
        ticks[:, :, RING_COLUMNS.index(name)] = rng.integers(0, 5, (n, len(axes)))
    out = {}
    for a, axis in enumerate(axes):
        rows = ticks[:, a]
        cols = {name: rows[:, i] for i, name in enumerate(RING_COLUMNS)}
        v = cols["voltage_v"]
        out[axis] = {**cols, "error_nm": cols["position_nm"] - cols["setpoint_nm"],
                     "voltage_rate_v_per_s": np.diff(v, prepend=v[0]) / 1e-4}
    return out


def encode_current(per_axis):
    if len(per_axis) == 1:
        return telemetry.encode(1000, 1e-4, 1.7e9, next(iter(per_axis.values())))
    return telemetry.encode_stage(1000, 1e-4, 1.7e9, per_axis)


def encode_arrow(per_axis):
    return telemetry.encode_arrow(1000, 1e-4, 1.7e9, per_axis)


def time_per_call(fn, arg, reps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(reps):
        fn(arg)
    return (time.perf_counter() - t0) / reps


def codec_table() -> list[dict]:
    cases = []
    for axes in STAGES:
        for n in SIZES:
            cols = per_axis_columns(n, axes)
            cur, arr = encode_current(cols), encode_arrow(cols)
            assert telemetry.decode(cur).n == telemetry.decode_arrow(arr).n == n
            fns = {"enc cur": (encode_current, cols), "enc arrow": (encode_arrow, cols),
                   "dec cur": (telemetry.decode, cur), "dec arrow": (telemetry.decode_arrow, arr)}
            reps = {k: max(5, int(TARGET_S / max(1e-7, time_per_call(f, a, 3)))) for k, (f, a) in fns.items()}
            cases.append({"axes": axes, "n": n, "fns": fns, "reps": reps, "bytes_cur": len(cur),
                          "bytes_arrow": len(arr), "times": {k: [] for k in fns}})
    for r in range(ROUNDS + 1):  # interleaved: every case once a round, so a busy spell hits all alike
        for c in cases:
            for k, (f, a) in c["fns"].items():
                t = time_per_call(f, a, c["reps"][k])
                if r:  # round 0 warms the caches and allocators up
                    c["times"][k].append(t)
    for c in cases:
        samples = c["n"] * len(c["axes"])
        c["us"] = {k: 1e6 * statistics.median(v) / samples for k, v in c["times"].items()}
    return cases


def print_codec(cases: list[dict]) -> bool:
    print(f"Telemetry encode/decode [µs per sample; a stage's sample is one axis's], median of {ROUNDS} "
          f"interleaved rounds; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    print(f"{'axes':>5}{'n':>6} {'enc cur':>8}{'enc arrow':>10}{'ratio':>7} {'dec cur':>8}{'dec arrow':>10}"
          f"{'ratio':>7} {'bytes cur':>10}{'bytes arrow':>12}")
    ok = True
    for c in cases:
        u = c["us"]
        ok &= u["enc arrow"] <= BOUND_US and u["dec arrow"] <= BOUND_US
        print(f"{len(c['axes']):>5}{c['n']:>6} {u['enc cur']:>8.3f}{u['enc arrow']:>10.3f}"
              f"{u['enc arrow'] / u['enc cur']:>7.1f} {u['dec cur']:>8.3f}{u['dec arrow']:>10.3f}"
              f"{u['dec arrow'] / u['dec cur']:>7.1f} {c['bytes_cur']:>10}{c['bytes_arrow']:>12}")
    worst_e = max(c["us"]["enc arrow"] for c in cases)
    worst_d = max(c["us"]["dec arrow"] for c in cases)
    print(f"Arrow meets <= {BOUND_US:g} µs/sample for encode (worst {worst_e:.3f}) and decode (worst "
          f"{worst_d:.3f}): {'yes' if ok else 'NO'}")
    return ok


def matching_cost() -> None:
    from piezod.bus.session import open_session

    port = free_port()
    a = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    try:
        pub = a.declare_publisher("bench/telemetry/arrow")
        reps = 20_000
        t0 = time.perf_counter()
        for _ in range(reps):
            pub.matching_status.matching  # noqa: B018 - reading it is the call
        us = 1e6 * (time.perf_counter() - t0) / reps
    finally:
        a.close()
    print(f"Publisher.matching_status: {us:.2f} µs a call, once per 20 ms batch ({us / 200:.4f} µs per sample "
          "at 10 kHz): the Arrow key costs nothing while nobody subscribes to it")


# -- the live viewer ---------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rerun_server(port: int, save: Path) -> subprocess.Popen:
    """The rerun CLI's gRPC server, headless, saving what it receives (the binary itself, not the
    Python wrapper script: a SIGKILL must reach the server)."""
    from piezod.runlog.repair import rerun_cli
    from piezod.testing import tied_popen

    proc = tied_popen([str(rerun_cli()), "--bind", "127.0.0.1", "--port", str(port), "--save", str(save)],
                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return proc
        except OSError:
            time.sleep(0.02)
    proc.kill()
    raise RuntimeError("rerun server did not listen")


def live_runs(rounds: int, duration_s: float) -> None:
    from piezod.client import Client
    from piezod.config import DaemonConfig
    from piezod.daemon import Daemon
    from piezod.runlog.read import read_run

    tmp = Path(tempfile.mkdtemp(prefix="bench-live-"))
    port = free_port()
    cfg = DaemonConfig.model_validate({"axis": "live", "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]},
                                       "runs_dir": str(tmp / "runs"), "safety": {"max_error_nm": None}})
    d = Daemon(cfg)
    d.start()
    th = threading.Thread(target=d.serve, daemon=True)
    th.start()
    spec = {"kind": "sine", "amplitude_nm": 50, "frequency_hz": 20, "duration_s": duration_s}
    faults: list = []
    rows: dict[str, list] = {"no viewer": [], "viewer up": [], "viewer killed mid-run": [], "viewer down": []}
    servers: list[subprocess.Popen] = []  # killed at the end whatever happens
    stuck: list[str] = []  # viewers that ignored their Ctrl-C for 30 s and were killed
    try:
        with Client("live", connect=[f"tcp/127.0.0.1:{port}"], timeout_s=10) as c:
            c.run_and_wait(spec)  # warm-up, not counted: the first run after the start pays for its caches
            for r in range(rounds):
                for case in rows:
                    srv = None
                    if case == "no viewer":
                        d.cfg.rerun.live_url = None
                    else:
                        vport = free_port()
                        d.cfg.rerun.live_url = f"rerun+http://127.0.0.1:{vport}/proxy"
                        if case != "viewer down":
                            srv = rerun_server(vport, tmp / f"viewer-{r}-{len(rows[case])}.rrd")
                            servers.append(srv)
                    st = c.status()
                    if st["state"] == "fault":  # e.g. a loop_stall while holding between runs: noted, reset
                        faults.append(st["fault"])
                        c.reset()
                    mid: dict = {}

                    def halfway(kill=srv if case == "viewer killed mid-run" else None, mid=mid):
                        if kill is not None:
                            kill.send_signal(signal.SIGKILL)
                        mid["missed"] = d.link.daemon.get("missed")  # the loop's own counter, read at once

                    timers: list[threading.Timer] = []

                    def progress(b, timers=timers, halfway=halfway):
                        if not timers and b.n and b["state"][-1] == 1:  # the run is under way: its middle
                            timers.append(threading.Timer(duration_s / 2, halfway))
                            timers[0].start()

                    missed0 = d.link.daemon.get("missed")
                    t0, cpu0 = time.monotonic(), time.process_time()
                    res = c.run_and_wait(spec, on_progress=progress)
                    wall, cpu = time.monotonic() - t0, time.process_time() - cpu0
                    missed1 = d.link.daemon.get("missed")
                    timers[0].join()
                    first, second = int(mid["missed"] - missed0), int(missed1 - mid["missed"])
                    if srv is not None and srv.poll() is None:  # the viewer that stayed: Ctrl-C, once it has the run
                        _wait_logged(c, res.run["run_id"])
                        srv.send_signal(signal.SIGINT)
                        try:
                            srv.wait(timeout=30)
                        except subprocess.TimeoutExpired:  # `rerun --save` has ignored its Ctrl-C for
                            srv.kill()                     # minutes (tests/integration/test_live_view.py);
                            srv.wait()                     # its file is not what this bench measures
                            stuck.append(case)
                    entry = _wait_logged(c, res.run["run_id"])
                    rf = read_run(entry["file"])
                    tick = rf.scalars[f"{cfg.axis}/position/setpoint"][0]
                    complete = tick.size == res.seq.size and np.array_equal(tick, np.arange(tick.size))
                    rows[case].append((first + second, res.run["ticks"], complete and res.finished, wall, cpu,
                                       first, second))
    finally:
        for srv in servers:
            if srv.poll() is None:
                srv.kill()
                srv.wait()
        d.stop_event.set()
        th.join(timeout=10)
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"\nLive viewer (a real daemon, sim at 10 kHz, {duration_s:g} s sine, {rounds} rounds interleaved; "
          f"load average {os.getloadavg()[0]:.2f}): missed deadlines per run, and in its first and second half "
          "(the viewer is killed at the middle); the daemon process's CPU during the run (its threads: bus, "
          "logger, live view; the loop is a process of its own). The viewer runs on this machine too.")
    print(f"{'case':<24}{'missed (each run)':>30}{'median':>8}{'1st half':>9}{'2nd half':>9}"
          f"{'finished + .rrd complete':>26}{'daemon CPU ms':>15}")
    for case, rs in rows.items():
        missed = [r[0] for r in rs]
        print(f"{case:<24}{' '.join(str(m) for m in missed):>30}{statistics.median(missed):>8g}"
              f"{statistics.median(r[5] for r in rs):>9g}{statistics.median(r[6] for r in rs):>9g}"
              f"{sum(r[2] for r in rs):>21}/{len(rs):<4}{1e3 * statistics.median(r[4] for r in rs):>15.0f}")
    print(f"ticks per run {rows['no viewer'][0][1]}; faults between runs (reset): "
          f"{', '.join(f['code'] for f in faults) or 'none'}; viewers killed after ignoring Ctrl-C for 30 s: "
          f"{len(stuck)}")


def _wait_logged(c, run_id: str, timeout_s: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        entry = next((e for e in c.runs() if e["run_id"] == run_id), None)
        if entry is not None and entry.get("ticks") is not None:
            return entry
        time.sleep(0.05)
    raise RuntimeError(f"run {run_id} not logged within {timeout_s} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--live", action="store_true", help="also the live-viewer runs (a real daemon, ~1 min)")
    ap.add_argument("--live-only", action="store_true", help="only the live-viewer runs")
    ap.add_argument("--rounds", type=int, default=3, help="live-viewer rounds (each: the three cases)")
    ap.add_argument("--duration", type=float, default=4.0, help="live-viewer run length [s]")
    args = ap.parse_args()
    if not args.live_only:
        print_codec(codec_table())
        matching_cost()
    if args.live or args.live_only:
        live_runs(args.rounds, args.duration)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
