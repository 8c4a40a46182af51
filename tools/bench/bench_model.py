"""make bench: batched Bouc–Wen simulation throughput against a plain scipy solve_ivp baseline.

Throughput is in sample-evaluations per second (parameter sets × samples / wall time), the unit
of the identification cost. The baseline integrates seed eq. (1) in time, ẋ = u(t), ż = f(x, z, u),
with scipy's RK45 at rtol 1e-8 for one parameter set, timed in the same run on the same path.
Figures are medians of repeated runs (2 noisy cores: medians, not means).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numba
import numpy as np
from scipy.integrate import solve_ivp

from piezod.model import BoucWenParams, simulate, simulate_batch
from piezod.model.profile import load_profile

RATE_HZ = 10_000.0
DURATION_S = 2.0


def path(t):
    """x(t) [V]: a decaying two-tone drive within ±10 V; u(t) = ẋ [V/s] analytic."""
    w1, w2 = 2 * np.pi * 5.0, 2 * np.pi * 13.0
    x = 7.0 * np.sin(w1 * t) + 3.0 * np.sin(w2 * t) * np.exp(-t)
    u = 7.0 * w1 * np.cos(w1 * t) + 3.0 * np.exp(-t) * (w2 * np.cos(w2 * t) - np.sin(w2 * t))
    return x, u


def swarm(base: BoucWenParams, n: float, m: int, rng) -> np.ndarray:
    P = np.tile(base.as_array(), (m, 1))
    P[:, 6] = n
    P[:, 0] = rng.uniform(0.5, 0.8, m)
    P[:, 4] *= rng.uniform(0.7, 1.3, m)
    P[:, 5] *= rng.uniform(0.7, 1.3, m)
    return P


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def solve_ivp_baseline(p: BoucWenParams, t: np.ndarray):
    """Seed eq. (1) in time, as a user would write it with scipy."""

    def rhs(tt, s):
        _, u = path(tt)
        z = s[1]
        dz = (p.A * u - p.beta * abs(u) * abs(z) ** (p.n - 1) * z - p.gamma * u * abs(z) ** p.n) / p.D
        return [u, dz]

    x0, _ = path(t[0])
    sol = solve_ivp(rhs, (t[0], t[-1]), [x0, 0.0], t_eval=t, rtol=1e-8, atol=1e-10)
    return p.output_nm(sol.y[0], sol.y[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sets", type=int, default=64, help="parameter sets per batch (a swarm)")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    rng = np.random.default_rng(20261212)
    base = load_profile("lab-plate").params
    t = np.arange(round(DURATION_S * RATE_HZ) + 1) / RATE_HZ
    x, _ = path(t)
    print(f"bench_model: {args.sets} parameter sets x {t.size} samples ({RATE_HZ:g} Hz, {DURATION_S:g} s), "
          f"numba {numba.__version__}, {numba.get_num_threads()} threads, {os.cpu_count()} CPUs, "
          f"median of {args.repeats}")
    print(f"{'case':<34}{'Msample-eval/s':>16}{'vs solve_ivp':>14}")
    for n in (1.0, 1.5):
        P = swarm(base, n, args.sets, rng)
        simulate_batch(P[:2], x[:10])  # compile (cached on disk after the first run)
        batch_s = median_time(lambda P=P: simulate_batch(P, x), args.repeats)
        rate = P.shape[0] * t.size / batch_s
        p1 = BoucWenParams(*P[0])
        ivp_s = median_time(lambda p1=p1: solve_ivp_baseline(p1, t), max(1, args.repeats // 3))
        ivp_rate = t.size / ivp_s
        # both integrate the same model: show they agree
        y_ivp = solve_ivp_baseline(p1, t)
        y_pz = simulate(p1, x).y_nm
        agree = np.max(np.abs(y_ivp - y_pz)) / np.ptp(y_pz)
        goal = 20e6 if n == 1.0 else 5e6
        print(f"{'simulate_batch n=' + format(n, 'g'):<34}{rate / 1e6:>16.2f}{rate / ivp_rate:>13.0f}x"
              f"   goal {goal / 1e6:g} M/s: {'met' if rate >= goal else 'NOT met'}")
        print(f"{'solve_ivp RK45 n=' + format(n, 'g') + ' (1 set)':<34}{ivp_rate / 1e6:>16.4f}{1.0:>13.0f}x"
              f"   max |y_ivp - y_piezod| / range = {agree:.1e}")


if __name__ == "__main__":
    main()
