"""make bench: piezod across hosts — the lab deployment of tools/zenoh/lab (TLS router with
user/password and ACL) on network namespaces of this machine (tests/multihost), against piezod on
loopback.

1. Telemetry through the router: a 10 kHz daemon on host "stage" → piezod-router on host "router"
   → a viewer client on host "client". Baseline, in the same run: a 10 kHz daemon and a client in
   the root namespace, peer to peer on 127.0.0.1, no router. Both daemons run all along; ROUNDS
   rounds of WINDOW_S, alternating the two paths (only one client subscribed at a time). Per
   window: samples/s received, the age of each batch on arrival (arrival unix time − unix time of
   its last sample, t0_unix + t_s[-1]) p50/p99, samples missing from the sequence numbers and
   batches flagged lost. The figures are medians over rounds; router/loopback taken per round.
2. 20 telemetry subscribers behind the router: 20 viewer sessions over 4 client hosts (5 per
   process) subscribe to the same 10 kHz daemon; the daemon's missed deadlines (status
   ``loop.missed`` and ``loop.ticks`` deltas over a window) with 0 and with 20 subscribers,
   alternating windows, medians over rounds; and whether each subscriber received every sample.

2 noisy cores: medians, no assertions on time. ``--client`` is this file's measuring client (JSON
lines on stdin/stdout), run on a lab host or in the root namespace. Without network namespaces
(no root, no iproute2) it says why and exits 0.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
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

ROOT = Path(__file__).resolve().parents[2]
ROUNDS_TELEMETRY = 4
ROUNDS_FANOUT = 6
WINDOW_S = 3.0
SETTLE_S = 0.5  # after a subscribe, before a window's figures count (the declaration reaches the daemon)
HOSTS_FANOUT = 4
SESSIONS_PER_HOST = 5
RATE_HZ = 10_000.0


# -- the measuring client (--client) ---------------------------------------------------------
class Recorder:
    """Every batch of one subscription: arrival unix time, first_seq, n, lost, unix time of its last sample."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.rows: list[tuple[float, int, int, bool, float]] = []

    def add(self, b) -> None:
        arrival = time.time()
        with self.lock:
            self.rows.append((arrival, b.first_seq, b.n, bool(b.lost), b.t0_unix + float(b["t_s"][-1])))

    def summary(self) -> dict:
        import numpy as np

        with self.lock:
            rows = sorted(self.rows, key=lambda r: r[1])
        if not rows:
            return {"batches": 0, "samples": 0, "missing": 0, "lost_flags": 0, "overlaps": 0,
                    "rate_sps": 0.0, "age_p50_ms": None, "age_p99_ms": None}
        missing = overlaps = 0
        for (_, s0, n0, _, _), (_, s1, _, _, _) in zip(rows, rows[1:], strict=False):
            if s1 > s0 + n0:
                missing += s1 - (s0 + n0)
            elif s1 < s0 + n0:
                overlaps += 1
        arrivals = sorted(r[0] for r in rows)
        span_s = arrivals[-1] - arrivals[0]
        by_arrival = sorted(rows)
        # the samples that arrived after the first batch, over the time they took to arrive
        rate = sum(r[2] for r in by_arrival[1:]) / span_s if span_s > 0 else 0.0
        age_ms = np.array([r[0] - r[4] for r in rows]) * 1e3
        return {"batches": len(rows), "samples": sum(r[2] for r in rows), "missing": missing,
                "lost_flags": sum(r[3] for r in rows), "overlaps": overlaps, "rate_sps": rate,
                "age_p50_ms": float(np.percentile(age_ms, 50)), "age_p99_ms": float(np.percentile(age_ms, 99))}


