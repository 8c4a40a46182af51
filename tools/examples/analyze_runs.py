"""Analyze an axis's last runs with piezod.runs, numpy and matplotlib — a script to copy.

    python analyze_runs.py --runs-dir runs --axis x --last 10 --out runs.png
    python analyze_runs.py --demo --out docs/img/analyze-runs.png

Loads the last N recorded runs of the axis (``piezod.runs.load``: one row per tick), prints each
run's RMS tracking error from 20 ms on (the daemon's own metrics leave out the first 20 ms), and
plots the hysteresis loop — voltage against measured position — of the latest open-loop run against
the latest FL run (told apart by the run's ``controller`` property), with their tracking errors.

``--demo`` makes its own input first: it starts a real piezod (the simulated rig) with
``controller: open``, runs a trapezoid, stops it, does the same with ``controller: fl``, then
analyzes those two runs (in a temporary runs directory, or in ``--runs-dir``). The analysis imports
nothing of piezod but ``piezod.runs``; only ``--demo``, which drives the daemons, uses the client.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from piezod import runs  # noqa: E402

SETTLE_S = 0.02  # the daemon's metrics start 20 ms into a run (piezod/control/metrics.py)
START_TIMEOUT_S = 90.0
DEMO_TRAJECTORY = {"kind": "trapezoid", "duration_s": 0.2}  # the seed's Trajectory 2: ±100 nm, 50 Hz


def controller_of(props: dict) -> str:
    c = props.get("controller")
    return c.get("controller", "?") if isinstance(c, dict) else str(c)


def rms_from(t_s: np.ndarray, error_nm: np.ndarray, from_s: float = SETTLE_S) -> float:
    e = error_nm[(t_s >= from_s) & np.isfinite(error_nm)]
    return math.sqrt(float(np.mean(e * e))) if e.size else math.nan


def analyze(runs_dir: Path, axis: str, last: int, out: Path) -> int:
    recorded = [r for r in runs.runs(axis, runs_dir) if r.get("file")]
    if not recorded:
        print(f"no recorded runs of axis {axis!r} in {runs_dir}", file=sys.stderr)
        return 2
    loaded = []
    for entry in recorded[-last:]:
        try:
            table = runs.load(entry["run_id"], runs_dir=runs_dir)
        except runs.RunsError as exc:  # e.g. a file deleted by hand: say so, go on with the others
            print(f"skipped: {exc}", file=sys.stderr, flush=True)
            continue
        loaded.append((runs.properties(table), table))

    print(f"{'run':<34}{'controller':>11}{'trajectory':>12}{'ticks':>8}{'rms error':>13}  note")
    for props, table in loaded:
        single = len(props["axes"]) == 1
        t = table.column("t_s").to_numpy()
        if single:
            rms = f"{rms_from(t, table.column('error_nm').to_numpy()):9.3f} nm"
        else:  # a stage: one figure per axis
            rms = ", ".join(f"{a} {rms_from(t, table.column(f'{a}_error_nm').to_numpy()):.3f}" for a in props["axes"])
        note = "incomplete" if props["incomplete"] else ""
        kind = (props.get("trajectory") or {}).get("kind", "?")
        print(f"{props['run_id']:<34}{controller_of(props):>11}{kind:>12}{table.num_rows:>8}{rms:>13}  {note}")

    singles = [(p, tb) for p, tb in loaded if len(p["axes"]) == 1]  # the plot is of single axes
    pick = {c: next(((p, tb) for p, tb in reversed(singles) if controller_of(p) == c), None) for c in ("open", "fl")}
    if None in pick.values():
        missing = " and ".join(c for c, v in pick.items() if v is None)
        print(f"no {missing} run among the last {last}: no hysteresis plot (--demo makes one of each)", file=sys.stderr)
        return 2
    fig, (ax_loop, ax_err) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [1, 1.25]})
    styles = {"open": ("tab:orange", "open loop (linear inverse)"), "fl": ("tab:blue", "FL (feedback linearization)")}
    for c, (props, tb) in pick.items():
        color, label = styles[c]
        t = tb.column("t_s").to_numpy()
        v = tb.column("voltage_v").to_numpy()
        y = tb.column("position_nm").to_numpy()
        e = tb.column("error_nm").to_numpy()
        ok = np.isfinite(y) & (t >= SETTLE_S)  # the loop once settled (not the approach from rest)
        rms = rms_from(t, e)
        ax_loop.plot(v[ok], y[ok], color=color, lw=0.8, label=f"{label}: {props['run_id']}")
        ax_err.plot(t * 1e3, e, color=color, lw=0.7, label=f"{label}, rms {rms:.2f} nm from 20 ms")
    ax_loop.set(xlabel="voltage [V]", ylabel="measured position [nm]",
                title="hysteresis loop from 20 ms on: voltage vs position")
    ax_loop.legend(fontsize=7, loc="upper left")
    ax_loop.grid(alpha=0.3)
    ax_err.axvspan(0, SETTLE_S * 1e3, color="0.9", label="first 20 ms (left out of the rms)")
    ax_err.set(xlabel="run time [ms]", ylabel="error: measured − setpoint [nm]", title="tracking error")
    ax_err.legend(fontsize=7, loc="upper right")
    ax_err.grid(alpha=0.3)
    fig.suptitle(f"axis {axis}: {pick['open'][0]['trajectory'].get('kind', '')} runs read back with piezod.runs.load",
                 fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")
    return 0


# -- --demo: two real daemons, one run each -------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demo_run(runs_dir: Path, axis: str, controller: str, work: Path) -> str:
    """Start piezod with ``controller``, run the trapezoid, stop it (SIGTERM closes the recording)."""
    from piezod.client import Client  # the demo drives a daemon; the analysis needs only piezod.runs
    from piezod.runtime.rt import die_with_parent  # the daemon stops (SIGTERM) if this script dies

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = {"axis": axis, "runs_dir": str(runs_dir), "zenoh": {"listen": [endpoint]}, "controller": {"kind": controller},
           "driver_config": {"state_file": str(work / f"sim-{controller}.bin")},
           # open loop tracks the hysteresis badly by design: no tracking-error trip for this demo
           "safety": {"max_error_nm": None} if controller == "open" else {}}
    config = work / f"piezod-{controller}.yaml"
    config.write_text(json.dumps(cfg, indent=1))  # JSON is YAML
    exe = Path(sys.executable).parent / "piezod"
    log = (work / f"piezod-{controller}.log").open("w")
    # READY=1 on a notify socket (as systemd would see it): the daemon then records every run. Its status
    # query answers a little earlier, before the run logger is up, and a run accepted then is not recorded
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(work / f"notify-{controller}"))
    env = {k: v for k, v in os.environ.items() if k != "WATCHDOG_USEC"}
    env.update(NOTIFY_SOCKET=str(work / f"notify-{controller}"), RERUN_ANALYTICS="0")
    proc = subprocess.Popen([str(exe if exe.exists() else shutil.which("piezod") or "piezod"), "--config", str(config)],
                            stdout=log, stderr=subprocess.STDOUT, env=env, preexec_fn=die_with_parent(signal.SIGTERM))
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            notify.settimeout(max(0.01, min(1.0, deadline - time.monotonic())))
            try:
                if b"READY=1" in notify.recv(4096).split(b"\n"):
                    break
            except TimeoutError:
                pass
            if proc.poll() is not None:
                raise RuntimeError(f"piezod exited with {proc.returncode}; see {log.name}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"piezod was not ready within {START_TIMEOUT_S:g} s; see {log.name}")
        with Client(axis, connect=[endpoint]) as c:
            print(f"piezod (controller: {controller}, {c.status()['state']}) on {endpoint}: {DEMO_TRAJECTORY}")
            res = c.run_and_wait(DEMO_TRAJECTORY)
        if not res.finished:
            raise RuntimeError(f"run {res.run['run_id']} did not finish: {res.end_event}")
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=30)
        if code != 0:
            raise RuntimeError(f"piezod exited with {code}; see {log.name}")
        return res.run["run_id"]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
        notify.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs-dir", type=Path, help="the daemon's runs_dir (default ./runs; with --demo a temporary one)")
    p.add_argument("--axis", default="x")
    p.add_argument("--last", type=int, default=10, metavar="N", help="the last N recorded runs (default 10)")
    p.add_argument("--out", type=Path, default=Path("analyze-runs.png"), metavar="FILE.png")
    p.add_argument("--demo", action="store_true", help="first record an open-loop and an FL run with real daemons")
    args = p.parse_args(argv)
    if not args.demo:
        return analyze(args.runs_dir or Path("runs"), args.axis, args.last, args.out)
    with tempfile.TemporaryDirectory(prefix="analyze-runs-") as tmp:
        work = Path(tmp)
        runs_dir = args.runs_dir or work / "runs"
        for controller in ("open", "fl"):
            print(f"recorded run {demo_run(runs_dir, args.axis, controller, work)}")
        print()
        return analyze(runs_dir, args.axis, args.last, args.out)


if __name__ == "__main__":
    sys.exit(main())
