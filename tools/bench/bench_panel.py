"""make bench: the operator panel (piezod-panel, docs/panel.md) against piezod's own clients, in one run.

1. Estop latency: from the click on the page's ESTOP button (headless Chromium, tests/browser.py;
   the page's click handler stamps ``performance.timeOrigin + performance.now()``) to the
   daemon's ``output_safe`` event (its ``unix_s``: the same host's clock), against ``piezoctl
   estop`` started in the same run (from just before the process is started: what an operator
   typing it gets) and ``Client.estop()`` in this process (the protocol's own floor). Each repeat:
   a trapezoid running (the output away from 0 V), estop, wait for ``output_safe``, reset, idle.
   The three ways take turns; the figure is the median of --repeats.
2. Missed deadlines per daemon (the loop's counter, status ``loop.missed``) over --window-s with
   the panel open on 3 daemons (the panel process and a browser showing its page) against one
   plain telemetry subscriber per daemon (``Client.on_telemetry``), the phases interleaved, each
   taken --rounds times; the same daemons throughout.

Figures and ratios are printed, nothing is asserted (the acceptance figures of issue 30 are a
median ≤ 50 ms and a ratio panel/plain ≤ 1 with the machine's noise in mind)."""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "panel"))
sys.path.insert(0, str(ROOT / "tests"))

import browser  # noqa: E402
from panelharness import Panel, RunningDaemon, wait_for  # noqa: E402

from piezod.client import Client  # noqa: E402

PIEZOCTL = Path(sys.executable).parent / "piezoctl"
RUN = {"kind": "trapezoid", "low_nm": -100, "high_nm": 100, "rise_s": 0.2, "hold_high_s": 0.3, "fall_s": 0.2,
       "hold_low_s": 0.3, "duration_s": 600}
QUIET = {"safety": {"max_gap_s": 2.0, "max_error_nm": None}, "supervision": {"loop_dead_s": 10.0}}


def arm(d: RunningDaemon, c: Client, tries: int = 5) -> None:
    """Idle → a long trapezoid running, its output away from 0 V; the event queue drained. A run
    that ended on its own (a fault of a starved machine) is reset and started again."""
    last: dict = {}
    for _ in range(tries):
        last = d.status()
        if last["state"] == "fault":
            c.reset()
        elif last["state"] != "idle":
            c.stop()
        wait_for(lambda: d.status()["state"] == "idle", "idle", 30)
        c.run(RUN)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            last = d.status()
            if last["state"] == "running" and abs(last["voltage_v"]) > 0.05:
                while not d.events.empty():
                    d.events.get_nowait()
                return
            if last["state"] not in ("running", "idle"):
                break
            threading.Event().wait(0.05)
    raise AssertionError(f"no run started with its output away from 0 V; status {last}")


def safe_at(d: RunningDaemon) -> float:
    return float(d.wait_event(lambda e: e["kind"] == "output_safe", 30)["unix_s"])


def estop_latency(d: RunningDaemon, panel: Panel, repeats: int) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {"page": [], "piezoctl": [], "client": []}
    with Client(d.axis, connect=[d.endpoint]) as c, browser.chromium() as drv:
        drv.get(panel.url)
        wait_for(lambda: drv.execute_script(
            f"const e = document.getElementById('axis-{d.axis}'); return e && e.dataset.answering === 'true';"),
            "the page shows the axis", 60)
        button = drv.find_element("css selector", f"#axis-{d.axis} button.estop")
        drv.execute_script("""document.querySelector(arguments[0]).addEventListener('click',
            () => { window.clickedAt = performance.timeOrigin + performance.now(); }, {capture: true});""",
                           f"#axis-{d.axis} button.estop")
        for _ in range(repeats):
            arm(d, c)
            button.click()
            t_safe = safe_at(d)
            clicked = wait_for(lambda: drv.execute_script("return window.clickedAt;"), "the click stamped", 10)
            out["page"].append(t_safe - clicked / 1000.0)

            arm(d, c)
            t0 = time.time()
            subprocess.run([str(PIEZOCTL), "--axis", d.axis, "--connect", d.endpoint, "estop"], check=True,
                           stdout=subprocess.DEVNULL)
            out["piezoctl"].append(safe_at(d) - t0)

            arm(d, c)
            t0 = time.time()
            c.estop()
            out["client"].append(safe_at(d) - t0)
        c.reset()
    return out


