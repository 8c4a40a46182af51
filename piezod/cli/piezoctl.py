"""piezoctl: the command-line client of a running piezod (built on piezod.client).

    piezoctl [--axis NAME | --stage NAME] [--connect ENDPOINT] [--zenoh-config FILE] [--timeout S] [--json]
             COMMAND [--json]

    status                           state, fault, profile, loop statistics, current run
    run TRAJECTORY [--follow] [--start-at UNIX]
                                     square | trapezoid | raster | spiral | lissajous | a YAML/JSON/CSV file
    stop | hold | estop | reset
    stream [SOURCE]                  setpoints from a file (or - for stdin), one a line
    runs                             the run index
    replay RUN_ID [--print] [--web [--web-port P] [--data-port P]] [--runs-dir DIR]
                                     open a run's recording in the Rerun viewer
    alive                            the daemons up
    export RUN_ID --format F --out FILE [--runs-dir DIR]
                                     a run's data as parquet, csv, hdf5 or npz
    calibrate [--range LO:HI] [--cycles N] [--points P] [--rate HZ] [--seed S]
    profile list | show NAME | use NAME

--axis (or --stage) names the daemon; without it piezoctl asks which daemons are up and takes the
only one (or ``x`` among several).

Exit codes: 0 ok, 1 the daemon refused, did not answer in time (``timeout``) or a run did not
finish, or the router or daemon refused this client itself (``auth_failed``: its user and
password, or its TLS certificate — docs/deployment.md), 2 bad input or no daemon. A reply that
is not piezod's JSON — Zenoh's own "Timeout" — is reported as what it is ("no answer from
piezod/x/run within 5 s"), never as a JSON error.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

from piezod import __version__
from piezod.cli import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, join_ranges

# refusals of what the user gave (exit 2); the rest — busy, in_fault, timeout, ... — exit 1
BAD_INPUT_CODES = ("no_daemon", "trajectory", "bad_json", "bad_field", "schema", "bad_request", "too_large",
                   "unknown_command", "no_such_profile", "bad_profile", "bad_name")


def _print(doc, as_json: bool) -> None:
    if as_json:
        print(json.dumps(doc, indent=2))
        return
    if isinstance(doc, dict):
        keys = [k for k in doc if k != "schema"]
        width = max((len(str(k)) for k in keys), default=0) + 2  # a key never runs into its value
        for k in keys:
            v = doc[k]
            print(f"{str(k):<{width}}{json.dumps(v) if isinstance(v, dict | list) else v}")
    else:
        print(doc)


def cmd_run(c, args) -> int:
    if not args.follow:
        _print(c.run(args.trajectory, args.start_at), args.json)
        return EXIT_OK
    last = [time.monotonic()]

    def progress(batch):
        now = time.monotonic()
        if now - last[0] >= 0.25 and batch.n and not args.json:
            e = batch["error_nm"]
            ok = e[e == e]
            rms = float(math.sqrt((ok**2).mean())) if ok.size else float("nan")
            print(f"  t = {batch['t_s'][-1]:9.3f} s   error rms {rms:8.3f} nm   "
                  f"voltage {batch['voltage_v'][-1]:7.3f} V", flush=True)
            last[0] = now

    from piezod.control.metrics import RunFigures, combined

    res = c.run_and_wait(args.trajectory, args.start_at, on_progress=progress)
    # the figures as the run index's metrics: the same module, from SETTLE_S after the first tick
    t = res.telemetry["t_s"]
    figures = {}
    for a, cols in (res.axes or {"": res.telemetry}).items():
        figures[a] = RunFigures(float(t[0]) if t.size else 0.0)
        figures[a].add(t, cols["error_nm"], cols["voltage_v"])
    summary = {"run_id": res.run["run_id"], "end": res.end_event["kind"], "cause": res.end_event.get("cause"),
               "fault": res.end_event.get("fault"), "ticks": int(res.seq.size), **combined(figures.values())}
    if res.axes:  # a stage: every axis's figures; the top level's are over all of them together
        summary["axes"] = {a: f.doc() for a, f in figures.items()}
    _print(summary, args.json)
    return EXIT_OK if res.finished else EXIT_FAILED


def cmd_stream(c, args) -> int:
    """Stream setpoints [nm], one per line, from a file or stdin, paced by an optional leading t_s:
    'position_nm' or 't_s,position_nm' for a single axis; on a stage one value per axis in its
    order ('x_nm,y_nm' or 't_s,x_nm,y_nm'). A line that is not that ends the stream: the axis (the
    stage) is told to hold, and the exit code is 2; so does a line longer than 4 KiB, binary or not
    UTF-8 (``piezod.inputs.bounded_lines``: a line is read up to its bound, never further)."""
    from piezod import inputs

    name = args.source if args.source and args.source != "-" else "<stdin>"
    try:  # a FIFO may be a source: its open waits for a writer, as any reader's does
        src = open(args.source, "rb") if name != "<stdin>" else sys.stdin.buffer
    except OSError as exc:
        print(f"piezoctl stream: {args.source}: cannot be read: {exc.strerror}", file=sys.stderr)
        return EXIT_BAD_INPUT
    axes = list(c.status().get("axes") or [])
    n = len(axes) if len(axes) > 1 else 1
    what = f"'{','.join(a + '_nm' for a in axes)}' or 't_s,{','.join(a + '_nm' for a in axes)}'" if n > 1 else (
        "'position_nm' or 't_s,position_nm'")
    _print(c.stream(), args.json)
    t0 = time.monotonic()
    last = None
    lines = inputs.bounded_lines(src, inputs.SETPOINT_LINE_BYTES, name)
    while True:
        try:
            number, line = next(lines, (0, None))
        except inputs.InputError as exc:
            c.hold()
            print(f"piezoctl stream: {exc}; the axis holds", file=sys.stderr)
            return EXIT_BAD_INPUT
        if line is None:
            break
        line = line.strip()
        if not line or line.startswith(("#", "t_s", "position_nm")) or (n > 1 and line.startswith(f"{axes[0]}_nm")):
            continue  # a comment or a header
        parts = line.split(",")
        try:
            values = [float(p) for p in parts]
            if len(values) not in (n, n + 1) or not all(math.isfinite(v) for v in values):
                raise ValueError
        except ValueError:
            c.hold()
            print(f"piezoctl stream: line {number}: {line[:80]!r} is not {what} (finite numbers); "
                  "the axis holds", file=sys.stderr)
            return EXIT_BAD_INPUT
        if len(values) == n + 1:
            delay = t0 + values[0] - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            values = values[1:]
        last = dict(zip(axes, values, strict=True)) if n > 1 else values[0]
        c.setpoint(last)
    if last is not None:
        _settle(c, last, axes if n > 1 else None)
    _print(c.hold(), args.json)
    return EXIT_OK


SETTLE_TIMEOUT_S = 1.0


def _settle(c, last, axes, timeout_s: float = SETTLE_TIMEOUT_S) -> None:
    """Wait (≤ timeout_s) until the daemon has applied the stream's last setpoint before the hold.
    A setpoint is a put and hold a query: they travel apart, so a hold sent right after the last put
    can overtake it and freeze the line before. The put is repeated each status round trip (setpoints
    coalesce, the newest wins); a setpoint the daemon changed (clamped to reach) ends the wait at the
    timeout, and the hold then keeps what the daemon applied."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = c.status()
        if axes is None:
            applied = st.get("setpoint_nm") == last
        else:
            have = st.get("axes") or {}
            applied = all((have.get(a) or {}).get("setpoint_nm") == v for a, v in last.items())
        if applied:
            return
        c.setpoint(last)


