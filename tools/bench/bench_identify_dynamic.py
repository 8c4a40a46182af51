"""make bench: dynamic identification wall time on 40 000 samples, against the straightforward version.

Data: ``collect(rate_hz=20000, chirp_to_hz=9000, chirp_s=…)`` on the simulated two-mode stage
(driver sim with ``stage: {modes: [{2400 Hz, ζ 0.02, r 0.75}, {6500 Hz, ζ 0.04, r 0.25}],
lag_s: 10 µs, latency_s: 68.5 µs}`` — 1.37 samples at 20 kHz — the lab-plate hysteresis, the
MSN-400 emulator's 1/3 nm noise, seed 3): the full-range loops, then a chirp to 9 kHz (the most
``collect`` allows at 20 kHz, 0.45·rate) just long enough for 40 000 samples in all.
piezod: ``identify_dynamic(x, y, dt)`` with nothing fixed — the latency, the lag and the number of
modes come from the data — median wall time of 3 runs (identification seeds 0, 1, 2), against the
20 s goal. The straightforward version: each evaluation's cost by scipy ``solve_ivp`` of the
normalized Bouc–Wen state, the lag and both modes together in time (the voltage held between
samples, so its rate is zero within a sample and the hysteresis step is an impulse: integrated here
as a linear ramp over a tenth of the sample), with κx, κw in the state equations, the reading taken
from the dense output at t − L; its cost per evaluation is timed in the same run on the same data
and multiplied by the evaluations piezod's identification made (``result.evaluations``; running it
would take a day or more). Both costs are computed for the true parameters as a check that they
model the same thing.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np
from scipy.integrate import solve_ivp

from piezod.identify.collect import CHIRP_MAX_OF_RATE, collect
from piezod.identify.data import excitation
from piezod.identify.dynamic import identify_dynamic
from piezod.model.dynamic import StageMode, predict
from piezod.model.profile import load_profile
from piezod_sim import SimDriver

RATE = 20_000.0
SAMPLES = 40_000
LAG_S = 1.0e-5
LATENCY_S = 1.37 / RATE  # 68.5 µs
MODES = (StageMode(2400.0, 0.02, 0.75), StageMode(6500.0, 0.04, 0.25))
STAGE = {"modes": [{**m.as_dict(), "residue": m.residue} for m in MODES], "lag_s": LAG_S, "latency_s": LATENCY_S}
CHIRP_TO_HZ = CHIRP_MAX_OF_RATE * RATE  # 9 kHz: collect refuses more at 20 kHz
GOAL_S = 20.0


def collect_stage(seed: int = 3):
    """SAMPLES samples: the loops (cycles 2, 1000 points a sweep) and a chirp of the rest."""
    d = SimDriver()
    d.open({"profile": "lab-plate", "stage": STAGE, "sensor": {"seed": seed}})
    lo, hi = d.capabilities.voltage_range_v
    chirp_s = (SAMPLES - excitation(lo, hi, 2, 1000).size) / RATE
    try:
        c = collect(d, rate_hz=RATE, chirp_to_hz=CHIRP_TO_HZ, chirp_s=chirp_s)
    finally:
        d.close()
    return c.voltage_v[:SAMPLES], c.displacement_nm[:SAMPLES], c


def straightforward_sse(t, x, y, rho, sigma, n, kx, kw, modes, lag_s, delay_s, ramp_frac=0.1) -> float:
    """One evaluation's SSE by solve_ivp in time: state (w, f, y_1, ẏ_1, …, y_M, ẏ_M) — τḟ + f = F,
    ÿ_i + 2ζ_iω_iẏ_i + ω_i²y_i = ω_i²f, reading Σ r_i y_i at t − L; within sample k the voltage ramps
    from x[k−1] to x[k] over the first ``ramp_frac`` of the sample, then holds."""
    dt = t[1] - t[0]
    tr = ramp_frac * dt
    w2 = [(2 * math.pi * m.frequency_hz) ** 2 for m in modes]
    c1 = [2 * m.damping_ratio * 2 * math.pi * m.frequency_hz for m in modes]
    res = [m.residue for m in modes]
    M = len(modes)

    def rhs(tt, s, k):
        xd = (x[k] - x[k - 1]) / tr if k > 0 and tt - (k - 1) * dt < tr else 0.0
        w, f = s[0], s[1]
        aw = abs(w)
        wd = rho * (xd - sigma * abs(xd) * aw ** (n - 1) * w + (sigma - 1) * xd * aw**n)
        xx = x[k - 1] + xd * (tt - (k - 1) * dt) if xd else x[k]
        F = kx * xx + kw * w
        out = [wd, (F - f) / lag_s]
        for i in range(M):
            yi, vi = s[2 + 2 * i], s[3 + 2 * i]
            out += [vi, w2[i] * (f - yi) - c1[i] * vi]
        return out

    y0 = kx * x[0]
    state = np.array([0.0, y0] + [y0, 0.0] * M)
    want = np.arange(x.size) * dt - delay_s
    out = np.full(x.size, y0)  # before the first sample: at rest
    for k in range(x.size):
        a, b = (k - 1) * dt, k * dt
        sol = solve_ivp(rhs, (a, b), state, args=(k,), rtol=1e-6, atol=1e-9, dense_output=True, max_step=tr)
        for i in np.flatnonzero((want > a) & (want <= b)):
            out[i] = sum(res[j] * sol.sol(want[i])[2 + 2 * j] for j in range(M))
        state = sol.y[:, -1]
    return float(np.sum((out - y) ** 2))


def errors(r) -> dict:
    """The result's numbers against the truth: the worst relative error of the hysteresis' and the
    modes' numbers (each true mode against the nearest identified), the latency's and lag's errors
    [s], the number of modes."""
    f = r.polished
    q = load_profile("lab-plate").params.normalized().as_dict()
    worst = max(abs(v / q[k] - 1) for k, v in f.params.as_dict().items())
    # each true mode against the identified one nearest in frequency
    left, worst_mode = list(f.modes), 0.0
    for t in MODES:
        if not left:
            worst_mode = math.nan
            break
        m = min(left, key=lambda m: abs(math.log(m.frequency_hz / t.frequency_hz)))
        left.remove(m)
        worst_mode = max(worst_mode, *(abs(getattr(m, k) / getattr(t, k) - 1)
                                       for k in ("frequency_hz", "damping_ratio", "residue")))
    return {"hysteresis": worst, "modes": worst_mode, "delay_s": f.delay_s - LATENCY_S, "lag_s": f.lag_s - LAG_S,
            "order": len(f.modes)}


def main() -> None:
    x, y, c = collect_stage()
    dt = 1.0 / RATE
    print(f"dynamic identification on {x.size} samples at {RATE:g} Hz (sim stage: "
          f"{', '.join(f'{m.frequency_hz:g} Hz zeta {m.damping_ratio:g} r {m.residue:g}' for m in MODES)}, "
          f"lag {1e6 * LAG_S:g} us, latency {1e6 * LATENCY_S:g} us; chirp to {c.settings['chirp_to_hz']:g} Hz over "
          f"{c.settings['chirp_s']:.4g} s), nothing fixed, median of identification seeds 0, 1, 2")
    identify_dynamic(x[-6000:], y[-6000:], dt, starts=1)  # compile the kernels first: not the identification's time
    times, results = [], []
    for seed in range(3):
        t0 = time.perf_counter()
        r = identify_dynamic(x, y, dt, seed=seed)
        times.append(time.perf_counter() - t0)
        results.append(r)
    wall = statistics.median(times)
    evals = int(statistics.median([r.evaluations for r in results]))
    print(f"  piezod         {wall:8.2f} s   (goal < {GOAL_S:g} s: {'met' if wall < GOAL_S else 'not met'}; "
          f"{evals} evaluations; runs {', '.join(f'{s:.1f}' for s in times)} s)")
    for seed, r in enumerate(results):
        e = errors(r)
        flag = "" if e["order"] == len(MODES) and abs(e["delay_s"]) <= 2e-6 else "   <-- OFF"
        extra = [m for m in r.polished.modes
                 if min(abs(math.log(m.frequency_hz / t.frequency_hz)) for t in MODES) > 0.1]
        print(f"    seed {seed}: {e['order']} modes, latency {1e6 * r.polished.delay_s:.3f} us "
              f"({1e6 * e['delay_s']:+.3f}), lag {1e6 * r.polished.lag_s:.3f} us ({1e6 * e['lag_s']:+.3f}), worst "
              f"error hysteresis {100 * e['hysteresis']:.3f} %, modes {100 * e['modes']:.3f} %, "
              f"rmse {r.polished.rmse_nm:.4f} nm, {r.evaluations} evaluations{flag}")
        for m in extra:
            print(f"      extra mode: {m.frequency_hz:.6g} Hz, zeta {m.damping_ratio:.4g}, residue {m.residue:.4g}")
    q = load_profile("lab-plate").params.normalized()
    # the straightforward cost per evaluation, on a slice (it is linear in the samples), scaled up
    n_slice = 400
    t = np.arange(x.size) * dt
    reps = []
    for _ in range(3):
        t0 = time.perf_counter()
        straightforward_sse(t[:n_slice], x[:n_slice], y[:n_slice], q.rho, q.sigma, q.n, q.kappa_x, q.kappa_w,
                            MODES, LAG_S, LATENCY_S)
        reps.append(time.perf_counter() - t0)
    per_eval = statistics.median(reps) * x.size / n_slice
    naive_total = per_eval * evals
    print(f"  straightforward {per_eval:7.2f} s per evaluation (timed on {n_slice} samples, scaled to {x.size}) x "
          f"{evals} = {naive_total / 3600:.2f} h")
    print(f"  ratio          {naive_total / wall:8.0f} x")
    # the same model: both at the true parameters over the same first samples
    m = 2000
    pred = predict(q.paper(), x[:m], dt, lag_s=LAG_S, delay_s=LATENCY_S, modes=MODES).y_nm
    ours = math.sqrt(float(np.mean((y[:m] - pred) ** 2)))
    theirs = math.sqrt(straightforward_sse(t[:m], x[:m], y[:m], q.rho, q.sigma, q.n, q.kappa_x, q.kappa_w,
                                           MODES, LAG_S, LATENCY_S) / m)
    print(f"  check          true-parameter rms over the first {m} samples: piezod {ours:.4f} nm, "
          f"straightforward {theirs:.4f} nm (the sensor's noise: {1 / 3:.4f} nm)")


if __name__ == "__main__":
    main()
