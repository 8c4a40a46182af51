"""make faults (part of make bench): the fault paths of a real piezod process, timed.

1. SIGTERM under a notify socket: N tries idle and N mid-run (a fresh daemon each): how many exit
   0, and the median and worst time from the signal to the exit (tests/faults asserts 0 within 2 s
   on a few tries; the many tries are here).
2. estop latency (the client's round trip) under a 100 k/s setpoint flood from another process,
   against the same without the flood (baseline, same daemon, same run): p50/p99 over --estops
   estops, each from streaming, each followed by reset.
3. kill -9 of the loop mid-run: time to the output register (the sim's amplifier input, outside
   every piezod process) at 0 V, and to the fault event at the client; median of --kills.
4. A daemon restarted over a runs_dir holding a --rrd-gb GB incomplete recording (written by
   piezod's RunRecorder in a child process that is then SIGKILLed: no footer): time to READY
   against an empty runs_dir (baseline), the daemon's peak RSS, the repair's (its child process's)
   peak RSS, how long the repair took (``RunIndex.start_recovery`` where the daemon has it) and
   the worst status round trip meanwhile.

Figures are printed (median, p99, worst); nothing is asserted.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def _harness():
    """tests/faults/harness.py (RunningDaemon and its fault helpers), loaded by path."""
    name = "piezod_faults_harness"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "tests" / "faults" / "harness.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


H = _harness()
LONG_RUN = {"kind": "trapezoid", "duration_s": 60.0}

FLOOD = r"""
import json, signal, sys, time
from piezod.bus.session import open_session
endpoint, key, seconds, rate = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))  # ends the loop below: the figures get printed
s = open_session(connect=[endpoint])
pub = s.declare_publisher(key)
payloads = [json.dumps({"schema": 1, "position_nm": 10.0 + 1e-4 * i}).encode() for i in range(100_000)]
print("go", flush=True)
i, t0 = 0, time.monotonic()
end = t0 + seconds
while (now := time.monotonic()) < end and not stop:
    if i > rate * (now - t0):
        continue
    pub.put(payloads[i % 100_000])
    i += 1
print(json.dumps({"puts": i, "seconds": time.monotonic() - t0}), flush=True)
s.close()
"""

WRITER = r"""
import os, sys
import numpy as np
from piezod.runlog.recorder import RunRecorder
from piezod.runtime.ring import COLUMNS
path, run_id, axis, target = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
rec = RunRecorder(path, run_id, axis, {"profile": "lab-plate"}, 0.0)
rng = np.random.default_rng(11)
n = 100_000
cols = {name: rng.standard_normal(n) for name in COLUMNS}
cols["error_nm"] = rng.standard_normal(n)
cols["voltage_rate_v_per_s"] = rng.standard_normal(n)
k = 0
while os.path.getsize(path) < target:
    t = (k * n + np.arange(n)) * 1e-4
    cols["t_s"], cols["measured_at_s"] = t, t - 2e-5
    rec.write(cols)
    rec.flush()
    k += 1
