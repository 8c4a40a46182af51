"""make bench: identification wall time on 10 000 samples, against the straightforward version.

Data: ``piezocal collect``'s excitation on the simulated rig (1 kHz, the emulator's noise).
piezod: PSO over (ρ, σ, n) with (κx, κw) solved exactly, the swarm in one batched compiled call
per iteration, then the least-squares polish — median of 3 runs. The straightforward version:
pyswarms over the 5 normalized numbers with each particle's cost an integration of eq. (1) in
time by scipy ``solve_ivp``; its cost per evaluation is timed in the same run on the same data
and multiplied by the evaluations piezod's identification made (running it would take minutes).
Then the seed's 7-parameter space against the normalized one across seeds: the spread of the
answers shows why the normalized space is the one to search.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import interp1d

from piezod.identify.data import excitation
from piezod.identify.pso import identify, identify_paper
from piezod.testing import started
from piezod_sim import SimDriver


def collect(points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d = started(SimDriver())
    b = d.acquire(excitation(-10.0, 10.0, 2, points), 1000.0)
    return b.t_s - b.t_s[0], b.voltage_v, b.position_nm


def straightforward_cost(t, x, y, q) -> float:
    """One particle's SSE by integrating eq. (1) in time with solve_ivp (A = D = 1 representative)."""
    p = q.paper()
    u_of_t = interp1d(t, np.gradient(x, t), kind="previous", fill_value="extrapolate", assume_sorted=True)

    def rhs(tt, s):
        u = float(u_of_t(tt))
        z = s[1]
        return [u, (p.A * u - p.beta * abs(u) * abs(z) ** (p.n - 1) * z - p.gamma * u * abs(z) ** p.n) / p.D]

    sol = solve_ivp(rhs, (t[0], t[-1]), [x[0], 0.0], t_eval=t, rtol=1e-6, atol=1e-9, max_step=t[1] - t[0])
    yy = p.output_nm(sol.y[0], sol.y[1])
    return float(np.sum((yy - y) ** 2))


def main() -> None:
    t, x, y = collect(1030)
    n = x.size
    times, results = [], []
    for seed in range(3):
        t0 = time.perf_counter()
        r = identify(x, y, seed=seed)
        times.append(time.perf_counter() - t0)
        results.append(r)
    wall = statistics.median(times)
    evals = results[0].evaluations
    q = results[0].polished.params
    t0 = time.perf_counter()
    k = 3
    for _ in range(k):
        straightforward_cost(t, x, y, q)
    per_eval = (time.perf_counter() - t0) / k
    projected = per_eval * evals
    print(f"bench_identify: {n} samples, 30 particles x 40 iterations + polish ({evals} model evaluations)")
    print(f"  piezod identify: {wall:.2f} s (median of 3 seeds); goal < 5 s: {'met' if wall < 5 else 'NOT met'}")
    print(f"  straightforward (pyswarms + solve_ivp per particle): {per_eval:.2f} s per evaluation -> "
          f"{projected / 60:.1f} min for the same {evals} evaluations; ratio {projected / wall:,.0f}x "
          f"(goal >= 100x: {'met' if projected / wall >= 100 else 'NOT met'})")
    print(f"  {'space':<12}{'seed':>5}{'RMSE nm':>10}{'rho 1/V':>11}{'sigma':>8}{'n':>7}{'kappa_x':>9}{'kappa_w':>9}")
    for seed, r in enumerate(results):
        p = r.polished.params
        print(f"  {'normalized':<12}{seed:>5}{r.polished.rmse_nm:>10.4f}{p.rho:>11.5f}{p.sigma:>8.4f}{p.n:>7.3f}"
              f"{p.kappa_x:>9.4f}{p.kappa_w:>9.3f}")
    for seed in range(3):
        pp, rmse, _ = identify_paper(x, y, seed=seed)
        qq = pp.normalized()
        print(f"  {'paper (7-D)':<12}{seed:>5}{rmse:>10.4f}{qq.rho:>11.5f}{qq.sigma:>8.4f}{qq.n:>7.3f}"
              f"{qq.kappa_x:>9.4f}{qq.kappa_w:>9.3f}")
    print("  truth (sim-twin): rho 0.23151, sigma 0.6250, n 1.100, kappa_x 12.6480, kappa_w 25.709")


if __name__ == "__main__":
    main()
