"""A manual hardware-in-the-loop check of a real rig: run on the lab PC, daemon stopped.

    .venv/bin/python tools/hil_check.py --config /etc/piezod/x.yaml [--move-nm 20]

Steps, each printed PASS/FAIL: device found; AO range programmed and enforced by the card; AI noise
at rest; loop timing on the DAQ clock; a short closed-loop move and back. Exit 0 when all pass.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from piezod.config import load_config
from piezod.control import make_controller
from piezod.driver import create_driver
from piezod.model.profile import load_profile
from piezod.runtime.loop import LoopCore, SafetyLimits
from piezod.runtime.ring import SampleRing


def step(name: str, ok: bool, detail: str) -> bool:
    print(f"[{'PASS' if ok else 'FAIL'}] {name}: {detail}", flush=True)
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--move-nm", type=float, default=20.0)
    ap.add_argument("--noise-limit-nm", type=float, default=3.0)
    args = ap.parse_args()
    cfg = load_config(args.config)
    results = []
    d = create_driver(cfg.driver)
    try:
        caps = d.open(cfg.driver_config)
    except Exception as exc:  # noqa: BLE001 - the message is the diagnosis
        step("device found", False, str(exc))
        return 1
    results.append(step("device found", True, f"{cfg.driver} opened; range {caps.voltage_range_v} V, "
                        f"rate {caps.max_tick_rate_hz:g} Hz, hardware clock {caps.hardware_clock}"))
    ao = getattr(d, "_ao", None)
    if ao is not None:
        lo, hi = d.config.ao_limits_v
        try:
            ao.write(hi + 0.5)
            results.append(step("AO range", False, f"the card accepted {hi + 0.5} V beyond the task's {hi} V limit"))
        except Exception as exc:  # noqa: BLE001
            results.append(step("AO range", True, f"limits [{lo}, {hi}] V in the task; beyond refused ({exc!s:.60})"))
    d.start()
    dt = 1.0 / cfg.rate_hz
    ys, late, host = [], 0, []
    for k in range(int(cfg.rate_hz)):
        t0 = time.perf_counter()
        t = d.wait_tick() if caps.hardware_clock else k * dt
        r = d.read(t, dt)
        host.append(time.perf_counter() - t0)
        if not r.ok:
            late += 1
        ys.append(d.position_nm)
    y = np.asarray(ys)
    noise = float(np.nanstd(y))
    results.append(step("AI noise at rest", noise <= args.noise_limit_nm, f"{noise:.3f} nm rms over 1 s"))
    results.append(step("loop timing", late == 0, f"{late} late or failed reads in {len(ys)} ticks; host-side "
                        f"tick p99 {np.percentile(host, 99) * 1e6:.0f} us"))
    prof = load_profile(cfg.profile)
    ctrl = make_controller("fl", prof, dt)
    x0 = d.voltage_v
    ctrl.reset(x0, math.nan, dt)
    base = float(np.nanmean(y[-100:]))
    n = int(0.2 * cfg.rate_hz)
    ref = np.concatenate([np.full(n, base + args.move_nm), np.full(n + 1, base)])
    core = LoopCore(d, ctrl, ref, dt, SafetyLimits(*caps.voltage_range_v, safe_voltage_v=caps.safe_voltage_v),
                    SampleRing(ref.size), x0_v=x0)
    for k in range(ref.size - 1):
        t = d.wait_tick() if caps.hardware_clock else k * dt
        core.tick(k, t)
        core.commit()
    cols = core.ring.columns()
    err = cols["position_nm"] - cols["setpoint_nm"]
    settle = np.r_[np.arange(n // 2, n), np.arange(n + n // 2, 2 * n)]
    rms = float(np.sqrt(np.nanmean(err[settle] ** 2)))
    results.append(step("closed-loop move", rms <= max(2 * noise, 1.0),
                        f"{args.move_nm:g} nm and back: error {rms:.3f} nm rms after settling"))
    d.close()
    print("all steps passed" if all(results) else "some steps FAILED")
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
