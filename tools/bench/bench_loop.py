"""make bench: whole-loop lockstep speed, and the tracking results table of the README.

1. Ticks per second of the loop core (read → check → setpoint → controller → clamp → write →
   record) under the stepped clock with the simulated rig, per controller, against the loop with
   a null driver and a null controller (the loop's own cost) timed in the same run. Median of 5.
2. Both paper trajectories × FL / PI / open loop at 10 kHz with the emulator's 1 nm accuracy
   (1/3 nm rms), with the exact model (the twin is lab-plate) and with ±10 % between lab-plate
   and the twin's truth (``piezod.model.profile.with_mismatch``). Seed 0.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

from piezod.control import make_controller
from piezod.control.metrics import tracking_metrics
from piezod.control.trajectory import PAPER
from piezod.model.profile import load_profile, profile_mapping, with_mismatch
from piezod.runtime.lockstep import run_lockstep
from piezod.testing import NullController, NullDriver, started
from piezod_sim import SimDriver

RATE = 10_000.0


def sim(twin) -> SimDriver:
    return started(SimDriver(), {"profile": profile_mapping(twin), "sensor": {"seed": 0}})


def ticks_per_s(make_driver, make_ctrl, traj, profile, repeats=5, safety=None) -> float:
    times = []
    n = 0
    for _ in range(repeats):
        d, c = make_driver(), make_ctrl()
        t0 = time.perf_counter()
        run = run_lockstep(d, c, traj, profile, RATE, safety=safety)
        times.append(time.perf_counter() - t0)
        n = run["t_s"].size
    return n / statistics.median(times)


def main() -> None:
    lab = load_profile("lab-plate")
    dt = 1.0 / RATE
    long = dataclasses.replace(PAPER["trapezoid"], duration_s=1.0)
    print(f"bench_loop: lockstep ticks of 1 s of the trapezoid at {RATE:g} Hz, median of 5")
    # the null driver's reading never moves: the daemon's stale-sensor check would end the run after 200 ticks
    base = ticks_per_s(lambda: started(NullDriver()), NullController, long, lab,
                       safety={"max_error_nm": None, "stale_ticks": None})
    print(f"{'loop with':<36}{'ticks/s':>12}{'vs null':>10}")
    print(f"{'null driver, null controller':<36}{base:>12,.0f}{1.0:>9.2f}x")
    for name in ("fl", "pi", "open"):
        rate = ticks_per_s(lambda: sim(lab), lambda name=name: make_controller(name, lab, dt), long, lab)
        goal = "   goal >= 100 k/s: " + ("met" if rate >= 100_000 else "NOT met") if name == "fl" else ""
        print(f"{'sim envelope + ' + name:<36}{rate:>12,.0f}{rate / base:>9.2f}x{goal}")
    print()
    print(f"tracking at {RATE:g} Hz, sensor noise 1/3 nm rms (1 nm accuracy), seed 0, 80 ms per run "
          "(figures after the first 20 ms period)")
    head = (f"{'trajectory':<11}{'controller':<11}{'model':<13}{'rms nm':>8}{'max nm':>8}{'max %':>7}"
            f"{'settle ms':>10}{'overshoot %':>12}{'peak V':>8}")
    print(head)
    for tname in ("square", "trapezoid"):
        for cname in ("fl", "pi", "open"):
            for pct, label in ((0.0, "exact"), (10.0, "+10 %"), (-10.0, "-10 %")):
                d = sim(with_mismatch(lab, pct))
                run = run_lockstep(d, make_controller(cname, lab, dt), PAPER[tname], lab, RATE)
                m = tracking_metrics(run)
                st = m["settling_time_s"]
                print(f"{tname:<11}{cname:<11}{label:<13}{m['rms_error_nm']:>8.3f}{m['max_error_nm']:>8.2f}"
                      f"{m['max_error_pct_of_amplitude']:>7.1f}{'never' if st is None else f'{st * 1e3:.1f}':>10}"
                      f"{m['overshoot_pct']:>12.1f}{m['peak_voltage_v']:>8.2f}")


if __name__ == "__main__":
    main()