print(k * n, flush=True)
sys.stdin.read()  # SIGKILLed here: the recording is left without its footer
"""


def ms(x: float) -> str:
    return f"{1e3 * x:.1f}"


def pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def rss_kb(pid: int, field: str = "VmRSS") -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return "?"


def descendants(pid: int) -> list[int]:
    todo, out = children(pid), []
    while todo:
        c = todo.pop()
        out.append(c)
        todo += children(c)
    return out


# -- 1. SIGTERM ------------------------------------------------------------------------------
def sigterm_tries(tries: int, mid_run: bool) -> dict:
    times, ok = [], 0
    for _ in range(tries):
        d = H.FaultDaemon(watchdog_usec=100_000)
        try:
            if mid_run:
                run_id = d.run(LONG_RUN)["run_id"]
                d.wait_for_event(lambda e, r=run_id: e["kind"] == "run_started" and e["run_id"] == r)
                d.wait_output_live()
            sent = time.monotonic()
            d.proc.send_signal(signal.SIGTERM)
            try:
                code = d.proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                code = None
            times.append(time.monotonic() - sent)
            ok += code == 0 and d.output()["voltage_v"] == 0.0
        finally:
            d.close()
    return {"tries": tries, "exit0": ok, "median": statistics.median(times), "worst": max(times)}


# -- 2. estop under a flood ------------------------------------------------------------------
def estop_cycles(d, n: int) -> tuple[list[float], int]:
    """n times: stream, estop (timed), wait for status fault, reset. Returns the latencies and how
    many replies gave a stale state (the loop acks before it publishes the tick's status)."""
    lat, stale = [], 0
    for _ in range(n):
        assert d.cmd("stream")["ok"]
        asked = time.monotonic()
        r = d.ask("cmd", {"schema": 1, "command": "estop"})
        lat.append(time.monotonic() - asked)
        assert r.ok and r.doc["ok"], r
        stale += r.doc["state"] != "fault"
        d.poll(lambda: d.status()["state"] == "fault", 5.0, 0.001, "status fault after the estop")
        reset = d.cmd("reset")
        assert reset["ok"], reset
    return lat, stale


def estop_latency(n: int) -> dict:
    d = H.FaultDaemon({"safety": {"stream_timeout_s": 30.0, "max_error_nm": None}})
    try:
        base, stale_base = estop_cycles(d, n)
        from piezod.testing import tied_popen  # the child dies with this process

        flood = tied_popen([sys.executable, "-c", FLOOD, d.endpoint, d.key("setpoint"), "600", "100000"],
                           stdout=subprocess.PIPE, text=True)
        try:
            assert flood.stdout.readline().strip() == "go"
            time.sleep(0.5)  # the flood reaches its rate
            t0 = time.monotonic()
            loaded, stale_flood = estop_cycles(d, n)
            flood_s = time.monotonic() - t0
        finally:
            flood.send_signal(signal.SIGTERM)
            out, _ = flood.communicate(timeout=10)
        puts = json.loads(out.strip().splitlines()[-1])
        missed = d.status()["loop"]["missed"]
    finally:
        d.close()
    return {"base": base, "flood": loaded, "flood_s": flood_s, "missed": missed, "stale": (stale_base, stale_flood),
            "flood_rate": puts["puts"] / puts["seconds"]}


# -- 3. kill -9 of the loop ------------------------------------------------------------------
def kill_loop(n: int) -> dict:
    d = H.FaultDaemon()
    to_safe, to_event, recovery = [], [], []
    try:
        for _ in range(n):
            run_id = d.run(LONG_RUN)["run_id"]
            d.wait_for_event(lambda e, r=run_id: e["kind"] == "run_started" and e["run_id"] == r)
            d.wait_output_live()
            os.kill(d.loop_pid(), signal.SIGKILL)
            killed = time.monotonic()
            while d.output()["voltage_v"] != 0.0:
                if time.monotonic() - killed > 10:
                    raise RuntimeError("the output did not reach 0 V within 10 s")
            to_safe.append(time.monotonic() - killed)
            t_ev, _ = d.wait_for_event(lambda e: e["kind"] == "state" and e.get("to") == "fault", after=killed)
            to_event.append(t_ev - killed)
            recovery.append(d.status()["fault"]["recovery_s"])
            assert d.cmd("reset")["ok"]
    finally:
        d.close()
    return {"to_safe": to_safe, "to_event": to_event, "recovery": recovery}


# -- 4. restart over a big incomplete recording ----------------------------------------------
def make_incomplete_recording(runs_dir: Path, axis: str, gb: float) -> tuple[Path, float]:
    """A footerless recording of ~gb GB for a run the index lists as started and never ended. Made by
    bench_repair.py's helper (the logger's layout, a child SIGKILLed after its last flush) where it
    exists, else by RunRecorder in a child of this script, SIGKILLed the same way."""
    from piezod.runlog.index import RunIndex

    index = RunIndex(runs_dir, axis)
    run_id = f"{axis}-20260101T000000-0001"
    path = index.rrd_path(run_id)
    index.started(run_id, axis, {"kind": "trapezoid", "duration_s": 3600.0}, 3600.0, {"profile": "lab-plate"})
    t0 = time.monotonic()
    helper = ROOT / "tools" / "bench" / "bench_repair.py"
    if helper.exists():
        spec = importlib.util.spec_from_file_location("piezod_bench_repair", helper)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        if hasattr(mod, "make_incomplete"):
            mod.make_incomplete(path, gb * 1e9)
            return path, time.monotonic() - t0
    from piezod.testing import tied_popen  # the child dies with this process

    w = tied_popen([sys.executable, "-c", WRITER, str(path), run_id, axis, str(int(gb * 1e9))],
                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    w.stdout.readline()
    w.kill()  # no close(): no footer, as a daemon killed mid-run leaves it
    w.wait()
    return path, time.monotonic() - t0


def has_footer(path: Path) -> bool:
    with open(path, "rb") as fh:
        fh.seek(-12, os.SEEK_END)
        return fh.read(8) == b"RRF2FOOT"


def restart_over(runs_dir: Path, axis: str, watch_s: float) -> dict:
    """Start a daemon on runs_dir; until its repair is done (at most watch_s): RSS and status."""
    t0 = time.monotonic()
    d = H.FaultDaemon({"axis": axis, "runs_dir": str(runs_dir)})
    try:
        ready = d.wait_notify("READY=1", 1.0) - t0
        index = runs_dir / axis / "index.jsonl"
        peak_child, worst_status, done_s = {}, 0.0, None  # peak RSS [kB] of each child process, by name
        deadline = time.monotonic() + watch_s
        loop_pid = d.loop_pid()
        while time.monotonic() < deadline:
            for k in descendants(d.proc.pid):
                if k != loop_pid:
                    name = comm(k)
                    peak_child[name] = max(peak_child.get(name, 0), rss_kb(k, "VmHWM"))
            asked = time.monotonic()
            d.status()
            worst_status = max(worst_status, time.monotonic() - asked)
            text = index.read_text() if index.exists() else ""
            if ('"recovered"' in text or '"recovery_failed"' in text
                    or d.events_of(lambda e: e["kind"] == "recording_repaired")):
                done_s = time.monotonic() - t0
                break
            time.sleep(0.05)
        lines = [json.loads(x) for x in index.read_text().splitlines()] if index.exists() else []
        outcome = next((x["event"] for x in lines if x["event"] in ("recovered", "recovery_failed")), None)
        return {"ready": ready, "hwm_mb": rss_kb(d.proc.pid, "VmHWM") / 1024, "rss_mb": rss_kb(d.proc.pid) / 1024,
                "children_mb": {k: v / 1024 for k, v in peak_child.items() if v},
                "done_s": done_s, "outcome": outcome, "status_s": worst_status}
    finally:
        d.close()


def big_recording(gb: float, watch_s: float) -> dict:
    from piezod.runlog.index import RunIndex

    tmp = Path(tempfile.mkdtemp(prefix="pzd-bench-rrd-"))
    try:
        axis = "big"
        bases = [restart_over(tmp / f"empty{i}", axis, 0.0) for i in range(3)]
        base = {"ready": statistics.median(b["ready"] for b in bases), "hwm_mb": max(b["hwm_mb"] for b in bases)}
        path, write_s = make_incomplete_recording(tmp / "runs", axis, gb)
        size, footer = path.stat().st_size, has_footer(path)
        repairs = hasattr(RunIndex, "start_recovery")
        big = restart_over(tmp / "runs", axis, watch_s if repairs else 0.0)
        return {"base": base, "big": big, "size_gb": size / 1e9, "write_s": write_s, "footer_before": footer,
                "footer_after": has_footer(path), "repairs": repairs}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tries", type=int, default=200, help="SIGTERM tries, idle and mid-run each (default 200)")
    ap.add_argument("--estops", type=int, default=50, help="estops with and without the flood (default 50)")
    ap.add_argument("--kills", type=int, default=10, help="kill -9 of the loop (default 10)")
    ap.add_argument("--rrd-gb", type=float, default=2.0, help="size of the incomplete recording (default 2)")
    ap.add_argument("--repair-wait-s", type=float, default=600.0, help="how long to watch the repair")
    args = ap.parse_args()
    t_start = time.monotonic()
    rows = []
    for mid in (False, True):
        r = sigterm_tries(args.tries, mid)
        rows.append((f"SIGTERM {'mid-run' if mid else 'idle'}", f"{r['exit0']}/{r['tries']} exit 0",
                     f"median {ms(r['median'])} ms", f"worst {ms(r['worst'])} ms"))
        print(f"  ... {rows[-1]}", flush=True)
    e = estop_latency(args.estops)
    for name, lat, stale in (("estop, no flood (baseline)", e["base"], e["stale"][0]),
                             ("estop, 100k/s setpoint flood", e["flood"], e["stale"][1])):
        rows.append((name, f"n {len(lat)}, {stale} stale state", f"p50 {ms(pct(lat, 50))} ms",
                     f"p99 {ms(pct(lat, 99))} ms"))
    print(f"  ... {rows[-2:]}", flush=True)
    k = kill_loop(args.kills)
    rows.append(("kill -9 loop → register 0 V", f"n {len(k['to_safe'])}",
                 f"median {ms(statistics.median(k['to_safe']))} ms", f"worst {ms(max(k['to_safe']))} ms"))
    rows.append(("kill -9 loop → fault event", f"n {len(k['to_event'])}",
                 f"median {ms(statistics.median(k['to_event']))} ms", f"worst {ms(max(k['to_event']))} ms"))
    rows.append(("  of which recovery path", "", f"median {ms(statistics.median(k['recovery']))} ms",
                 f"worst {ms(max(k['recovery']))} ms"))
    print(f"  ... {rows[-3:]}", flush=True)
    b = big_recording(args.rrd_gb, args.repair_wait_s)
    base, big = b["base"], b["big"]
    rows.append(("time to READY, empty runs_dir", "median of 3", f"{ms(base['ready'])} ms",
                 f"RSS {base['hwm_mb']:.0f} MB peak"))
    rows.append((f"time to READY, {b['size_gb']:.2f} GB incomplete .rrd", "", f"{ms(big['ready'])} ms",
                 f"RSS {big['hwm_mb']:.0f} MB peak"))
    if b["repairs"]:
        done = "not done" if big["done_s"] is None else f"{big['done_s']:.1f} s after start"
        kids = ", ".join(f"{n} {mb:.0f}" for n, mb in sorted(big["children_mb"].items(), key=lambda x: -x[1]))
        rows.append(("  background repair", f"{big['outcome'] or 'no outcome'}, {done}",
                     f"worst status {ms(big['status_s'])} ms", f"children's peak RSS [MB]: {kids}"))
    else:
        rows.append(("  background repair", "RunIndex.start_recovery absent", "", ""))
    rows.append(("  footer before / after", f"{b['footer_before']} / {b['footer_after']}",
                 f"written in {b['write_s']:.1f} s", ""))
    width = [max(len(r[i]) for r in rows) for i in range(4)]
    print(f"bench_faults: a real piezod (sim, 10 kHz) per figure; {args.tries} SIGTERM tries each, "
          f"{args.estops} estops each, {args.kills} kills; {time.monotonic() - t_start:.0f} s")
    for r in rows:
        print("  " + "  ".join(c.ljust(w) for c, w in zip(r, width, strict=True)).rstrip())
    print(f"  (flood: {e['flood_rate']:.0f} puts/s from another process, {e['flood_s']:.1f} s of estops under it; "
          f"that daemon's loop missed {e['missed']} deadlines in all)")


if __name__ == "__main__":
    main()
