"""make bench: dynamic identification wall time on 40 000 samples, against the straightforward version.

Data: ``piezocal collect --rate 20000 --chirp-to 5000 --chirp-s 1.5`` on the simulated stage
(driver sim with ``stage: {frequency_hz: 2500, damping_ratio: 0.03}``, the lab-plate hysteresis,
the MSN-400 emulator's noise and 20 µs latency): the full-range loops, then the chirp through the
mode. piezod: PSO over (ρ, σ, n, f_n, ζ) with (κx, κw) projected out, the swarm's hysteresis in
one batched compiled call and its mode responses in another, then the least-squares polish —
median of 3 seeds. The straightforward version: each particle's cost by scipy ``solve_ivp`` of the
normalized Bouc–Wen state and the mode together in time (the voltage held between samples, so its
rate is zero within a sample and the hysteresis step is an impulse: integrated here as a linear
ramp over a tenth of the sample), with κx, κw in the state equations; its cost per evaluation is
timed in the same run on the same data and multiplied by the evaluations piezod's identification
made (running it would take hours). Both costs are computed for the true parameters as a check
that they model the same thing.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np
from scipy.integrate import solve_ivp

from piezod.identify.collect import collect
from piezod.identify.dynamic import identify_dynamic
from piezod.model.dynamic import StageMode, predict
from piezod.model.profile import load_profile
from piezod_sim import SimDriver

MODE = {"frequency_hz": 2500.0, "damping_ratio": 0.03}
RATE = 20_000.0


def collect_stage(seed: int = 3):
    d = SimDriver()
    d.open({"profile": "lab-plate", "stage": MODE, "sensor": {"seed": seed}})
    c = collect(d, rate_hz=RATE, chirp_to_hz=5000.0, chirp_s=1.5)
    d.close()
    return c


def straightforward_sse(t, x, y, rho, sigma, n, kx, kw, f_hz, zeta, delay_s, ramp_frac=0.1) -> float:
    """One particle's SSE by solve_ivp in time: state (w, y, ẏ); within sample k the voltage ramps
    from x[k−1] to x[k] over the first ``ramp_frac`` of the sample, then holds."""
    dt = t[1] - t[0]
    w_n = 2 * math.pi * f_hz
    tr = ramp_frac * dt

    def rhs(tt, s, k):
        xd = (x[k] - x[k - 1]) / tr if k > 0 and tt - (k - 1) * dt < tr else 0.0
        w, yy, v = s
        aw = abs(w)
        wd = rho * (xd - sigma * abs(xd) * aw ** (n - 1) * w + (sigma - 1) * xd * aw**n)
        xx = x[k - 1] + xd * (tt - (k - 1) * dt) if xd else x[k]
        F = kx * xx + kw * w
        return [wd, v, w_n * w_n * (F - yy) - 2 * zeta * w_n * v]

    state = np.array([0.0, kx * x[0], 0.0])
    want = np.arange(x.size) * dt - delay_s
    out = np.full(x.size, kx * x[0])
    for k in range(x.size):
        a, b = (k - 1) * dt, k * dt
        sol = solve_ivp(rhs, (a, b), state, args=(k,), rtol=1e-6, atol=1e-9, dense_output=True, max_step=tr)
        for i in np.flatnonzero((want > a) & (want <= b)):
            out[i] = sol.sol(want[i])[1]
        state = sol.y[:, -1]
    return float(np.sum((out - y) ** 2))


def main() -> None:
    c = collect_stage()
    x, y, dt = c.voltage_v, c.displacement_nm, 1.0 / RATE
    delay = c.settings["delay_s"]
    print(f"dynamic identification on {x.size} samples at {RATE:g} Hz (sim stage, f_n = {MODE['frequency_hz']:g} Hz, "
          f"zeta = {MODE['damping_ratio']:g}), median of 3 seeds")
    times, results = [], []
    for seed in range(3):
        t0 = time.perf_counter()
        r = identify_dynamic(x, y, dt, delay_s=delay, seed=seed)
        times.append(time.perf_counter() - t0)
        results.append(r)
    wall = statistics.median(times)
    evals = int(statistics.median([r.evaluations for r in results]))
    q = load_profile("lab-plate").params.normalized()
    true = {**q.as_dict(), **MODE}
    worst = max(max(abs({**r.polished.params.as_dict(), **r.polished.mode.as_dict()}[k] / v - 1)
                    for k, v in true.items()) for r in results)
    print(f"  piezod         {wall:8.2f} s   ({evals} evaluations; runs {', '.join(f'{s:.1f}' for s in times)} s; "
          f"worst parameter error over the 3 seeds {100 * worst:.3f} %)")
    # the straightforward cost per evaluation, on a slice (it is linear in the samples), scaled up
    n_slice = 400
    t = np.arange(x.size) * dt
    reps = []
    for _ in range(3):
        t0 = time.perf_counter()
        straightforward_sse(t[:n_slice], x[:n_slice], y[:n_slice], q.rho, q.sigma, q.n, q.kappa_x, q.kappa_w,
                            MODE["frequency_hz"], MODE["damping_ratio"], delay)
        reps.append(time.perf_counter() - t0)
    per_eval = statistics.median(reps) * x.size / n_slice
    naive_total = per_eval * evals
    print(f"  straightforward {per_eval:7.2f} s per evaluation (timed on {n_slice} samples, scaled to {x.size}) x "
          f"{evals} = {naive_total / 3600:.2f} h")
    print(f"  ratio          {naive_total / wall:8.0f} x")
    # the same model: both at the true parameters over the same first samples
    m = 2000
    pred = predict(q.paper(), x[:m], dt, mode=StageMode(**MODE), delay_s=delay).y_nm
    ours = math.sqrt(float(np.mean((y[:m] - pred) ** 2)))
    theirs = math.sqrt(straightforward_sse(t[:m], x[:m], y[:m], q.rho, q.sigma, q.n, q.kappa_x, q.kappa_w,
                                           MODE["frequency_hz"], MODE["damping_ratio"], delay) / m)
    print(f"  check          true-parameter rms over the first {m} samples: piezod {ours:.4f} nm, "
          f"straightforward {theirs:.4f} nm (the sensor's noise: {1 / 3:.4f} nm)")


if __name__ == "__main__":
    main()