def cpu_s(pid: int) -> float:
    """A process's CPU time so far (user + system) [s]."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def group_cpu_s(pgid: int) -> float:
    """CPU time so far [s] of the live processes of a process group (a browser and its helpers)."""
    total = 0.0
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid:
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def missed(daemons: list[RunningDaemon]) -> list[int]:
    return [int(d.status()["loop"]["missed"]) for d in daemons]


def deadlines(daemons: list[RunningDaemon], log_dir: Path, window_s: float, rounds: int) -> dict[str, list]:
    """Per round: plain subscribers (no panel process), then a panel process with no page open,
    then the panel with a browser showing its page."""
    out: dict[str, list] = {"plain": [], "panel_only": [], "panel": [], "panel_cpu": [], "browser_cpu": []}
    for _ in range(rounds):
        clients = [Client(d.axis, connect=[d.endpoint]) for d in daemons]
        got = [threading.Event() for _ in daemons]
        for c, ev in zip(clients, got, strict=True):
            c.on_telemetry(lambda b, ev=ev: ev.set())
        for e in got:
            assert e.wait(20), "no telemetry to a plain subscriber within 20 s"
        m0 = missed(daemons)
        threading.Event().wait(window_s)
        out["plain"].append([b - a for a, b in zip(m0, missed(daemons), strict=True)])
        for c in clients:
            c.close()
        panel = Panel(daemons, log_dir)
        try:
            wait_for(lambda p=panel: len(p.info()["axes"]) == len(daemons), "the panel knows every daemon", 30)
            m0 = missed(daemons)
            threading.Event().wait(window_s)
            out["panel_only"].append([b - a for a, b in zip(m0, missed(daemons), strict=True)])
            with browser.chromium(webgl=False) as drv:
                drv.get(panel.url)
                wait_for(lambda: drv.execute_script(
                    "return document.querySelectorAll('section.axis[data-answering=true]').length;") == len(daemons),
                    "the page shows every daemon", 60)
                pgid = drv.service.process.pid  # chromedriver leads the browser's process group (tests/browser.py)
                m0, c0, b0 = missed(daemons), cpu_s(panel.proc.pid), group_cpu_s(pgid)
                threading.Event().wait(window_s)
                out["panel"].append([b - a for a, b in zip(m0, missed(daemons), strict=True)])
                out["panel_cpu"].append((cpu_s(panel.proc.pid) - c0) / window_s)
                out["browser_cpu"].append((group_cpu_s(pgid) - b0) / window_s)
        finally:
            panel.close()
    return out


def report(what: str, daemons: list[RunningDaemon], dl: dict[str, list], args) -> None:
    print(f"missed deadlines per daemon over {args.window_s:g} s, {args.rounds} rounds interleaved; {what}:")
    for k, label in (("plain", "plain subscriber"), ("panel_only", "panel, no page"),
                     ("panel", "panel + browser page")):
        print(f"  {label:22s} " + "; ".join(", ".join(str(x) for x in r) for r in dl[k]))
    print(f"  the panel process's CPU while the page is open: "
          f"{', '.join(f'{100 * x:.1f} %' for x in dl['panel_cpu'])} of one core; the browser's (every "
          f"process of it): {', '.join(f'{100 * x:.1f} %' for x in dl['browser_cpu'])}")
    per = {k: [statistics.mean(col) for col in zip(*dl[k], strict=True)] for k in ("plain", "panel_only", "panel")}

    def ratio(q: float, p: float) -> str:
        return f"{q / p:.2f}" if p else ("1.00" if q == 0 else "inf (plain 0)")

    for i, d in enumerate(daemons):
        p, q, r = per["plain"][i], per["panel_only"][i], per["panel"][i]
        print(f"  daemon {i} ({d.axis}): per window plain {p:.1f}, panel without page {q:.1f}, with page {r:.1f}; "
              f"ratios to plain {ratio(q, p)}, {ratio(r, p)}")
    tot = {k: sum(per[k]) for k in per}
    print(f"  all 3 daemons: plain {tot['plain']:.1f}, panel without page {tot['panel_only']:.1f}, with page "
          f"{tot['panel']:.1f} per window; ratios {ratio(tot['panel_only'], tot['plain'])}, "
          f"{ratio(tot['panel'], tot['plain'])}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--window-s", type=float, default=15.0)
    ap.add_argument("--rounds", type=int, default=5,
                    help="rounds of each case (5: two rounds could not tell 2 missed ticks in 45 000 from noise)")
    ap.add_argument("--rate-hz", type=float, default=1000.0,
                    help="the daemons' loop rate (1 kHz: three loops and a browser share a 2-core machine)")
    ap.add_argument("--priority", type=int, default=80,
                    help="the loops' SCHED_FIFO priority for the deployed case (the example config's 80)")
    args = ap.parse_args()
    why = browser.missing()
    if why:
        print(f"bench_panel: skipped: {why}")
        return 0
    cfg = dict(QUIET, rerun={"enabled": False})
    if args.rate_hz:
        cfg["rate_hz"] = args.rate_hz
    log_dir = Path(tempfile.mkdtemp(prefix="pzd-bench-panel-"))
    daemons: list[RunningDaemon] = []
    panel = None
    try:
        daemons = [RunningDaemon(cfg) for _ in range(3)]
        panel = Panel(daemons, log_dir)
        rate = daemons[0].status()["rate_hz"]
        print(f"bench_panel: 3 daemons on the sim at {rate:g} Hz, one panel process, headless Chromium")
        lat = estop_latency(daemons[0], panel, args.repeats)
        med = {k: statistics.median(v) * 1e3 for k, v in lat.items()}
        print(f"estop, click/command to output_safe, median of {args.repeats} [ms]:")
        for k, label in (("page", "panel page click"), ("piezoctl", "piezoctl estop (process start incl.)"),
                         ("client", "Client.estop() in-process")):
            v = sorted(x * 1e3 for x in lat[k])
            print(f"  {label:38s} {med[k]:8.1f}   (min {v[0]:.1f}, max {v[-1]:.1f})")
        print(f"  ratio page/piezoctl {med['page'] / med['piezoctl']:.3f}; page/Client.estop "
              f"{med['page'] / med['client']:.2f}; page median {'within' if med['page'] <= 50 else 'ABOVE'} 50 ms")
        panel.close()
        panel = None
        for d in daemons:
            d.close()
        daemons = []
        for priority, what in ((args.priority, f"as deployed: the loops at SCHED_FIFO {args.priority} "
                                               "(tools/config/axis-example.yaml)"),
                               (0, "no real-time priority (a PC without the unit's LimitRTPRIO)")):
            daemons = [RunningDaemon(dict(cfg, realtime={"priority": priority})) for _ in range(3)]
            report(what, daemons, deadlines(daemons, log_dir, args.window_s, args.rounds), args)
            for d in daemons:
                d.close()
            daemons = []
        return 0
    finally:
        if panel is not None:
            panel.close()
        for d in daemons:
            d.close()
        shutil.rmtree(log_dir, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main())
