"""make demo, the daemon part: start piezod on the simulated rig, run the seed's two experiments
through piezod.client with live progress, print the results, stop the daemon cleanly."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from piezod.client import Client
from piezod.testing import tied_popen

RUNS = [
    ("Trajectory 1: square 0-10 nm (seed Fig. 10)", {"kind": "square", "duration_s": 0.2}),
    ("Trajectory 2: trapezoid +-100 nm (seed Fig. 11)", {"kind": "trapezoid", "duration_s": 0.2}),
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    tmp = Path(tempfile.mkdtemp(prefix="piezod-demo-"))
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp / "notify"))
    notify.settimeout(120)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    piezod = Path(sys.executable).parent / "piezod"
    log = (tmp / "piezod.log").open("w")
    print(f"starting piezod (sim driver, lab-plate profile, FL at 10 kHz) on {endpoint} …", flush=True)
    t0 = time.monotonic()
    # SIGTERM to the daemon if this process dies, however it dies: an orderly stop, output to safe
    proc = tied_popen([str(piezod), "--listen", endpoint, "--axis", "x"], death_signal=signal.SIGTERM, stdout=log,
                      stderr=subprocess.STDOUT, env={**os.environ, "NOTIFY_SOCKET": str(tmp / "notify")})
    try:
        while b"READY=1" not in notify.recv(4096):
            pass
        print(f"piezod is ready ({time.monotonic() - t0:.1f} s)\n")
        results = []
        with Client("x", connect=[endpoint]) as c:
            for title, spec in RUNS:
                print(title)
                last = [0.0]

                def progress(batch, last=last):
                    now = time.monotonic()
                    e = batch["error_nm"][np.isfinite(batch["error_nm"])]
                    if now - last[0] > 0.05 and e.size:
                        print(f"  t = {batch['t_s'][-1]:8.3f} s  |error| rms {math.sqrt((e**2).mean()):7.3f} nm  "
                              f"voltage {batch['voltage_v'][-1]:+7.3f} V", flush=True)
                        last[0] = now

                res = c.run_and_wait(spec, on_progress=progress)
                tm = res.telemetry
                t = tm["t_s"] - tm["t_s"][0]
                e = tm["error_nm"]
                steady = (t >= 0.02) & np.isfinite(e)
                results.append((title, res, float(np.sqrt(np.mean(e[steady] ** 2))), float(np.max(np.abs(e[steady]))),
                                float(np.max(np.abs(tm["voltage_v"])))))
                print(f"  {res.end_event['kind']}: {res.seq.size} ticks, every one received "
                      f"(sequence {res.seq[0]}..{res.seq[-1]})\n")
            st = c.status()
        print(f"{'run':<50}{'rms error':>12}{'max error':>12}{'peak V':>9}")
        for title, _res, rms, mx, pv in results:
            print(f"{title:<50}{rms:>9.3f} nm{mx:>9.3f} nm{pv:>9.3f}")
        print(f"\n(after the first 20 ms; sensor noise 1/3 nm rms.) Loop: {st['loop']['ticks']} ticks, "
              f"{st['loop']['missed']} missed deadlines.")
        print("\nstopping piezod (SIGTERM: output to its safe value) …")
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=10)
        print(f"piezod exited with {code}.")
        print("Each run is recorded for the Rerun viewer; open one with:")
        for _, r, *_ in results:
            print(f"  rerun {os.path.relpath(r.run['file'])}    "
                  f"(or: .venv/bin/piezoctl replay --runs-dir runs {r.run['run_id']})")
        return 0 if code == 0 else 1
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
        notify.close()


if __name__ == "__main__":
    sys.exit(main())
