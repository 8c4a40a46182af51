"""make bench: the Bouc–Wen hysteresis benchmark (Noël & Schoukens, Workshop on Nonlinear System
Identification Benchmarks 2016; nonlinearbenchmark.org; data doi:10.4121/12967592), grey-box.

Identifies [m, c, k_L, α, βγ, βδ] (ν = 1) from ``train-multisine.csv`` alone with
``piezod.identify.oscillator.identify_oscillator`` (PSO over the hysteresis shape with the
mechanical parameters projected out, then the output-error polish), then scores free runs on the
two test files: the multisine over three periods of its input, the last one scored (periodic
band-limited interpolation of the input); the sine sweep once from rest (cubic interpolation).
The true parameters are simulated in the same run with the same simulator: the benchmark's own
floor for this simulator. See docs/benchmark.md.

    python tools/benchmarks/bouc_wen.py [--json] [--data-dir DIR] [--runs N] [--nu-free]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from piezod.identify.oscillator import NAMES, TRUE_PARAMS, UNITS, identify_oscillator, simulate
from piezod.model.stability import classify_coefficients

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "data" / "bouc-wen-benchmark"
FS = 750.0
PUBLISHED = {"PNLSS": 1.21e-5, "dynoNet": 4.52e-5}  # test RMSE [m] as published for the benchmark
WARMUP_PERIODS = 2


def load(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d = np.loadtxt(path, delimiter=",", skiprows=1)
    return d[:, 0], d[:, 1], d[:, 2]


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def score(theta, multisine, sweep, sweep_interp: str = "cubic", ms_interp: str = "periodic") -> tuple[float, float]:
    """Free-run RMSE [m] on the multisine test (last of WARMUP_PERIODS + 1 periods) and on the sweep (from rest)."""
    _, u, y = multisine
    if ms_interp == "periodic":
        ym, _, _ = simulate(theta, u, FS, "periodic", periods=WARMUP_PERIODS + 1)
    else:
        ym, _, _ = simulate(theta, np.tile(u, WARMUP_PERIODS + 1), FS, ms_interp)
    _, us, ys = sweep
    ysim, _, _ = simulate(theta, us, FS, sweep_interp)
    return rmse(ym[-u.size:], y), rmse(ysim, ys)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    ap.add_argument("--data-dir", type=Path, default=DATA, help=f"the benchmark's CSV files (default {DATA})")
    ap.add_argument("--runs", type=int, default=1, help="identifications with seeds 0 … N−1; medians reported")
    ap.add_argument("--nu-free", action="store_true", help="free nu in the polish (the search keeps nu = 1)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    train = load(args.data_dir / "train-multisine.csv")
    multisine = load(args.data_dir / "test-multisine.csv")
    sweep = load(args.data_dir / "test-sinesweep.csv")

    runs = []
    for seed in range(max(1, args.runs)):
        t0 = time.perf_counter()
        res = identify_oscillator(*train, nu=None if args.nu_free else 1.0, seed=seed)
        ident_s = time.perf_counter() - t0
        ms, sw = score(res.theta, multisine, sweep)
        runs.append({"seed": seed, "res": res, "identify_s": ident_s, "ms": ms, "sw": sw})
    med = {k: statistics.median(r[k] for r in runs) for k in ("ms", "sw", "identify_s")}
    best = sorted(runs, key=lambda r: r["ms"])[len(runs) // 2]  # the median run's parameters
    res = best["res"]
    true_ms, true_sw = score(TRUE_PARAMS, multisine, sweep)
    lin_ms, lin_sw = score(TRUE_PARAMS, multisine, sweep, sweep_interp="linear", ms_interp="linear")
    th = res.theta
    report = classify_coefficients(A=th[3], beta=th[4], gamma=th[5], n=th[6])
    true_report = classify_coefficients(A=TRUE_PARAMS[3], beta=TRUE_PARAMS[4], gamma=TRUE_PARAMS[5], n=TRUE_PARAMS[6])
    seconds = time.perf_counter() - t_start

    out = {
        "multisine_rmse_m": med["ms"],
        "sinesweep_rmse_m": med["sw"],
        "seconds": seconds,
        "identify_seconds": med["identify_s"],
        "runs": len(runs),
        "per_run": [{"seed": r["seed"], "multisine_rmse_m": r["ms"], "sinesweep_rmse_m": r["sw"],
                     "identify_seconds": r["identify_s"], "train_rmse_m": r["res"].rmse_m} for r in runs],
        "true_model": {"multisine_rmse_m": true_ms, "sinesweep_rmse_m": true_sw,
                       "linear_interpolation": {"multisine_rmse_m": lin_ms, "sinesweep_rmse_m": lin_sw}},
        "published": {f"{k}_rmse_m": v for k, v in PUBLISHED.items()},
        "train_rmse_m": res.rmse_m,
        "pso_train_rmse_m": res.pso_rmse_m,
        "params": res.params(),
        "std_errors": res.std_errors,
        "true_params": dict(zip(NAMES, map(float, TRUE_PARAMS), strict=True)),
        "bla": {"m": res.bla.m, "c": res.bla.c, "k": res.bla.k, "f0_hz": res.bla.f0_hz, "zeta": res.bla.zeta},
        "evaluations": res.evaluations,
        "stability": report.as_dict(),
        "true_stability": true_report.as_dict(),
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"Bouc–Wen benchmark (grey-box, piezod kernels + PSO + polish), {len(runs)} run(s), medians")
    print(f"  training: {train[1].size} samples, {res.periods} periods; train RMSE (period average) "
          f"{res.rmse_m:.3g} m, PSO {res.pso_rmse_m:.3g} m; {res.evaluations} free runs")
    print(f"  {'free-run RMSE [m]':<34}{'multisine':>12}{'sine sweep':>12}")
    print(f"  {'piezod (identified)':<34}{med['ms']:>12.3e}{med['sw']:>12.3e}")
    print(f"  {'true parameters, same simulator':<34}{true_ms:>12.3e}{true_sw:>12.3e}")
    print(f"  {'true parameters, linear interp.':<34}{lin_ms:>12.3e}{lin_sw:>12.3e}")
    for k, v in PUBLISHED.items():
        print(f"  {k + ' (published)':<34}{v:>12.3e}{'':>12}")
    print(f"  {'parameter':<8}{'identified':>14}{'std error':>12}{'true':>12}  unit")
    for i, (name, unit) in enumerate(zip(NAMES, UNITS, strict=True)):
        se = res.std_errors.get(name)
        se_s = f"{se:>12.3g}" if se is not None else f"{'fixed':>12}"
        print(f"  {name:<8}{th[i]:>14.6g}{se_s}{TRUE_PARAMS[i]:>12.6g}  {unit}")
    print(f"  stability (seed form A = alpha, beta = b, gamma = d, n = nu): class {report.bw_class or 'none'}")
    print(f"    {report.reason}")
    print(f"  wall time {seconds:.1f} s (identification {med['identify_s']:.1f} s per run)")
    ok = med["ms"] < PUBLISHED["PNLSS"] and math.isfinite(med["sw"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
