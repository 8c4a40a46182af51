"""make bench: the simulated rig's cost per tick (read + write at 10 kHz) and carrier mode's
real-time factor, against a null driver (the contract's own overhead) timed in the same run.

Median of repeated blocks of lockstep ticks (2 noisy cores: medians, not means).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from piezod.driver import Driver
from piezod.testing import NullDriver, started
from piezod_sim import SimDriver

DT = 1e-4


def per_tick_us(driver: Driver, ticks: int, blocks: int) -> float:
    v = (5.0 * np.sin(np.linspace(0, 20 * np.pi, ticks))).tolist()
    t = 0.0
    times = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for x in v:
            t += DT
            driver.read(t, DT)
            driver.write(t, DT, x)
        times.append((time.perf_counter() - t0) / ticks)
    return 1e6 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ticks", type=int, default=20_000)
    ap.add_argument("--blocks", type=int, default=7)
    args = ap.parse_args()
    base = per_tick_us(started(NullDriver()), args.ticks, args.blocks)
    print(f"bench_sim: {args.ticks} lockstep ticks at {1 / DT:g} Hz per block, "
          f"median of {args.blocks} blocks")
    print(f"{'driver':<34}{'us/tick':>10}{'vs null':>10}{'real-time factor':>18}")
    print(f"{'null (contract only)':<34}{base:>10.2f}{1.0:>9.1f}x{DT * 1e6 / base:>17.0f}x")
    for fidelity in ("envelope", "carrier"):
        d = started(SimDriver(), {"fidelity": fidelity})
        per_tick_us(d, 200, 1)  # warm up (numba cache load)
        us = per_tick_us(d, args.ticks, args.blocks)
        goal = "   goal <= 20 us: " + ("met" if us <= 20 else "NOT met") if fidelity == "envelope" else ""
        print(f"{'sim ' + fidelity:<34}{us:>10.2f}{us / base:>9.1f}x{DT * 1e6 / us:>17.1f}x{goal}")


if __name__ == "__main__":
    main()
