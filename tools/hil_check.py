"""A manual hardware-in-the-loop check of a real rig: run on the lab PC, daemon stopped.

    .venv/bin/python tools/hil_check.py --config /etc/piezod/x.yaml [--move-nm 20]
    .venv/bin/python tools/hil_check.py --config /etc/piezod/xy.yaml --axis y   (a stage: one axis at a time)

Steps, each printed PASS/FAIL. Before anything touches an output: the driver can run here (for
nidaqmx: the package and the NI-DAQmx runtime; the runtime's version and every device, with whether
it supports hardware-timed single point and AO watchdog expiration states); the configured device
is among them and supports what the config asks. Then: device found (opened, the safe output
written); AO range programmed and enforced by the card; AI noise at rest; loop timing on the DAQ
clock; a short closed-loop move and back. Exit 0 when all pass, 1 when a check fails, 2 when the
config or the host cannot run the driver (no NI-DAQmx runtime: the message says what to install).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from piezod.config import ConfigError, axis_configs, load_config
from piezod.control import make_controller
from piezod.driver import DriverConfigError, DriverNotFoundError, driver_class
from piezod.model.profile import load_profile
from piezod.runtime.loop import LoopCore, SafetyLimits
from piezod.runtime.ring import SampleRing


def step(name: str, ok: bool, detail: str) -> bool:
    print(f"[{'PASS' if ok else 'FAIL'}] {name}: {detail}", flush=True)
    return ok


def nidaqmx_survey(cfg) -> bool | None:
    """The NI-DAQmx host before any output is touched. None: the runtime is missing (exit 2)."""
    from piezod_nidaqmx.config import parse
    from piezod_nidaqmx.survey import survey

    host = survey(cfg.driver_config)
    if host.runtime_problem is not None:
        step("NI-DAQmx runtime", False, host.runtime_problem)
        return None
    step("NI-DAQmx runtime", True, f"version {host.driver_version}; {len(host.devices)} device(s)")
    for dev in host.devices:
        print(f"         {dev.line()}", flush=True)
    dc = parse(cfg.driver_config)
    name = dc.device
    dev = host.device(name)
    if dev is None:
        return step("configured device", False, f"device {name!r} not found; devices on this host: "
                    f"{', '.join(d.name for d in host.devices) or 'none'}")
    if dc.timing == "hw_single_point" and dev.hw_single_point is False:
        return step("configured device", False, f"timing: hw_single_point, but {name} has no hardware-timed "
                    f"single point: set timing: on_demand (and realtime.clock: realtime)")
    if dc.watchdog.enabled is True and dev.ao_watchdog is False:
        return step("configured device", False, f"watchdog.enabled: true, but {name} has no AO watchdog "
                    f"expiration state: set watchdog.enabled to auto or false")
    return step("configured device", True, f"{name} supports what the config asks")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--move-nm", type=float, default=20.0)
    ap.add_argument("--noise-limit-nm", type=float, default=3.0)
    ap.add_argument("--axis", help="a stage's file: the axis to check (its effective configuration)")
    args = ap.parse_args()
    try:
        cfg = load_config(args.config)
        named = dict(axis_configs(cfg))
        why = None
        if cfg.axes and args.axis is None:
            why = f"a stage of axes {', '.join(named)}: name the one to check with --axis"
        elif args.axis is not None and (args.axis not in named or not cfg.axes):
            why = f"--axis: {args.axis!r} is not an axis of this file ({', '.join(named)})"
        if why is not None:
            print(f"hil_check: error: {args.config}: {why}", file=sys.stderr)
            return 2
        if args.axis is not None:
            cfg = named[args.axis]
        cls = driver_class(cfg.driver)
    except (ConfigError, DriverNotFoundError) as exc:
        print(f"hil_check: error: {args.config}: {exc}", file=sys.stderr)
        return 2
    results = []
    if cfg.driver == "nidaqmx":
        try:
            surveyed = nidaqmx_survey(cfg)
        except DriverConfigError as exc:
            step("NI-DAQmx survey", False, f"{args.config}: {exc}")
            return 2
        if surveyed is None:
            return 2
        if not surveyed:  # the configured device is missing or cannot do what the config asks: open nothing
            print("some steps FAILED")
            return 1
        results.append(surveyed)
    elif (why := cls.availability()) is not None:
        step(f"driver {cfg.driver} available", False, why)
        return 2
    d = cls()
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