def client_main(args) -> None:
    """Sessions to one daemon; ops on stdin: status, start (subscribe every session), stop (undeclare; stats)."""
    from piezod.client import Client

    clients = [Client(args.axis, connect=[args.connect] if args.connect else None, config_file=args.config)
               for _ in range(args.sessions)]
    subs: list = []
    recorders: list[Recorder] = []
    print(json.dumps({"ok": True, "result": "ready"}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        try:
            if req["op"] == "status":
                result = clients[0].status()
            elif req["op"] == "start":
                recorders = [Recorder() for _ in clients]
                subs = [c.on_telemetry(r.add) for c, r in zip(clients, recorders, strict=True)]
                result = time.time()
            elif req["op"] == "stop":
                for c, s in zip(clients, subs, strict=True):
                    s.undeclare()
                    c._subs.remove(s)
                subs = []
                result = [r.summary() for r in recorders]
            else:
                raise ValueError(f"no op {req['op']!r}")
            answer = {"ok": True, "result": result}
        except Exception as exc:  # noqa: BLE001 - the bench reads it
            answer = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(answer), flush=True)
    for c in clients:
        c.close()


class Probe:
    """A --client process (in a lab host or the root namespace), driven by JSON lines."""

    def __init__(self, popen, argv: list[str], where: str) -> None:
        self.where = where
        self.proc = popen([sys.executable, str(Path(__file__).resolve()), "--client", *argv],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        first = self.proc.stdout.readline()
        if not first or not json.loads(first)["ok"]:
            raise RuntimeError(f"the client on {where} did not start (exit {self.proc.poll()})")

    def send(self, op: str) -> None:
        self.proc.stdin.write(json.dumps({"op": op}) + "\n")
        self.proc.stdin.flush()

    def reply(self):
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the client on {self.where} died (exit {self.proc.poll()})")
        answer = json.loads(line)
        if not answer["ok"]:
            raise RuntimeError(f"client on {self.where}: {answer['error']}")
        return answer["result"]

    def call(self, op: str):
        self.send(op)
        return self.reply()

    def close(self) -> None:
        """End of stdin: the client closes its sessions and exits (killed if it does not)."""
        try:
            self.proc.stdin.close()
            self.proc.wait(timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            pass

    def wait_status(self, timeout_s: float = 30.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self.call("status")
            except RuntimeError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise
                time.sleep(0.2)


def call_all(probes: list[Probe], op: str) -> list:
    """The same op to several probes at once (sent to all, then the replies read)."""
    for p in probes:
        p.send(op)
    return [p.reply() for p in probes]


# -- the loopback baseline: piezod in the root namespace ------------------------------------------
class LoopbackDaemon:
    """The piezod binary on tcp/127.0.0.1:<free port>, peer mode; ready by the notify protocol."""

    def __init__(self, base: Path, config: dict) -> None:
        import yaml

        from piezod.testing import tied_popen  # dies with the bench; recorded for the lab's reaper

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        d = base / "loopback"
        d.mkdir()
        cfg = {**config, "runs_dir": str(d / "runs"), "zenoh": {"listen": [self.endpoint]}}
        (d / "piezod.yaml").write_text(yaml.safe_dump(cfg))
        notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        notify.bind(str(d / "notify"))
        notify.settimeout(1.0)
        self.log = d / "piezod.log"
        self.proc = tied_popen([str(Path(sys.executable).parent / "piezod"), "--config", str(d / "piezod.yaml")],
                               env={**os.environ, "NOTIFY_SOCKET": str(d / "notify")}, start_new_session=True,
                               stdout=self.log.open("w"), stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 90.0
        try:
            while True:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise RuntimeError(f"piezod on loopback not ready: {self.log.read_text()[-2000:]}")
                try:
                    if "READY=1" in notify.recv(4096).decode().split("\n"):
                        break
                except TimeoutError:
                    continue
        finally:
            notify.close()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def root_popen(procs: list):
    from piezod.testing import tied_popen  # they die with the bench; recorded for the lab's reaper

    def popen(argv, **kw):
        p = tied_popen(argv, start_new_session=True, **kw)
        procs.append(p)
        return p
    return popen


def kill_all(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()


# -- the figures ---------------------------------------------------------------------------------
def med(xs) -> float:
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else float("nan")


def telemetry_rounds(probes: dict[str, Probe]) -> dict[str, list[dict]]:
    """ROUNDS_TELEMETRY rounds of one WINDOW_S window per path, the order alternating; each window's stats."""
    out: dict[str, list[dict]] = {name: [] for name in probes}
    names = list(probes)
    for name in names:  # warm-up, not counted: the first subscription's routes and caches
        probes[name].call("start")
        time.sleep(1.0)
        probes[name].call("stop")
    for r in range(ROUNDS_TELEMETRY):
        for name in (names if r % 2 == 0 else names[::-1]):
            p = probes[name]
            p.call("start")
            s0, t0 = p.call("status")["loop"], time.monotonic()
            time.sleep(WINDOW_S)
            s1, t1 = p.call("status")["loop"], time.monotonic()
            out[name].append({**p.call("stop")[0], "ticks_per_s": (s1["ticks"] - s0["ticks"]) / (t1 - t0)})
    return out


def cpu_s(pid: int) -> float:
    """CPU time [s] (user + system) a process has used, all its threads (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def loop_window(status: Probe, pids: dict[str, int]) -> dict:
    """The daemon's loop over WINDOW_S: ticks/s, missed deadlines, the last second's lateness p99;
    and the CPU share [% of one core] of the processes in pids (the daemon without its loop, the router)."""
    s0, t0 = status.call("status")["loop"], time.monotonic()
    c0 = {k: cpu_s(p) for k, p in pids.items()}
    time.sleep(WINDOW_S)
    s1, t1 = status.call("status")["loop"], time.monotonic()
    c1 = {k: cpu_s(p) for k, p in pids.items()}
    ticks, missed = s1["ticks"] - s0["ticks"], s1["missed"] - s0["missed"]
    return {"ticks_per_s": ticks / (t1 - t0), "missed": missed, "missed_per_s": missed / (t1 - t0),
            "missed_pct": 100.0 * missed / max(1, ticks + missed), "late_p99_us": s1["last_second"]["p99_us"],
            **{f"cpu_{k}_pct": 100.0 * (c1[k] - c0[k]) / (t1 - t0) for k in pids}}


def fanout_rounds(status: Probe, fans: list[Probe], pids: dict[str, int]) -> tuple[dict[int, list[dict]],
                                                                                   list[list[dict]]]:
    """ROUNDS_FANOUT rounds of a window with 0 and one with 20 subscribers, alternating; per subscriber its stats."""
    loops: dict[int, list[dict]] = {0: [], len(fans) * SESSIONS_PER_HOST: []}
    subs: list[list[dict]] = []
    for r in range(ROUNDS_FANOUT):
        for n in (list(loops) if r % 2 == 0 else list(loops)[::-1]):
            if n == 0:
                time.sleep(SETTLE_S)
                loops[0].append(loop_window(status, pids))
                continue
            call_all(fans, "start")
            time.sleep(SETTLE_S)
            loops[n].append(loop_window(status, pids))
            subs.append([s for per_host in call_all(fans, "stop") for s in per_host])
    return loops, subs


def report(tel: dict[str, list[dict]], loops: dict[int, list[dict]], subs: list[list[dict]], faults: dict,
           wall_s: float) -> None:
    router, loop = tel["router"], tel["loopback"]
    print(f"bench_multihost: 10 kHz sim daemons, telemetry batches of 20 ms; {ROUNDS_TELEMETRY} rounds x "
          f"{WINDOW_S:g} s per path, interleaved; medians over rounds")
    print("  1. telemetry: daemon (host stage) -> piezod-router (host router) -> viewer (host client), TLS + "
          "user/password + ACL,\n     vs loopback peer to peer (daemon and client in the root namespace, no router)")
    print(f"     {'path':<10} {'samples/s':>10} {'age p50 ms':>11} {'age p99 ms':>11} {'missing':>8} "
          f"{'lost flags':>10} {'batches':>8} {'loop ticks/s':>12}")
    for name, rows in (("router", router), ("loopback", loop)):
        print(f"     {name:<10} {med(r['rate_sps'] for r in rows):>10,.0f} {med(r['age_p50_ms'] for r in rows):>11.2f} "
              f"{med(r['age_p99_ms'] for r in rows):>11.2f} {sum(r['missing'] for r in rows):>8} "
              f"{sum(r['lost_flags'] for r in rows):>10} {sum(r['batches'] for r in rows):>8} "
              f"{med(r['ticks_per_s'] for r in rows):>12,.0f}")
    ratio = {k: med(a[k] / b[k] for a, b in zip(router, loop, strict=True) if a[k] and b[k])
             for k in ("rate_sps", "age_p50_ms", "age_p99_ms")}
    print(f"     router/loopback (per round, median): samples/s {ratio['rate_sps']:.3f}x, age p50 "
          f"{ratio['age_p50_ms']:.2f}x, age p99 {ratio['age_p99_ms']:.2f}x  (missing, lost flags, batches: "
          f"sums over the {ROUNDS_TELEMETRY} windows)")
    print("     samples/s follows the daemon's loop ticks/s (a missed deadline is a skipped tick, no sample): "
          "the 2 cores are\n     shared by both 10 kHz loops, the router and the clients")
    n_sub = max(loops)
    print(f"  2. {n_sub} telemetry subscribers ({HOSTS_FANOUT} client hosts x {SESSIONS_PER_HOST} viewer sessions) "
          f"behind the router: the daemon's loop,\n     {ROUNDS_FANOUT} rounds of a {WINDOW_S:g} s window per case, "
          "alternating; medians over rounds")
    print(f"     {'subscribers':<11} {'ticks/s':>9} {'missed/window':>13} {'missed/s':>9} {'missed %':>9} "
          f"{'late p99 us':>11} {'daemon CPU %':>12} {'router CPU %':>12}")
    for n, rows in loops.items():
        print(f"     {n:<11} {med(r['ticks_per_s'] for r in rows):>9,.0f} {med(r['missed'] for r in rows):>13.1f} "
              f"{med(r['missed_per_s'] for r in rows):>9.1f} {med(r['missed_pct'] for r in rows):>9.2f} "
              f"{med(r['late_p99_us'] for r in rows):>11.1f} {med(r['cpu_daemon_pct'] for r in rows):>12.1f} "
              f"{med(r['cpu_router_pct'] for r in rows):>12.1f}")
    print("     (daemon CPU: the daemon's process without its loop process — it sends each batch once to the router,\n"
          "     whatever the number of subscribers; the router fans out; here the subscribers share the 2 cores)")
    flat = [s for window in subs for s in window]
    whole = sum(1 for s in flat if s["missing"] == 0 and s["lost_flags"] == 0 and s["batches"] > 0)
    paired = med(a["missed"] / b["missed"] for a, b in zip(loops[n_sub], loops[0], strict=True) if b["missed"])
    print(f"     missed deadlines per window, 0 subs: {[r['missed'] for r in loops[0]]}; "
          f"{n_sub} subs: {[r['missed'] for r in loops[n_sub]]};\n     {n_sub} subs / 0 subs "
          f"(per round, median): {paired:.2f}x")
    print(f"     the {n_sub} subscribers, {len(subs)} windows: {whole} of {len(flat)} subscriptions whole; missing "
          f"samples per subscriber max {max(s['missing'] for s in flat)}, total {sum(s['missing'] for s in flat)}; "
          f"lost flags {sum(s['lost_flags'] for s in flat)}")
    print(f"     per subscriber (median): {med(s['rate_sps'] for s in flat):,.0f} samples/s, age p50 "
          f"{med(s['age_p50_ms'] for s in flat):.2f} ms, p99 {med(s['age_p99_ms'] for s in flat):.2f} ms")
    fault_text = ", ".join(f"{k} {v['code'] if v else 'none'}" for k, v in faults.items())
    print(f"  daemon faults at the end: {fault_text}; wall time {wall_s:.0f} s")


def main() -> None:
    t_start = time.monotonic()
    sys.path.insert(0, str(ROOT / "tests" / "multihost"))
    from netns import Lab

    why = Lab.unavailable()
    if why is not None:
        print(f"bench_multihost: skipped, no network namespaces here: {why}")
        return
    # by its path: netns puts tests/ first on sys.path, where another conftest.py is
    spec = importlib.util.spec_from_file_location("multihost_conftest", ROOT / "tests" / "multihost" / "conftest.py")
    assert spec is not None and spec.loader is not None
    lab_conftest = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(lab_conftest)
    Deployment, daemon_config = lab_conftest.Deployment, lab_conftest.daemon_config

    base = Path(tempfile.mkdtemp(prefix="pzmh-bench-"))
    lab = Lab()
    root_procs: list[subprocess.Popen] = []
    loopback = dep = None
    try:
        dep = Deployment(lab, base)
        dep.router.start()
        dep.daemon("stage", daemon_config("mhr", rate_hz=RATE_HZ))
        loopback = LoopbackDaemon(base, daemon_config("mhl", rate_hz=RATE_HZ))
        dep.host("client")
        viewer = str(dep.config("viewer"))
        probes = {"router": Probe(lambda argv, **kw: lab.popen("client", argv, **kw),
                                  ["--axis", "mhr", "--config", viewer], "client"),
                  "loopback": Probe(root_popen(root_procs), ["--axis", "mhl", "--connect", loopback.endpoint],
                                    "the root namespace")}
        for p in probes.values():
            p.wait_status()
        tel = telemetry_rounds(probes)
        faults = {"loopback": probes["loopback"].call("status")["fault"]}
        loopback.close()  # part 2 measures the router's daemon alone
        fans = []
        for i in range(HOSTS_FANOUT):
            host = f"c{i + 1}"
            dep.host(host)
            fans.append(Probe(lambda argv, h=host, **kw: lab.popen(h, argv, **kw),
                              ["--axis", "mhr", "--config", viewer, "--sessions", str(SESSIONS_PER_HOST)], host))
        for p in fans:
            p.wait_status()
        pids = {"daemon": dep.daemons[0].proc.pid, "router": dep.router.proc.pid}  # ip netns exec execs them
        loops, subs = fanout_rounds(probes["router"], fans, pids)
        faults["router"] = probes["router"].call("status")["fault"]
        for p in [*probes.values(), *fans]:
            p.close()
        report(tel, loops, subs, faults, time.monotonic() - t_start)
    finally:
        for d in dep.daemons if dep is not None else []:
            try:
                d.terminate()
            except Exception:  # noqa: BLE001 - lab.close() kills what is left
                pass
        if loopback is not None:
            loopback.close()
        if dep is not None and dep.router.proc is not None and dep.router.proc.poll() is None:
            dep.router.proc.send_signal(signal.SIGTERM)  # SIGTERM closes it; lab.close() kills it if not
            try:
                dep.router.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        kill_all(root_procs)
        lab.close()
        shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--client", action="store_true", help="run as the measuring client (JSON lines on stdin)")
    ap.add_argument("--axis", default="x")
    ap.add_argument("--config", help="a Zenoh client config (the lab's viewer.json5)")
    ap.add_argument("--connect", help="an endpoint, peer mode (the loopback daemon)")
    ap.add_argument("--sessions", type=int, default=1)
    a = ap.parse_args()
    if a.client:
        client_main(a)
    else:
        main()
