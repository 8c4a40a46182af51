"""make demo, the stage part: a real piezod on the 2-axis simulated stage (tools/config/sim-stage-xy.yaml:
X and Y ticked in one loop, 2 % of X's motion coupled into Y), a raster and a Lissajous figure run
through piezod.client, each axis's RMS tracking error printed, and the XY paths plotted.

    python tools/demo_stage.py [--out demo/stage-xy.png]

The daemon runs from a temporary copy of the configuration (a free port, a temporary runs_dir) and
is stopped with SIGTERM, which must exit 0. Errors are from 20 ms into each run on, as the daemon's
run metrics (the stage's 20 ms approach to the path's start is left out).
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import matplotlib
import numpy as np
import yaml

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from piezod.client import Client, ClientError  # noqa: E402
from piezod.plotting import save  # noqa: E402
from piezod.testing import tied_popen  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "tools" / "config" / "sim-stage-xy.yaml"
SCANS = ("raster", "lissajous")
SETTLE_S = 0.02  # piezod.runlog.logger.SETTLE_S
START_TIMEOUT_S = 30.0
SETTLE_AFTER_START_S = 1.0  # a daemon that just started misses more deadlines for its first second


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(stage: str, endpoint: str, proc: subprocess.Popen, log_path: Path) -> float:
    """Poll the daemon's status until it answers; the seconds it took."""
    t0 = time.monotonic()
    with Client(stage, connect=[endpoint], timeout_s=1.0) as c:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"piezod exited with {proc.returncode} while starting:\n"
                                   + log_path.read_text(errors="replace")[-2000:])
            try:
                st = c.status()
                if st.get("state") not in (None, "starting"):
                    return time.monotonic() - t0
            except ClientError:
                pass
            if time.monotonic() - t0 > START_TIMEOUT_S:
                raise RuntimeError(f"piezod did not answer within {START_TIMEOUT_S:g} s")
            time.sleep(0.2)


def scan_figures(res) -> dict[str, tuple[float, float]]:
    """{axis: (rms nm, max nm)} from SETTLE_S into the run on."""
    out = {}
    for axis, cols in res.axes.items():
        t = cols["t_s"] - cols["t_s"][0]
        e = cols["error_nm"]
        keep = (t >= SETTLE_S) & np.isfinite(e)
        out[axis] = (float(np.sqrt(np.mean(e[keep] ** 2))), float(np.max(np.abs(e[keep]))))
    return out


def missed_ticks(res, dt_s: float) -> int:
    """Deadlines the loop skipped during the run (gaps in its ticks' times)."""
    t = res.axes["x"]["t_s"]
    return int(np.sum(np.maximum(np.rint(np.diff(t) / dt_s) - 1, 0)))


def plot(path: Path, results: dict) -> Path:
    fig, panels = plt.subplots(1, len(results), figsize=(6 * len(results), 6), layout="constrained")
    for ax, (kind, (res, figs)) in zip(np.atleast_1d(panels), results.items(), strict=True):
        x, y = res.axes["x"], res.axes["y"]
        t = x["t_s"] - x["t_s"][0]
        scan = t >= SETTLE_S
        ax.plot(x["setpoint_nm"][scan], y["setpoint_nm"][scan], color="0.65", lw=2.5, label="setpoint")
        ax.plot(x["position_nm"][scan], y["position_nm"][scan], color="tab:blue", lw=0.7, label="measured")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [nm]")
        ax.set_ylabel("y [nm]")
        ax.set_title(f"{kind}: rms error x {figs['x'][0]:.2f} nm, y {figs['y'][0]:.2f} nm")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    fig.suptitle("piezod stage xy (sim, FL at 10 kHz; y couples 2 % of x)")
    path.parent.mkdir(parents=True, exist_ok=True)
    return save(fig, path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="demo/stage-xy.png", help="the plot (PNG)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="piezod-stage-demo-") as tmp_dir:
        tmp = Path(tmp_dir)
        cfg = yaml.safe_load(CONFIG.read_text())
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        cfg["zenoh"] = {"listen": [endpoint]}
        cfg["runs_dir"] = str(tmp / "runs")
        cfg_path = tmp / "sim-stage-xy.yaml"
        cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
        stage = cfg["stage"]
        piezod = Path(sys.executable).parent / "piezod"
        log_path = tmp / "piezod.log"
        print(f"starting piezod, stage {stage!r} of {', '.join(cfg['axes'])} ({CONFIG.relative_to(ROOT)}) on "
              f"{endpoint} …", flush=True)
        with log_path.open("w") as log:
            # SIGTERM to the daemon if this process dies, however it dies: an orderly stop, output to safe
            proc = tied_popen([str(piezod), "--config", str(cfg_path)], death_signal=signal.SIGTERM, stdout=log,
                              stderr=subprocess.STDOUT)
            try:
                print(f"piezod answers ({wait_ready(stage, endpoint, proc, log_path):.1f} s)", flush=True)
                time.sleep(SETTLE_AFTER_START_S)
                results = {}
                with Client(stage, connect=[endpoint]) as c:
                    dt_s = 1.0 / float(c.status()["rate_hz"])
                    for kind in SCANS:
                        res = c.run_and_wait(kind)
                        if not res.finished:
                            raise RuntimeError(f"{kind}: the run ended early: {res.end_event}")
                        figs = scan_figures(res)
                        results[kind] = (res, figs)
                        spec = res.run["trajectory"]
                        print(f"  {kind:<10} {res.seq.size:>5} ticks ({spec['duration_s'] * 1e3:g} ms + "
                              f"{spec.get('approach_s', 0.0) * 1e3:g} ms approach): rms error "
                              + ", ".join(f"{a} {r:.3f} nm (max {m:.2f})" for a, (r, m) in figs.items())
                              + f"; {missed_ticks(res, dt_s)} deadlines missed", flush=True)
                    st = c.status()
                loop = st.get("loop", {})
                print(f"  loop: {loop.get('ticks')} ticks, {loop.get('missed')} missed deadlines since it started "
                      "(the shipped config: normal priority, unpinned; a missed deadline skips the reference "
                      "ahead: the straight chords in the plot)")
                out = plot(Path(args.out), results)
                print(f"plot: {out}")
            finally:
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
                    try:
                        proc.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
        code = proc.returncode
        print(f"piezod stopped (SIGTERM): exit code {code}")
        if code != 0:
            print(log_path.read_text(errors="replace")[-2000:], file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
