"""docs/bluesky.md as one script: piezod in Bluesky against the simulated rig.

Starts two daemons on loopback ports of their own (an axis ``x`` and the XY stage of
tools/config/sim-stage-xy.yaml), then with a real bluesky RunEngine and piezod.bluesky's
ophyd-async devices: ``bps.mv``, a ``bp.scan`` of the axis (its own readback as the detector), a
``bp.grid_scan`` of the stage, and a fly scan of a raster on the stage, every tick of which comes
back through a document subscriber. The daemons are stopped with SIGTERM (output to its safe value,
exit 0). Needs the bluesky extra: ``pip install 'piezod[bluesky]'``.

    .venv/bin/python tools/examples/bluesky_scan.py
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
STAGE_CONFIG = ROOT / "tools" / "config" / "sim-stage-xy.yaml"
PIEZOD = Path(sys.executable).parent / "piezod"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Daemon:
    """One piezod on the sim, in a directory of its own, tied to this process (SIGTERM if it dies)."""

    def __init__(self, tmp: Path, name: str, cfg: dict) -> None:
        from piezod.testing import tied_popen

        self.dir = tmp / name
        self.dir.mkdir()
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        cfg = {**cfg, "zenoh": {"listen": [self.endpoint]}, "runs_dir": str(self.dir / "runs")}
        (self.dir / "piezod.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
        self.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.notify.bind(str(self.dir / "notify"))
        self.notify.settimeout(120)
        self.log = (self.dir / "piezod.log").open("w")
        self.proc = tied_popen([str(PIEZOD), "--config", str(self.dir / "piezod.yaml")], death_signal=signal.SIGTERM,
                               stdout=self.log, stderr=subprocess.STDOUT,
                               env={**os.environ, "NOTIFY_SOCKET": str(self.dir / "notify")})

    def wait_ready(self) -> None:
        while b"READY=1" not in self.notify.recv(4096):
            pass

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        self.notify.close()
        return self.proc.returncode


class Documents:
    """A document subscriber: every event of every stream, event pages unpacked, by stream name."""

    def __init__(self) -> None:
        self.streams: dict[str, str] = {}  # descriptor uid -> stream name
        self.rows: dict[str, list[dict]] = defaultdict(list)

    def __call__(self, name: str, doc: dict) -> None:
        if name == "start":
            self.streams.clear()
            self.rows.clear()
        elif name == "descriptor":
            self.streams[doc["uid"]] = doc["name"]
        elif name == "event":
            self.rows[self.streams[doc["descriptor"]]].append(doc["data"])
        elif name == "event_page":
            stream = self.streams[doc["descriptor"]]
            keys = list(doc["data"])
            for i in range(len(doc["seq_num"])):
                self.rows[stream].append({k: doc["data"][k][i] for k in keys})


def main() -> int:
    try:
        import bluesky.plan_stubs as bps
        import bluesky.plans as bp
        from bluesky import RunEngine
        from ophyd_async.core import init_devices

        from piezod.bluesky import Flight, PiezodAxis, PiezodStage, fly
    except ImportError as exc:
        print(f"bluesky_scan: {exc.name} is missing: pip install 'piezod[bluesky]'", file=sys.stderr)
        return 2
    stage_cfg = yaml.safe_load(STAGE_CONFIG.read_text())
    with tempfile.TemporaryDirectory(prefix="piezod-bluesky-") as tmp_dir:
        tmp = Path(tmp_dir)
        t0 = time.monotonic()
        daemons = [Daemon(tmp, "x", {"axis": "x", "driver": "sim", "profile": "lab-plate"}),
                   Daemon(tmp, "xy", {k: v for k, v in stage_cfg.items() if k not in ("zenoh", "runs_dir")})]
        axis_d, stage_d = daemons
        try:
            for d in daemons:
                d.wait_ready()
            print(f"piezod: axis x on {axis_d.endpoint}, stage xy (x, y) on {stage_d.endpoint} — ready in "
                  f"{time.monotonic() - t0:.1f} s", flush=True)

            RE = RunEngine({})
            docs = Documents()
            RE.subscribe(docs)
            with init_devices():
                x = PiezodAxis(axis="x", connect=axis_d.endpoint, name="x")
                xy = PiezodStage(stage="xy", axes=("x", "y"), connect=stage_d.endpoint, name="xy")

            RE(bps.mv(x, 25.0))
            located: list[dict] = []

            def where():
                located.append((yield from bps.locate(x)))

            RE(where())
            print(f"bps.mv(x, 25): setpoint {located[0]['setpoint']:g} nm, readback {located[0]['readback']:.3f} nm")

            RE(bp.scan([x], x, 0, 50, 6))
            print("bp.scan([x], x, 0, 50, 6):")
            for row in docs.rows["primary"]:
                print(f"  setpoint {row['x-setpoint']:6.1f} nm   readback {row['x']:8.3f} nm   "
                      f"error {row['x'] - row['x-setpoint']:+.3f} nm")

            RE(bp.grid_scan([xy], xy.x, -50, 50, 3, xy.y, -50, 50, 3))
            worst = max(max(abs(r["xy-x"] - r["xy-x-setpoint"]), abs(r["xy-y"] - r["xy-y-setpoint"]))
                        for r in docs.rows["primary"])
            print(f"bp.grid_scan on the stage: {len(docs.rows['primary'])} points, worst |readback - setpoint| "
                  f"{worst:.3f} nm")

            raster = {"kind": "raster", "fast_axis": "x", "slow_axis": "y", "fast_range_nm": [-100, 100],
                      "slow_range_nm": [-100, 100], "lines": 10, "line_rate_hz": 100}
            RE(fly(xy, Flight(raster)))
            ticks = docs.rows["xy-flight"]
            (metrics,) = docs.rows["xy-flight-metrics"]
            err = [r["xy-x-error_nm"] for r in ticks if math.isfinite(r["xy-x-error_nm"])]
            print(f"fly scan of a raster: run {metrics['xy-run_id']}, {len(ticks)} ticks in stream 'xy-flight' "
                  f"({metrics['xy-outcome']}); rms error {metrics['xy-rms_error_nm']:.3f} nm (x "
                  f"{metrics['xy-x-rms_error_nm']:.3f}, y {metrics['xy-y-rms_error_nm']:.3f}), peak "
                  f"{metrics['xy-peak_voltage_v']:.2f} V; x's error over every tick: max "
                  f"{max(abs(e) for e in err):.2f} nm")
            x.close()
            xy.close()
        finally:
            codes = [d.stop() for d in daemons]
        print(f"piezod stopped (SIGTERM): exit codes {codes}")
        for d, code in zip(daemons, codes, strict=True):
            if code != 0:
                print((d.dir / "piezod.log").read_text(errors="replace")[-2000:], file=sys.stderr)
        return 0 if codes == [0, 0] else 1


if __name__ == "__main__":
    sys.exit(main())