def has_display() -> bool:
    """A graphical session the native viewer can open a window in (Linux: X11 or Wayland)."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


WEB_PORT, DATA_PORT = 9090, 9876  # Rerun's own defaults for --serve-web (its viewer, its gRPC server)


def cmd_replay(c, args) -> int:
    if args.runs_dir:
        from piezod.runlog.index import RunIndex

        runs = RunIndex(args.runs_dir, args.axis or "x").runs()
    else:
        runs = c.runs()
    entry = next((r for r in runs if r["run_id"] == args.run_id), None)
    if entry is None or not entry.get("file"):
        known = ", ".join(r["run_id"] for r in runs[-5:]) or "none"
        print(f"piezoctl replay: no recording for run {args.run_id!r}; latest runs: {known}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from piezod.runlog.disk import fit_path
    from piezod.runlog.repair import rerun_cli

    # a calibration run's fitted model, in its companion file: the same recording in the viewer
    files = [entry["file"]] + ([str(fit_path(entry["file"]))] if fit_path(entry["file"]).is_file() else [])
    # the binary itself, not its Python wrapper (which would start it as a child of its own): exec'd
    # (the native viewer) it keeps this process's death signal; the web viewer is a child that dies
    # with this process (piezod.runlog.webview) — either way a viewer started by a panel or a test dies with it
    rerun = rerun_cli()
    exe = str(rerun) if rerun.exists() else "rerun"
    web = ["--serve-web", "--bind", "127.0.0.1"]
    if args.web_port != WEB_PORT:
        web += ["--web-viewer-port", str(args.web_port)]
    if args.data_port != DATA_PORT:
        web += ["--port", str(args.data_port)]
    if args.print:  # what to run by hand (Rerun's own server: docs/runlog.md#the-web-viewer)
        print(f"rerun {' '.join(web) + ' ' if args.web else ''}{' '.join(files)}")
        return EXIT_OK
    if args.web:  # the browser viewer, on this host only: forward both ports to look from another PC
        from piezod.runlog import webview

        def announce(url: str) -> None:
            print(f"piezoctl replay: the web viewer of {entry['file']} on {url} (Ctrl-C ends it)",
                  file=sys.stderr, flush=True)

        try:
            rc = webview.serve(exe, [Path(f) for f in files], args.web_port, args.data_port, announce)
        except OSError as exc:
            print(f"piezoctl replay: cannot serve the web viewer: {exc} (--web-port {args.web_port}, "
                  f"--data-port {args.data_port})", file=sys.stderr)
            return EXIT_FAILED
        return EXIT_OK if rc == 0 else EXIT_FAILED
    if not has_display():
        print(f"piezoctl replay: no display is available here (neither DISPLAY nor WAYLAND_DISPLAY is set), so the "
              f"Rerun viewer cannot open a window. Use --web for the browser viewer on http://127.0.0.1:9090, or "
              f"--print for the command to run where there is a display (with the file: {entry['file']})",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    os.execvp(exe, [exe, *files])
    return EXIT_FAILED


CAL_END = ("calibration_done", "calibration_rejected", "calibration_failed", "calibration_cancelled")


def cmd_calibrate(c, args) -> int:
    """Start a calibration and follow it to its end: a line for the collect, then a progress bar
    (tqdm) of the swarm's iterations with the best RMSE; exit 0 with a stored profile, 1 when it was
    rejected, failed or cancelled."""
    import queue

    from tqdm import tqdm

    range_v = None
    if args.range:
        lo, hi = (float(v) for v in args.range.split(":"))
        range_v = (lo, hi)
    events: queue.Queue = queue.Queue()
    sub = c.on_events(events.put)
    try:
        acc = c.calibrate(range_v, args.cycles, args.points, args.rate, args.seed)
        run_id = acc["run_id"]
        if not args.json:
            print(f"calibration {run_id}: collecting {acc['duration_s']:.3g} s of excitation, open loop",
                  file=sys.stderr)
        bar = None
        silent, last = 0, None
        while True:
            try:
                ev = events.get(timeout=max(60.0, 3 * acc["duration_s"]))
            except queue.Empty:
                # a silent minute is a busy machine (the worker's start and first PSO iteration on a
                # loaded CPU) as long as the daemon still names this calibration as in progress; ten
                # silent minutes without its phase or iteration moving are a stalled worker
                cal = c.status().get("calibration")
                if isinstance(cal, dict) and cal.get("run_id") == run_id:
                    now = (cal.get("phase"), cal.get("iteration"))
                    silent = silent + 1 if now == last else 0
                    last = now
                    if silent < 10:
                        continue
                    print(f"piezoctl: calibration {run_id} is {now[0]} but has not moved for ten minutes "
                          "(a stalled worker?); see status", file=sys.stderr)
                    return EXIT_FAILED
                print(f"piezoctl: calibration {run_id} is no longer in progress and no event said how it "
                      "ended; see piezoctl runs", file=sys.stderr)
                return EXIT_FAILED
            if ev["kind"] == "shutdown":  # the daemon ended without a word on this calibration (an older one)
                if bar is not None:
                    bar.close()
                print(f"piezoctl: the daemon shut down during calibration {run_id}", file=sys.stderr)
                return EXIT_FAILED
            if ev.get("run_id") != run_id:
                continue
            if ev["kind"] == "calibration" and ev.get("phase") == "identifying" and bar is None and not args.json:
                bar = tqdm(total=40, desc="identifying", unit="it", file=sys.stderr)
            if ev["kind"] == "calibration" and ev.get("iteration") and bar is not None:
                bar.total = ev["iters"]
                bar.n = ev["iteration"]
                bar.set_postfix_str(f"best {ev['best_rmse_nm']:.4g} nm")
                bar.refresh()
            if ev["kind"] in CAL_END:
                if bar is not None:
                    bar.close()
                _print(ev, args.json) if args.json else print(ev["text"])
                return EXIT_OK if ev["kind"] == "calibration_done" else EXIT_FAILED
    finally:
        try:
            sub.undeclare()
        except Exception:  # noqa: BLE001 - the session may already be closing
            pass


def cmd_profile(c, args) -> int:
    if args.profile_op == "list":
        doc = c.profiles()
        if args.json:
            _print(doc, True)
            return EXIT_OK
        print(f"store {doc['dir']}; running {doc['running']}" + (f" (store: {doc['active']})" if doc["active"] else
                                                                  " (the configured profile)"))
        for p in doc["profiles"]:
            mark = "*" if p["active"] else " "
            if p["ok"]:
                fit = p.get("fit") or {}
                rmse = f", fit {fit['rmse_nm']:.4g} nm" if isinstance(fit.get("rmse_nm"), int | float) else ""
                mode = f", mode {p['mode']['frequency_hz']:.5g} Hz" if p.get("mode") else ""
                print(f"{mark} {p['name']}  ({p['profile']}{rmse}{mode})")
            else:
                print(f"{mark} {p['name']}  UNUSABLE: {p['error']}")
        return EXIT_OK
    if args.profile_op == "show":
        _print(c.profile_show(args.name), True)
        return EXIT_OK
    _print(c.profile_use(args.name), args.json)
    return EXIT_OK


def _daemons_up(c, timeout_s: float) -> list[str]:
    """The daemons' names from their liveliness tokens; a session just opened may not have reached
    its peer yet, so ask again (every 50 ms) until one answers or timeout_s has passed."""
    deadline = time.monotonic() + timeout_s
    while True:
        up = c.alive()
        if up or time.monotonic() >= deadline:
            return up
        time.sleep(0.05)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="piezoctl", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"piezoctl {__version__}")
    p.add_argument("--axis", "--stage", dest="axis", metavar="NAME",
                   help="the daemon's axis or stage name (default: the only daemon up, else x)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="default tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-config", metavar="FILE")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S")
    p.add_argument("--json", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("status", help="state, profile, controller, loop statistics, current run")
    r = sub.add_parser("run", help="submit a trajectory (square, trapezoid, or a YAML/JSON/CSV file)")
    r.add_argument("trajectory")
    r.add_argument("--follow", action="store_true", help="show progress and the live error; wait for the end")
    r.add_argument("--start-at", type=float, metavar="UNIX", help="start at this unix time (several axes together)")
    for name in ("stop", "hold", "estop", "reset"):
        sub.add_parser(name, help=f"{name} the axis")
    s = sub.add_parser("stream", help="stream setpoints from a file or stdin (one per line, or t_s,position_nm)")
    s.add_argument("source", nargs="?", default="-", metavar="SOURCE", help="a file, or - for stdin (default)")
    sub.add_parser("runs", help="the run index")
    rp = sub.add_parser("replay", help="open a run's recording in the Rerun viewer")
    rp.add_argument("run_id")
    rp.add_argument("--print", action="store_true", help="print the command instead of running it")
    rp.add_argument("--web", action="store_true", help="the browser viewer (http://127.0.0.1:9090), e.g. headless")
    rp.add_argument("--runs-dir", metavar="DIR", help="read the run index here instead of asking the daemon")
    rp.add_argument("--web-port", type=int, default=WEB_PORT, metavar="PORT",
                    help=f"with --web: the viewer's HTTP port (default {WEB_PORT})")
    rp.add_argument("--data-port", "--grpc-port", dest="data_port", type=int, default=DATA_PORT, metavar="PORT",
                    help=f"with --web: the port the viewer reads the recording from (default {DATA_PORT}; "
                         f"--grpc-port: its older name)")
    sub.add_parser("alive", help="the axes whose daemons are up")
    from piezod.cli import export

    export.add_arguments(sub.add_parser("export", help="a run's data as Parquet, CSV, HDF5 or npz (docs/analysis.md)"))
    cal = sub.add_parser("calibrate", help="identify a profile through the daemon: excitation, PSO, check, store")
    cal.add_argument("--range", metavar="LO:HI", help="voltage range [V] (default: the axis's output range)")
    cal.add_argument("--cycles", type=int, help="full-range cycles before the minor loops (default 2)")
    cal.add_argument("--points", type=int, help="samples per full-range sweep (default 1000)")
    cal.add_argument("--rate", type=float, metavar="HZ", help="sample rate of the excitation (default 1000)")
    cal.add_argument("--seed", type=int, help="the swarm's seed (default 0)")
    pr = sub.add_parser("profile", help="the axis's profile store: list, show NAME, use NAME")
    prs = pr.add_subparsers(dest="profile_op", required=True)
    prs.add_parser("list", help="the stored profiles, the active one marked")
    prs.add_parser("show", help="a stored profile, in its file's own structure").add_argument("name")
    prs.add_parser("use", help="make a stored profile the axis's (idle only; survives a restart)").add_argument("name")
    for sp in [*sub.choices.values(), *prs.choices.values()]:
        sp.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help="JSON output")
    return p


def check_trajectory_file(name: str) -> str | None:
    """Why ``piezoctl run NAME`` cannot use a trajectory file, before any daemon is asked: the file
    is read within its bounds and parsed (``piezod.control.trajectory.read_spec_file``: a regular
    file, YAML of at most 1 MiB, JSON and CSV of at most 16 MiB); None for a shipped name or a
    file that reads. What the spec means is the daemon's axes' to judge."""
    from piezod.client import STAGE_NAMES
    from piezod.control.trajectory import PAPER, TrajectoryError, read_spec_file

    if name in PAPER or name in STAGE_NAMES:
        return None
    try:
        read_spec_file(name)
    except TrajectoryError as exc:
        return str(exc)
    return None


def main(argv: list[str] | None = None) -> int:
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    args = build_parser().parse_args(join_ranges(sys.argv[1:] if argv is None else argv))
    if args.command == "run":
        why = check_trajectory_file(args.trajectory)
        if why is not None:
            print(f"piezoctl: error: {why}", file=sys.stderr)
            return EXIT_BAD_INPUT
    from piezod.client import Client, ClientError

    if args.command == "export" and args.runs_dir:  # local files only: no daemon needed
        from piezod.cli import export

        return export.run(args, None)
    try:
        with Client(args.axis or "x", args.connect, args.zenoh_config, timeout_s=args.timeout) as c:
            if args.axis is None and args.command not in ("alive", "replay"):
                up = _daemons_up(c, args.timeout)
                if not up:  # the same answer status gives for a daemon that is not there, in one timeout
                    where = ", ".join(args.connect or ["tcp/127.0.0.1:7447"])
                    raise ClientError("no_daemon", f"no piezod is up at {where}: no daemon announced itself within "
                                                   f"{args.timeout:g} s (is the daemon up, the endpoint reachable?)")
                c.axis = up[0] if len(up) == 1 else "x"
            if args.command == "run" and args.follow:
                c.status()  # a daemon that is not there is named by status (no_daemon), not by what follows
            if args.command == "status":
                _print(c.status(), args.json)
            elif args.command == "run":
                return cmd_run(c, args)
            elif args.command in ("stop", "hold", "estop", "reset"):
                _print(c.command(args.command), args.json)
            elif args.command == "stream":
                return cmd_stream(c, args)
            elif args.command == "runs":
                _print({"runs": c.runs()}, True)
            elif args.command == "replay":
                return cmd_replay(c, args)
            elif args.command == "alive":
                _print({"axes": c.alive()}, args.json)
            elif args.command == "profile":
                return cmd_profile(c, args)
            elif args.command == "calibrate":
                return cmd_calibrate(c, args)
            elif args.command == "export":
                from piezod.cli import export

                return export.run(args, c)
    except ClientError as exc:
        print(f"piezoctl: {exc}" + (f" (field {exc.field})" if exc.field else ""), file=sys.stderr)
        return EXIT_BAD_INPUT if exc.code in BAD_INPUT_CODES else EXIT_FAILED
    except (OSError, ValueError) as exc:
        print(f"piezoctl: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception as exc:  # noqa: BLE001 - e.g. a trajectory file that does not parse
        print(f"piezoctl: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
